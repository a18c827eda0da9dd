"""`lerobot-train --policy.type=emma --policy.backbone=tiny` on the built sample: it runs and learns, with and
without internal LoRA."""

from __future__ import annotations

import re
from pathlib import Path

import torch
from policy_fixtures import run_module
from safetensors import safe_open

from lerobot_emma.policy.modeling_emma import EmmaPolicy

LOSS = re.compile(r"step:(\d+) .*? loss:([0-9.]+)")


def lerobot_train(dataset_root: Path, shared_dir: Path, output: Path, *flags: str) -> str:
    """Run `lerobot-train --policy.type=emma --policy.backbone=tiny` on the built sample; returns the log."""
    args = [
        "--policy.type=emma",
        "--policy.backbone=tiny",  # tokenizer: the tiny default under $EMMA_SHARED
        "--policy.dtype=float32",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--dataset.repo_id=local/bridge_sample_emma",
        f"--dataset.root={dataset_root}",
        "--num_workers=0",
        f"--output_dir={output}",
        *flags,
    ]
    return run_module("lerobot.scripts.lerobot_train", args, shared_dir, output.parent)  # = lerobot-train


def test_lerobot_train_runs_and_the_loss_falls(emma_dataset_root: Path, shared_dir: Path, tmp_path: Path):
    output = tmp_path / "train"
    flags = ["--steps=20", "--batch_size=4", "--log_freq=5", "--save_freq=20"]
    log = lerobot_train(emma_dataset_root, shared_dir, output, *flags)
    losses = [(int(step), float(loss)) for step, loss in LOSS.findall(log)]
    assert [step for step, _ in losses] == [5, 10, 15, 20], log[-3000:]
    assert losses[-1][1] < losses[0][1], losses
    checkpoint = output / "checkpoints" / "000020" / "pretrained_model"
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (checkpoint / name).is_file(), name
    assert isinstance(EmmaPolicy.from_pretrained(checkpoint), EmmaPolicy)


def test_lerobot_train_with_internal_lora_saves_only_adapters(
    emma_dataset_root: Path, shared_dir: Path, tmp_path: Path
):
    output = tmp_path / "train"
    flags = ["--policy.lora_rank=4", "--steps=2", "--batch_size=2", "--log_freq=1", "--save_freq=2"]
    log = lerobot_train(emma_dataset_root, shared_dir, output, *flags)
    assert [int(step) for step, _ in LOSS.findall(log)] == [1, 2], log[-3000:]
    checkpoint = output / "checkpoints" / "000002" / "pretrained_model"
    with safe_open(checkpoint / "model.safetensors", framework="pt") as handle:
        saved = {k: handle.get_tensor(k) for k in handle.keys()}  # noqa: SIM118
    assert saved and all(".lora_A." in k or ".lora_B." in k for k in saved)
    assert any(v.abs().sum() > 0 for k, v in saved.items() if ".lora_B." in k)  # trained (B starts at 0)
    loaded = EmmaPolicy.from_pretrained(checkpoint)
    state = loaded.state_dict()
    assert all(torch.equal(state[k], v) for k, v in saved.items())


def test_lerobot_train_ecot_trains_on_the_datasets_ecot_columns(
    emma_dataset_root: Path, shared_dir: Path, tmp_path: Path
):
    output = tmp_path / "train"
    flags = ["--policy.cot_format=ecot", "--steps=4", "--batch_size=2", "--log_freq=2", "--save_freq=4"]
    log = lerobot_train(emma_dataset_root, shared_dir, output, *flags)
    assert [int(step) for step, _ in LOSS.findall(log)] == [2, 4], log[-3000:]
    policy = EmmaPolicy.from_pretrained(output / "checkpoints" / "000004" / "pretrained_model")
    assert policy.config.cot_format == "ecot"


def test_lerobot_train_with_stale_reasoning_reads_its_datasets_frames(
    emma_dataset_root: Path, shared_dir: Path, tmp_path: Path
):
    """The preprocessor `lerobot-train` builds gets the dataset's frames: the policy's forward refuses a
    batch without stale samples when the option is on, so a run that trains applied it."""
    output = tmp_path / "train"
    stale = ["--policy.stale_reasoning_prob=0.5", "--policy.stale_reasoning_max_steps=6"]
    scopes = ["--policy.stale_reasoning_scopes=[all_reasoning]"]
    flags = [*stale, *scopes, "--steps=2", "--batch_size=2", "--log_freq=1", "--save_freq=2"]
    log = lerobot_train(emma_dataset_root, shared_dir, output, *flags)
    assert [int(step) for step, _ in LOSS.findall(log)] == [1, 2], log[-3000:]
    config = EmmaPolicy.from_pretrained(output / "checkpoints" / "000002" / "pretrained_model").config
    assert (config.stale_reasoning_max_steps, config.stale_reasoning_scopes) == (6, ["all_reasoning"])
