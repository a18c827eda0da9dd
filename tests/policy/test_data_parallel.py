"""Two-process data-parallel `lerobot-train` on CPU (gloo) through `torchrun`, the README's launcher."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from policy_fixtures import raw_batch, run_module

from lerobot_emma.policy.modeling_emma import EmmaPolicy

LEROBOT_TRAIN = Path(sys.executable).parent / "lerobot-train"


@pytest.mark.parametrize("flags", [[], ["--policy.lora_rank=4"]], ids=["full", "lora"])
def test_torchrun_trains_on_two_processes_and_the_checkpoint_acts(
    flags, emma_dataset_root: Path, shared_dir: Path, tmp_path: Path
):
    output = tmp_path / "train"
    log = run_module(
        "torch.distributed.run",  # = torchrun
        [
            "--nproc_per_node=2", str(LEROBOT_TRAIN), "--policy.type=emma", "--policy.backbone=tiny",
            "--policy.dtype=float32", "--policy.device=cpu", "--policy.push_to_hub=false", *flags,
            "--dataset.repo_id=local/bridge_sample_emma", f"--dataset.root={emma_dataset_root}",
            "--num_workers=0", "--steps=4", "--batch_size=2", "--log_freq=2", "--save_freq=4",
            f"--output_dir={output}",
        ],
        shared_dir,
        tmp_path,
    )  # fmt: skip
    assert "Effective batch size: 2 x 2 = 4" in log, log[-3000:]
    assert log.count("Checkpoint policy after step 4") == 1  # the main process saves, alone
    assert sorted(p.name for p in (output / "checkpoints").iterdir()) == ["000004", "last"]

    checkpoint = output / "checkpoints" / "000004" / "pretrained_model"
    policy = EmmaPolicy.from_pretrained(checkpoint).eval()
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    dataset = LeRobotDataset("local/bridge_sample_emma", root=emma_dataset_root)
    policy.config.max_new_tokens = 16  # enough to reach the forced-action fallback quickly
    actions = policy.select_action(pre(raw_batch(dataset, [0, 5])))
    assert actions.shape == (2, 7) and torch.isfinite(actions).all() and actions.abs().max() <= 1
