"""The native OpenVLA model: reference key names and shapes, the image in the forward, save/load."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from lerobot_emma.model import OpenVLAConfig, OpenVLAModel, openvla_7b_config, tiny_config
from lerobot_emma.model.loading import checkpoint_file
from lerobot_emma.model.modeling import insert_after

DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
PROMPT = torch.tensor([[1, 512, 29901, 1724, 3158, 881, 278, 19964, 29871]])


# --- reference layout (reference/openvla.md §2), written out by hand -------------------------------------


def vit_keys(prefix: str, dim: int, mlp: int, depth: int, layer_scale: bool) -> dict[str, tuple[int, ...]]:
    keys = {f"{prefix}.pos_embed": (1, 256, dim), f"{prefix}.patch_embed.proj.weight": (dim, 3, 14, 14)}
    keys |= {
        f"{prefix}.patch_embed.proj.bias": (dim,),
        f"{prefix}.norm.weight": (dim,),
        f"{prefix}.norm.bias": (dim,),
    }
    for n in range(depth):
        b = f"{prefix}.blocks.{n}"
        for norm in ("norm1", "norm2"):
            keys |= {f"{b}.{norm}.weight": (dim,), f"{b}.{norm}.bias": (dim,)}
        keys |= {f"{b}.attn.qkv.weight": (3 * dim, dim), f"{b}.attn.qkv.bias": (3 * dim,)}
        keys |= {f"{b}.attn.proj.weight": (dim, dim), f"{b}.attn.proj.bias": (dim,)}
        keys |= {f"{b}.mlp.fc1.weight": (mlp, dim), f"{b}.mlp.fc1.bias": (mlp,)}
        keys |= {f"{b}.mlp.fc2.weight": (dim, mlp), f"{b}.mlp.fc2.bias": (dim,)}
        if layer_scale:
            keys |= {f"{b}.ls1.scale_factor": (dim,), f"{b}.ls2.scale_factor": (dim,)}
    return keys


def reference_7b_keys() -> dict[str, tuple[int, ...]]:
    dino = "vision_backbone.featurizer"
    keys = vit_keys(dino, 1024, 4096, 24, layer_scale=True)
    keys |= {f"{dino}.cls_token": (1, 1, 1024), f"{dino}.reg_token": (1, 4, 1024)}
    siglip, pool = "vision_backbone.fused_featurizer", "vision_backbone.fused_featurizer.attn_pool"
    keys |= vit_keys(siglip, 1152, 4304, 27, layer_scale=False)
    keys |= {f"{pool}.latent": (1, 1, 1152), f"{pool}.kv.weight": (2304, 1152), f"{pool}.kv.bias": (2304,)}
    for name, (out, inp) in {
        "q": (1152, 1152),
        "proj": (1152, 1152),
        "mlp.fc1": (4304, 1152),
        "mlp.fc2": (1152, 4304),
    }.items():
        keys |= {f"{pool}.{name}.weight": (out, inp), f"{pool}.{name}.bias": (out,)}
    keys |= {f"{pool}.norm.weight": (1152,), f"{pool}.norm.bias": (1152,)}
    for name, (out, inp) in {"fc1": (8704, 2176), "fc2": (4096, 8704), "fc3": (4096, 4096)}.items():
        keys |= {f"projector.{name}.weight": (out, inp), f"projector.{name}.bias": (out,)}
    lm = "language_model.model"
    keys |= {f"{lm}.embed_tokens.weight": (32064, 4096), "language_model.lm_head.weight": (32064, 4096)}
    keys |= {f"{lm}.norm.weight": (4096,)}
    for n in range(32):
        layer = f"{lm}.layers.{n}"
        keys |= {f"{layer}.self_attn.{p}_proj.weight": (4096, 4096) for p in "qkvo"}
        keys |= {f"{layer}.mlp.gate_proj.weight": (11008, 4096), f"{layer}.mlp.up_proj.weight": (11008, 4096)}
        keys |= {f"{layer}.mlp.down_proj.weight": (4096, 11008)}
        keys |= {
            f"{layer}.input_layernorm.weight": (4096,),
            f"{layer}.post_attention_layernorm.weight": (4096,),
        }
    return keys


@pytest.fixture(scope="module")
def meta_7b() -> OpenVLAModel:
    return OpenVLAModel.from_config(openvla_7b_config(), device="meta")


def test_7b_state_dict_is_the_reference_layout(meta_7b):
    ours = {k: tuple(v.shape) for k, v in meta_7b.state_dict().items()}
    expected = reference_7b_keys()
    assert sorted(ours.keys() - expected.keys()) == [] and sorted(expected.keys() - ours.keys()) == []
    assert {k: v for k, v in ours.items() if expected[k] != v} == {}
    assert all(v.dtype == torch.bfloat16 for v in meta_7b.state_dict().values())
    assert 7.5e9 < sum(p.numel() for p in meta_7b.parameters()) < 7.6e9  # reference ~7.54 B


def test_unused_reference_weights_are_frozen(meta_7b):
    frozen = {n for n, p in meta_7b.named_parameters() if not p.requires_grad}
    unused = (
        "featurizer.blocks.23.",
        "featurizer.norm.",
        "fused_featurizer.blocks.26.",
        "fused_featurizer.norm.",
    )
    unused += ("fused_featurizer.attn_pool.",)
    assert frozen == {k for k in reference_7b_keys() if k.removeprefix("vision_backbone.").startswith(unused)}


def test_siglip_only_checkpoint_layout():
    config = OpenVLAConfig(
        vision_backbone_id="siglip-vit-so400m",
        llm_backbone_id="vicuna-v15-7b",
        arch_specifier="no-align+gelu-mlp",
        image_resize_strategy="letterbox",
    )
    keys = {
        k: tuple(v.shape) for k, v in OpenVLAModel.from_config(config, device="meta").state_dict().items()
    }
    assert not any(k.startswith("vision_backbone.fused_featurizer") for k in keys)
    assert keys["vision_backbone.featurizer.pos_embed"] == (1, 256, 1152)
    assert keys["projector.fc1.weight"] == (4096, 1152) and keys["projector.fc2.weight"] == (4096, 4096)
    assert "projector.fc3.weight" not in keys


# --- forward ---------------------------------------------------------------------------------------------


def test_the_image_changes_the_logits(tiny_model, pixels):
    with torch.no_grad():
        logits = tiny_model(PROMPT.expand(2, -1), pixels).logits
    assert logits.shape == (2, PROMPT.shape[1] + 256, 32064)
    assert (logits[0, -1] - logits[1, -1]).abs().max() > 1e-3


def test_black_and_white_images_give_different_predictions(tiny_model):
    from lerobot_emma.model import preprocess_images

    images = preprocess_images(torch.stack([torch.zeros(3, 64, 96), torch.ones(3, 64, 96)]))
    with torch.no_grad():
        last = tiny_model(PROMPT.expand(2, -1), images).logits[:, -1]
    assert not torch.allclose(last[0], last[1])


def test_padding_does_not_change_a_row(tiny_model, pixels):
    """Right padding (training) and left padding (generation) give the unpadded row's logits."""
    with torch.no_grad():
        alone = tiny_model(PROMPT, pixels[:1]).logits[0]
        pad = torch.full((1, 3), 32000)
        right = tiny_model(torch.cat([PROMPT, pad], 1), pixels[:1], torch.tensor([[1] * 9 + [0] * 3])).logits[
            0
        ]
        left = tiny_model(torch.cat([pad, PROMPT], 1), pixels[:1], torch.tensor([[0] * 3 + [1] * 9])).logits[
            0
        ]
    torch.testing.assert_close(right[: len(alone)], alone, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(left[3:], alone, rtol=1e-4, atol=1e-5)


def test_insert_after_places_the_block_after_each_rows_first_token():
    seq = torch.tensor([[1, 2, 3, 4], [0, 0, 1, 2]])
    block = torch.tensor([[8, 9], [8, 9]])
    assert insert_after(seq, block, torch.tensor([0, 2])).tolist() == [[1, 8, 9, 2, 3, 4], [0, 0, 1, 8, 9, 2]]


def test_labels_skip_the_patches_and_gradients_skip_unused_weights(build_tiny):
    model = build_tiny().train()
    labels = torch.full_like(PROMPT, -100)
    labels[0, -3:] = PROMPT[0, -3:]
    out = model(PROMPT, torch.randn(1, 6, 224, 224), labels=labels)
    assert torch.isfinite(out.loss)
    out.loss.backward()
    unused = {n for n, _ in model.vision_backbone.unused_parameters()}
    for name, parameter in model.vision_backbone.named_parameters():
        assert (parameter.grad is None) == (name in unused), name
    assert model.projector.fc1.weight.grad.abs().sum() > 0


def test_bad_inputs_are_refused(tiny_model, pixels):
    with pytest.raises(ValueError, match="BOS"):
        tiny_model(PROMPT[:, 1:], pixels[:1])
    with pytest.raises(ValueError, match="pixel_values must be"):
        tiny_model(PROMPT, torch.zeros(1, 3, 224, 224))
    with pytest.raises(ValueError, match="one batch size"):
        tiny_model(PROMPT, pixels)
    with pytest.raises(ValueError, match="attends to nothing"):
        tiny_model(PROMPT, pixels[:1], torch.zeros_like(PROMPT))


# --- save / load -----------------------------------------------------------------------------------------


def test_save_load_round_trip_gives_identical_logits(tiny_model, pixels, tmp_path: Path):
    tiny_model.save_pretrained(tmp_path)
    loaded = OpenVLAModel.from_pretrained(tmp_path).eval()
    assert loaded.state_dict().keys() == tiny_model.state_dict().keys()
    assert set(load_file(tmp_path / "model.safetensors")) == set(tiny_model.state_dict())
    with torch.no_grad():
        assert torch.equal(loaded(PROMPT, pixels[:1]).logits, tiny_model(PROMPT, pixels[:1]).logits)
    assert [n for n, p in loaded.named_parameters() if not p.requires_grad] == [
        n for n, p in tiny_model.named_parameters() if not p.requires_grad
    ]


def test_sharded_checkpoints_and_dtype(tiny_model, pixels, tmp_path: Path):
    tiny_model.save_pretrained(tmp_path, max_shard_size="2MB")
    index = json.loads((tmp_path / "model.safetensors.index.json").read_text())
    assert len(set(index["weight_map"].values())) > 1 and not (tmp_path / "model.safetensors").exists()
    loaded = OpenVLAModel.from_pretrained(tmp_path, dtype=torch.bfloat16)
    assert (
        loaded.dtype == torch.bfloat16
        and loaded.language_model.model.rotary_emb.inv_freq.dtype == torch.float32
    )
    with torch.no_grad():
        torch.testing.assert_close(
            loaded(PROMPT, pixels[:1]).logits.float(),
            tiny_model(PROMPT, pixels[:1]).logits,
            atol=0.1,
            rtol=0.1,
        )
    tiny_model.save_pretrained(tmp_path)  # re-saving as one file removes the old shards
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "model.safetensors"]


def test_config_json_is_the_reference_layout(tiny_model, tmp_path: Path):
    tiny_model.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["model_type"] == "openvla" and config["architectures"] == ["OpenVLAForActionPrediction"]
    assert config["timm_model_ids"] == [
        "vit_large_patch14_reg4_dinov2.lvd142m",
        "vit_so400m_patch14_siglip_224",
    ]
    assert config["text_config"]["vocab_size"] == 32064 and config["pad_token_id"] == 32000
    assert config["n_action_bins"] == 256 and config["torch_dtype"] == "float32"
    assert "auto_map" not in config


def test_stale_rotary_caches_are_ignored_and_other_keys_refused(tiny_model, tmp_path: Path):
    tiny_model.save_pretrained(tmp_path)
    state = load_file(tmp_path / "model.safetensors")
    state["language_model.model.layers.0.self_attn.rotary_emb.inv_freq"] = torch.zeros(8)
    save_file(state, tmp_path / "model.safetensors")
    OpenVLAModel.from_pretrained(tmp_path)
    state["vision_backbone.featurizer.blocks.0.ls1.gamma"] = state.pop(
        "vision_backbone.featurizer.blocks.0.ls1.scale_factor"
    )
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(
        ValueError, match=r"unknown checkpoint layout.*1 missing.*ls1.scale_factor.*1 unexpected"
    ):
        OpenVLAModel.from_pretrained(tmp_path)


def test_repo_ids_go_to_the_hub(monkeypatch, tiny_model, tmp_path: Path):
    """Offline here: a repo id is looked up through huggingface_hub (stubbed to a local folder)."""
    tiny_model.save_pretrained(tmp_path)
    calls = []

    def fake_snapshot_download(repo_id, revision=None, allow_patterns=None):
        calls.append((repo_id, revision, allow_patterns))
        return str(tmp_path)

    monkeypatch.setattr("lerobot_emma.model.loading.snapshot_download", fake_snapshot_download)
    OpenVLAModel.from_pretrained("declare-lab/Emma-X", revision="main")
    assert calls == [("declare-lab/Emma-X", "main", ["*.json", "*.safetensors", "tokenizer.model"])]


def test_one_checkpoint_file_from_a_folder(tiny_model, tmp_path: Path):
    tiny_model.save_pretrained(tmp_path)
    assert checkpoint_file(tmp_path, "config.json") == tmp_path / "config.json"
    with pytest.raises(ValueError, match=rf"missing tokenizer\.model in checkpoint folder {tmp_path}"):
        checkpoint_file(tmp_path, "tokenizer.model")
    with pytest.raises(ValueError, match="neither a checkpoint folder nor a Hub repo id"):
        checkpoint_file(tmp_path / "absent" / "deeper", "config.json")


def test_one_checkpoint_file_from_the_hub_is_all_that_is_downloaded(hub_file_downloads, tmp_path: Path):
    """Offline (`hub_file_downloads`): a repo id asks for the one file, never a snapshot."""
    path = checkpoint_file("openvla/openvla-7b", "tokenizer.model", revision="main")
    assert path == tmp_path / "tokenizer.model"
    assert hub_file_downloads == [("openvla/openvla-7b", "tokenizer.model", "main")]


def test_wrong_shapes_and_missing_files_are_refused(tiny_model, build_tiny, tmp_path: Path):
    with pytest.raises(ValueError, match=r"missing config\.json"):
        OpenVLAModel.from_pretrained(tmp_path)
    with pytest.raises(ValueError, match="neither a checkpoint folder nor a Hub repo id"):
        OpenVLAModel.from_pretrained(tmp_path / "absent" / "deeper")
    tiny_model.save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(ValueError, match=r"no model\.safetensors"):
        OpenVLAModel.from_pretrained(tmp_path)
    build_tiny(num_hidden_layers=1).save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    config["text_config"]["num_hidden_layers"] = 2
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"unknown checkpoint layout.* missing keys"):
        OpenVLAModel.from_pretrained(tmp_path)


# --- configuration ---------------------------------------------------------------------------------------

REFERENCE_CONFIG = {  # the fields of openvla-7b's config.json (reference/openvla.md §1, §5, §8)
    "architectures": ["OpenVLAForActionPrediction"],
    "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig"},
    "arch_specifier": "no-align+fused-gelu-mlp",
    "hf_llm_id": "meta-llama/Llama-2-7b-hf",
    "image_resize_strategy": "resize-naive",
    "image_sizes": [224, 224],
    "llm_backbone_id": "llama2-7b-pure",
    "llm_max_length": 2048,
    "model_type": "openvla",
    "n_action_bins": 256,
    "norm_stats": {
        "bridge_orig": {"action": {"q01": [0.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}}
    },
    "output_projector_states": False,
    "pad_to_multiple_of": 64,
    "pad_token_id": 32000,
    "text_config": {
        "model_type": "llama",
        "pad_token_id": 32000,
        "torch_dtype": "bfloat16",
        "vocab_size": 32064,
    },
    "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
    "timm_override_act_layers": [None, None],
    "torch_dtype": "bfloat16",
    "transformers_version": "4.40.1",
    "use_fused_vision_backbone": True,
    "vision_backbone_id": "dinosiglip-vit-so-224px",
}


def test_reference_config_reads_as_the_7b_config():
    config = OpenVLAConfig.from_dict(REFERENCE_CONFIG)
    assert config.vocab_size == 32000 and config.use_fused_vision_backbone and config.extra == {}
    llama = config.llama_config()
    assert (llama.hidden_size, llama.num_hidden_layers, llama.intermediate_size, llama.vocab_size) == (
        4096,
        32,
        11008,
        32064,
    )
    assert config.norm_stats["bridge_orig"]["action"]["mask"][-1] is False
    assert OpenVLAConfig.from_dict(config.to_dict()) == config


def test_configs_of_unknown_layouts_are_refused():
    bad = [
        ({"vision_backbone_id": "clip-vit-l"}, ValueError, "vision_backbone_id"),
        ({"timm_model_ids": [DINO_ID, "vit_so400m_patch14_siglip_384"]}, ValueError, "timm_model_ids"),
        ({"use_fused_vision_backbone": False}, ValueError, "use_fused_vision_backbone"),
        ({"arch_specifier": "no-align+gelu-mlp"}, ValueError, "arch_specifier"),
        ({"llm_backbone_id": "mistral-v0.1-7b-pure"}, NotImplementedError, "Llama-family"),
        ({"model_type": "llava"}, ValueError, "model_type"),
        ({"image_resize_strategy": "squash"}, ValueError, "image_resize_strategy"),
    ]  # fmt: skip
    for change, error, match in bad:
        with pytest.raises(error, match=match):
            OpenVLAConfig.from_dict({**REFERENCE_CONFIG, **change})
    with pytest.raises(NotImplementedError, match="only llama"):
        OpenVLAConfig.from_dict({**REFERENCE_CONFIG, "text_config": {"model_type": "mistral"}})
    with pytest.raises(ValueError, match="lacks"):
        OpenVLAConfig.from_dict({"model_type": "openvla"})


def test_tiny_config_vocabularies():
    assert tiny_config().llama_config().vocab_size == 32064
    small = tiny_config(vocab_size=512)
    assert (small.vocab_size, small.pad_token_id, small.llama_config().vocab_size) == (512, 512, 576)
    with pytest.raises(ValueError, match="multiple of 64"):
        tiny_config(vocab_size=500)


@pytest.mark.parametrize("fused", [True, False])
def test_tiny_patch_28_gives_64_image_tokens_and_round_trips(fused, build_tiny, tmp_path):
    """28-px patches: 64 image tokens in the decoder instead of 256, the same pixels in; the id that
    names them survives save/load, so a checkpoint rebuilds the same towers."""
    model = build_tiny(fused=fused, patch_size=28)
    assert model.num_patches == 64
    assert model.config.vision_backbone_id.endswith("-patch28")
    channels = 6 if fused else 3
    pixels = torch.randn(1, channels, 224, 224)
    with torch.no_grad():
        logits = model(input_ids=PROMPT, pixel_values=pixels).logits
    assert logits.shape == (1, PROMPT.shape[1] + 64, 32064)
    model.save_pretrained(tmp_path)
    loaded = OpenVLAModel.from_pretrained(tmp_path).eval()
    assert loaded.num_patches == 64
    with torch.no_grad():
        torch.testing.assert_close(loaded(input_ids=PROMPT, pixel_values=pixels).logits, logits)
    with pytest.raises(ValueError, match="patch_size must be one of"):
        tiny_config(patch_size=16)
