"""Internal LoRA (`lora_rank`), what checkpoints hold and how they load, `--peft` defaults, bfloat16."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from policy_fixtures import raw_batch, tiny_config
from safetensors import safe_open

from lerobot_emma.model import OpenVLAModel
from lerobot_emma.model import tiny_config as tiny_backbone_config
from lerobot_emma.policy import modeling_emma
from lerobot_emma.policy.modeling_emma import LLM_LINEAR, EmmaPolicy, build_backbone

INDICES = [0, 7]
LLM_LAYERS = 2  # tiny_config's Llama
PEFT_CLI = {"method_type": "LORA", "r": 8, "lora_alpha": None, "target_modules": None, "init_type": None}


def trainable(policy: torch.nn.Module) -> set[str]:
    return {name for name, p in policy.named_parameters() if p.requires_grad}


def adapted_modules(policy: torch.nn.Module) -> set[str]:
    """Module names that carry LoRA weights, without the policy/peft prefixes."""
    return {name.split(".lora_")[0].split("model.", 1)[1] for name in trainable(policy) if ".lora_" in name}


def perturb_adapters(policy: EmmaPolicy) -> None:
    """LoRA B starts at zero, so a fresh adapter changes nothing: give it weights that change the outputs."""
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if "lora_B" in name:
                p.copy_(torch.randn(p.shape, generator=generator) * 0.5)


def saved_tensors(folder: Path) -> tuple[set[str], dict[str, str]]:
    with safe_open(folder / "model.safetensors", framework="pt") as handle:
        return set(handle.keys()), handle.metadata()


def losses(policy: EmmaPolicy, batch: dict) -> torch.Tensor:
    policy.eval()
    with torch.inference_mode():
        return policy.forward(batch, reduction="none")[0]


def actions(policy: EmmaPolicy, batch: dict) -> torch.Tensor:
    policy.eval()
    with torch.inference_mode():
        return policy.select_action(batch)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"lora_rank": -1}, "lora_rank must be >= 0"),
        ({"lora_alpha": 0}, "lora_alpha must be > 0"),
        ({"lora_dropout": 1.0}, "lora_dropout must be in"),
        ({"lora_targets": "vision"}, "lora_targets must be one of"),
        ({"lora_rank": 8, "use_peft": True}, "do not combine"),
    ],
)
def test_bad_lora_settings_are_refused(llama2_tokenizer_model, overrides, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(llama2_tokenizer_model, **overrides)


def test_internal_lora_trains_only_adapters_on_the_llm(make_tiny):
    policy, _, _ = make_tiny(lora_rank=4)
    expected = {
        f"language_model.model.layers.{i}.{part}.{name}"
        for i in range(LLM_LAYERS)
        for part, names in (("self_attn", LLM_LINEAR[:4]), ("mlp", LLM_LINEAR[4:]))
        for name in names
    }
    assert adapted_modules(policy) == expected
    assert all(".lora_A." in n or ".lora_B." in n for n in trainable(policy))
    assert {id(p) for p in policy.get_optim_params()} == {
        id(p) for p in policy.parameters() if p.requires_grad
    }


def test_all_linear_targets_follow_openvla_but_skip_unused_modules_and_the_head(make_tiny):
    policy, _, _ = make_tiny(lora_rank=4, lora_targets="all_linear")
    adapted = adapted_modules(policy)
    assert {"projector.fc1", "projector.fc3", "vision_backbone.featurizer.blocks.0.attn.qkv"} <= adapted
    assert "vision_backbone.fused_featurizer.blocks.1.mlp.fc2" in adapted
    last = len(policy.model.vision_backbone.featurizer.blocks) - 1
    assert not any(f"featurizer.blocks.{last}." in name for name in adapted)  # never read by the forward
    assert not any("attn_pool" in name or "lm_head" in name for name in adapted)


def test_the_tiny_backbone_is_seeded_and_leaves_the_global_rng_alone(llama2_tokenizer_model):
    config = tiny_config(llama2_tokenizer_model)
    torch.manual_seed(1)
    state = torch.random.get_rng_state()
    first = build_backbone(config).state_dict()
    assert torch.equal(torch.random.get_rng_state(), state)
    torch.manual_seed(2)
    second = build_backbone(config).state_dict()
    assert first.keys() == second.keys()
    assert all(torch.equal(first[k], second[k]) for k in first)


def test_a_lora_checkpoint_holds_only_the_adapters_and_reloads_identically(make_tiny, emma_dataset, tmp_path):
    policy, pre, _ = make_tiny(lora_rank=4, max_new_tokens=8)
    perturb_adapters(policy)
    batch = pre(raw_batch(emma_dataset, INDICES))
    expected_losses, expected_actions = losses(policy, batch), actions(policy, batch)
    policy.save_pretrained(tmp_path)

    names, metadata = saved_tensors(tmp_path)
    assert names == trainable(policy) and len(names) == 2 * len(LLM_LINEAR) * LLM_LAYERS
    assert metadata["emma.contents"] == "trainable" and len(metadata["emma.frozen_sha256"]) == 64
    total = sum(t.numel() for t in policy.state_dict().values())
    assert sum(policy.state_dict()[n].numel() for n in names) < total / 100

    loaded = EmmaPolicy.from_pretrained(tmp_path)
    torch.testing.assert_close(losses(loaded, batch), expected_losses, rtol=0, atol=0)
    torch.testing.assert_close(actions(loaded, batch), expected_actions, rtol=0, atol=0)
    base = make_tiny()[0]  # the same frozen base without the adapters
    assert not torch.allclose(losses(base, batch), expected_losses)


def test_a_lora_checkpoint_refuses_a_different_tiny_base(make_tiny, tmp_path, monkeypatch):
    make_tiny(lora_rank=4)[0].save_pretrained(tmp_path)
    monkeypatch.setattr(modeling_emma, "TINY_SEED", modeling_emma.TINY_SEED + 1)
    with pytest.raises(ValueError, match="rebuilt tiny backbone differs"):
        EmmaPolicy.from_pretrained(tmp_path)


def test_checkpoints_load_only_with_a_config_that_fits_them(make_tiny, llama2_tokenizer_model, tmp_path):
    lora, full = tmp_path / "lora", tmp_path / "full"
    make_tiny(lora_rank=4)[0].save_pretrained(lora)
    make_tiny()[0].save_pretrained(full)
    with pytest.raises(ValueError, match="only the trainable tensors"):
        EmmaPolicy.from_pretrained(lora, config=tiny_config(llama2_tokenizer_model))
    with pytest.raises(ValueError, match="holds a whole policy"):
        EmmaPolicy.from_pretrained(full, config=tiny_config(llama2_tokenizer_model, lora_rank=4))


def test_a_full_checkpoint_loads_without_the_backbone_files(llama2_tokenizer_model, tmp_path, monkeypatch):
    """HF-layout backbone -> policy checkpoint; the backbone folder is then deleted and never read again."""
    torch.manual_seed(3)
    hf_folder, checkpoint = tmp_path / "hf", tmp_path / "policy"
    OpenVLAModel.from_config(tiny_backbone_config()).save_pretrained(hf_folder)
    policy = EmmaPolicy(tiny_config(llama2_tokenizer_model, backbone=str(hf_folder)))
    policy.save_pretrained(checkpoint)
    for file in hf_folder.iterdir():
        file.unlink()
    hf_folder.rmdir()

    def refuse(*args, **kwargs):
        raise AssertionError("the backbone's weights were loaded")

    monkeypatch.setattr(OpenVLAModel, "from_pretrained", refuse)
    loaded = EmmaPolicy.from_pretrained(checkpoint)
    expected, state = policy.state_dict(), loaded.state_dict()
    assert expected.keys() == state.keys() and all(torch.equal(expected[k], state[k]) for k in expected)
    assert not any(t.is_meta for t in [*loaded.parameters(), *loaded.buffers()])
    assert trainable(loaded) == trainable(policy)  # the never-used ViT parameters stay frozen


def test_peft_defaults_to_the_llm_linear_layers(make_tiny):
    policy, _, _ = make_tiny()
    policy.config.pretrained_path = Path("base")  # LeRobot's check: --peft needs a --policy.path
    wrapped = policy.wrap_with_peft(peft_cli_overrides=dict(PEFT_CLI))
    assert {name.rsplit(".", 1)[1] for name in adapted_modules(wrapped)} == set(LLM_LINEAR)
    assert len(adapted_modules(wrapped)) == len(LLM_LINEAR) * LLM_LAYERS


@pytest.mark.parametrize(
    ("overrides", "cli", "message"),
    [
        ({"lora_rank": 4}, {}, "already has internal LoRA"),
        ({}, {"target_modules": "all-linear"}, "all-linear would also adapt"),
    ],
)
def test_peft_refuses_internal_lora_and_all_linear(make_tiny, overrides, cli, message):
    policy, _, _ = make_tiny(**overrides)
    policy.config.pretrained_path = Path("base")
    with pytest.raises(ValueError, match=message):
        policy.wrap_with_peft(peft_cli_overrides={**PEFT_CLI, **cli})


@pytest.mark.parametrize("lora_rank", [0, 4])
def test_bfloat16_tiny_policy_trains_and_acts(make_tiny, emma_dataset, lora_rank):
    """The default dtype: forward, backward and select_action on CPU in bfloat16 (LoRA adapters float32)."""
    policy, pre, post = make_tiny(dtype="bfloat16", max_new_tokens=8, lora_rank=lora_rank)
    assert policy.model.dtype == torch.bfloat16
    trained_dtype = torch.float32 if lora_rank else torch.bfloat16
    batch = pre(raw_batch(emma_dataset, INDICES))
    policy.train()
    loss, stats = policy.forward(batch)
    loss.backward()
    assert math.isfinite(loss.item()) and math.isfinite(stats["action_loss"])
    grads = [p.grad for p in policy.get_optim_params()]
    assert all(g is not None for g in grads) if lora_rank else any(g is not None for g in grads)
    assert all(g.dtype == trained_dtype and torch.isfinite(g).all() for g in grads if g is not None)
    normalised = actions(policy, batch)
    assert normalised.shape == (len(INDICES), 7) and normalised.dtype == torch.float32
    assert torch.isfinite(post(normalised)).all()


def test_a_reshaped_tiny_lora_checkpoint_rebuilds_its_base_in_that_shape(make_tiny, emma_dataset, tmp_path):
    policy, pre, _ = make_tiny(lora_rank=4, tiny_layers=3, tiny_patch_size=28, max_new_tokens=8)
    assert policy.model.language_model.config.num_hidden_layers == 3
    assert policy.model.num_patches == 64
    perturb_adapters(policy)
    batch = pre(raw_batch(emma_dataset, INDICES))
    expected = losses(policy, batch)
    policy.save_pretrained(tmp_path)
    names, _ = saved_tensors(tmp_path)
    assert len(names) == 2 * len(LLM_LINEAR) * 3
    # `tiny_layers` and `tiny_patch_size` come back with config.json
    loaded = EmmaPolicy.from_pretrained(tmp_path)
    assert loaded.model.num_patches == 64
    torch.testing.assert_close(losses(loaded, batch), expected, rtol=0, atol=0)
