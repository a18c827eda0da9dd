"""`emma-export-base`, and the `--peft` flow on its output: `lerobot-train` adapters, loaded as in eval."""

from __future__ import annotations

import json
import re
import shutil
from importlib.metadata import entry_points
from pathlib import Path

import pytest
import torch
from fake_bridge_env import EPISODE_STEPS, FakeBridgeEnvConfig, make_vector_env
from lerobot.configs import PreTrainedConfig
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import PolicyProcessorPipeline
from lerobot.scripts.lerobot_eval import rollout
from peft import PeftConfig, PeftModel
from policy_fixtures import raw_batch, run_module
from safetensors import safe_open

from lerobot_emma.model import OpenVLAModel, tiny_config
from lerobot_emma.policy import export_base
from lerobot_emma.policy.modeling_emma import LLM_LINEAR, EmmaPolicy, build_backbone

LOSS = re.compile(r"step:(\d+) .*? loss:([0-9.]+)")
STEPS = 2


def export(*flags: str) -> Path:
    """Run the command in-process; returns --output_dir."""
    assert export_base.main(list(flags)) == 0
    return Path(next(f for f in flags if f.startswith("--output_dir=")).split("=", 1)[1])


def tensors(file: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(file, framework="pt") as handle:
        return {k: handle.get_tensor(k) for k in handle.keys()}, handle.metadata()  # noqa: SIM118


def test_the_console_script_is_declared():
    (script,) = entry_points(group="console_scripts", name="emma-export-base")
    assert script.load() is export_base.main


def test_help_lists_the_flags(capsys):
    with pytest.raises(SystemExit) as exit_info:
        export_base.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--backbone", "--output_dir", "--overwrite", "--dataset.root", "--dataset.repo_id"):
        assert flag in text
    assert "--policy.dtype" in text and "--peft.r" in text


def test_a_tiny_export_without_a_dataset(tmp_path, monkeypatch):
    output = export("--backbone=tiny", f"--output_dir={tmp_path / 'base'}", "--policy.dtype=float32")
    assert {p.name for p in output.iterdir()} == {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    }  # no statistics, so no processor state files
    config = json.loads((output / "config.json").read_text())
    assert config["type"] == "emma" and config["backbone"] == "tiny" and config["lora_rank"] == 0
    assert config["input_features"] == {} and config["push_to_hub"] is False and not config["use_peft"]
    weights, metadata = tensors(output / "model.safetensors")
    assert metadata["emma.contents"] == "full"
    assert json.loads(metadata["emma.backbone_config"])["vision_backbone_id"] == "tiny-dinosiglip-224px"

    def refuse(config):
        raise AssertionError("from_pretrained built the backbone from config.backbone")

    expected = build_backbone(EmmaPolicy.config_class(backbone="tiny", dtype="float32")).state_dict()
    monkeypatch.setattr("lerobot_emma.policy.modeling_emma.build_backbone", refuse)
    loaded = EmmaPolicy.from_pretrained(output)
    assert all(torch.equal(loaded.model.state_dict()[k], v) for k, v in expected.items())
    assert weights.keys() == {f"model.{k}" for k in expected}


def test_an_hf_folder_export_with_a_dataset(
    emma_dataset, emma_dataset_root, llama2_tokenizer_model, tmp_path
):
    torch.manual_seed(5)
    hf_folder = tmp_path / "hf"
    OpenVLAModel.from_config(tiny_config()).save_pretrained(hf_folder)
    shutil.copy(llama2_tokenizer_model, hf_folder / "tokenizer.model")  # HF checkpoints ship it
    output = export(
        f"--backbone={hf_folder}",
        f"--output_dir={tmp_path / 'base'}",
        f"--dataset.root={emma_dataset_root}",
        "--policy.dtype=float32",
        "--policy.cot_format=openvla",
    )
    config = PreTrainedConfig.from_pretrained(output)
    assert config.backbone == str(hf_folder) and config.cot_format == "openvla"
    assert set(config.input_features) == {"observation.images.image_0", "observation.state"}
    weights, _ = tensors(output / "model.safetensors")
    reference = OpenVLAModel.from_pretrained(hf_folder).state_dict()
    assert weights.keys() == {f"model.{k}" for k in reference}
    assert all(torch.equal(weights[f"model.{k}"], v) for k, v in reference.items())
    pre = PolicyProcessorPipeline.from_pretrained(output, "policy_preprocessor.json")
    steps = {re.sub(r"^.*_step_\d+_", "", name): state for name, state in pre.state_dict().items()}
    q99 = torch.as_tensor(emma_dataset.meta.stats["action"]["q99"]).float()
    torch.testing.assert_close(steps["normalizer_processor"]["action.q99"].float(), q99)
    assert set(steps) == {"normalizer_processor"}  # the Emma steps hold no statistics


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        ([], "--backbone is required"),
        (["--backbone=tiny"], "--output_dir is required"),
        (["--backbone=/no/such/folder"], "neither a checkpoint folder nor a Hub repo id"),
        (["--backbone=tiny", "--policy.lora_rank=8"], "a base for --peft holds no adapters"),
        (["--backbone=tiny", "--policy.backbone=other/model"], "differs from --backbone"),
        (["--backbone=tiny", "--dataset.root={out}"], "is not a LeRobotDataset folder"),
    ],
)
def test_bad_flags_exit_with_a_message(tmp_path, flags, message):
    out = tmp_path / "out"
    with_output = [f.format(out=tmp_path) for f in flags]
    if "--output_dir" not in message:
        with_output.append(f"--output_dir={out}")
    with pytest.raises(SystemExit) as exit_info:
        export_base.main(with_output)
    assert message in str(exit_info.value.code)


def test_a_non_empty_output_needs_overwrite(tmp_path):
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit, match="--overwrite=true"):
        export_base.main(["--backbone=tiny", f"--output_dir={tmp_path}"])
    export("--backbone=tiny", f"--output_dir={tmp_path}", "--overwrite=true", "--policy.dtype=float32")
    assert (tmp_path / "model.safetensors").is_file() and (tmp_path / "notes.txt").is_file()


def run_lerobot_train(base: Path, dataset_root: Path, output: Path, shared_dir: Path) -> str:
    args = [
        f"--policy.path={base}",
        "--peft.r=8",  # no --peft.target_modules: EmmaPolicy's defaults
        "--policy.device=cpu",
        "--dataset.repo_id=local/bridge_sample_emma",
        f"--dataset.root={dataset_root}",
        f"--steps={STEPS}",
        "--batch_size=2",
        "--num_workers=0",
        "--log_freq=1",
        f"--save_freq={STEPS}",
        f"--output_dir={output}",
    ]
    return run_module("lerobot.scripts.lerobot_train", args, shared_dir, output.parent)  # = lerobot-train


def load_like_lerobot_eval(checkpoint: Path) -> tuple[PeftModel, PreTrainedConfig, object, object]:
    """`make_policy`'s PEFT branch (adapter config -> base policy -> adapters), processors as in eval."""
    peft_config = PeftConfig.from_pretrained(str(checkpoint))
    config = PreTrainedConfig.from_pretrained(checkpoint)
    base = EmmaPolicy.from_pretrained(peft_config.base_model_name_or_path, config=config)
    policy = PeftModel.from_pretrained(base, str(checkpoint), config=peft_config)
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    return policy, config, pre, post


def test_peft_training_on_an_exported_tiny_base_and_eval(
    emma_dataset, emma_dataset_root, shared_dir, tmp_path
):
    """The acceptance path: export -> `lerobot-train --policy.path --peft.r` -> adapters -> eval rollout."""
    base = export(
        "--backbone=tiny",
        f"--output_dir={tmp_path / 'base'}",
        f"--dataset.root={emma_dataset_root}",
        "--dataset.repo_id=local/bridge_sample_emma",
        "--policy.dtype=float32",
        "--policy.max_new_tokens=8",
    )
    log = run_lerobot_train(base, emma_dataset_root, tmp_path / "train", shared_dir)
    assert [int(step) for step, _ in LOSS.findall(log)] == list(range(1, STEPS + 1)), log[-3000:]

    checkpoint = tmp_path / "train" / "checkpoints" / f"{STEPS:06d}" / "pretrained_model"
    files = {p.name for p in checkpoint.iterdir()}
    assert {"adapter_model.safetensors", "adapter_config.json", "config.json"} <= files
    assert "model.safetensors" not in files  # adapters only, no copy of the base
    adapter_config = json.loads((checkpoint / "adapter_config.json").read_text())
    assert adapter_config["base_model_name_or_path"] == str(base) and adapter_config["r"] == 8
    assert set(adapter_config["target_modules"]) == set(LLM_LINEAR)
    adapters, _ = tensors(checkpoint / "adapter_model.safetensors")
    assert all(".lora_A." in k or ".lora_B." in k for k in adapters) and len(adapters) == 2 * 7 * 2
    assert any(v.abs().sum() > 0 for k, v in adapters.items() if ".lora_B." in k)  # trained, not B = 0
    assert json.loads((checkpoint / "config.json").read_text())["use_peft"] is True

    policy, config, pre, post = load_like_lerobot_eval(checkpoint)
    loaded = {k: v for k, v in policy.state_dict().items() if ".lora_" in k}
    assert len(loaded) == len(adapters)
    assert all(torch.equal(loaded[k.replace(".weight", ".default.weight")], v) for k, v in adapters.items())
    with torch.inference_mode():
        actions = post(policy.select_action(pre(raw_batch(emma_dataset, [0, 7]))))
    assert actions.shape == (2, 7) and torch.isfinite(actions).all()

    env_pre, env_post = make_env_pre_post_processors(FakeBridgeEnvConfig(), config)
    env = make_vector_env(1, "dict")
    try:
        with torch.no_grad():
            result = rollout(env, policy, env_pre, env_post, pre, post, seeds=[0])
    finally:
        env.close()
    assert result["action"].shape == (1, EPISODE_STEPS, 7) and torch.isfinite(result["action"]).all()
    assert result["success"][:, -1].all() and len(policy.last_reasoning) == 1
