"""Helpers of the policy and simulator tests (a module of its own: conftest files are not importable by
name; `tests/` is on `sys.path` because of `tests/conftest.py`)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch
from forkserver import fork_server
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.utils.collate import lerobot_collate_fn

from lerobot_emma.policy.configuration_emma import EmmaConfig


def tiny_config(tokenizer: Path, **overrides) -> EmmaConfig:
    """A float32 tiny-backbone config on CPU, with the real Llama-2 tokenizer; `overrides` win."""
    defaults = {
        "backbone": "tiny",
        "tokenizer_path": str(tokenizer),
        "device": "cpu",
        "dtype": "float32",
        "push_to_hub": False,
        "max_new_tokens": 48,
    }
    return EmmaConfig(**{**defaults, **overrides})


def training_dataset(
    config: EmmaConfig, root: Path, repo_id: str = "local/bridge_sample_emma"
) -> LeRobotDataset:
    """The dataset as `lerobot-train` loads it for `config` (the next actions of `action_delta_indices`)."""
    meta = LeRobotDataset(repo_id, root=root).meta
    return LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(config, meta))


def raw_batch(dataset: LeRobotDataset, indices: list[int]) -> dict:
    """A collated batch of frames, collated as `lerobot-train` does (images in [0, 1])."""
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(dataset, indices), batch_size=len(indices), collate_fn=lerobot_collate_fn
    )
    return next(iter(loader))


def run_module(module: str, args: list[str], shared_dir: Path, cwd: Path) -> str:
    """`python -m module *args` offline with the shared data (what a console script runs), in a process of
    its own forked from a warm interpreter (`forkserver`); the log.

    Fails the test with the log's tail when the command fails.
    """
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "EMMA_SHARED": str(shared_dir)}
    log = Path(tempfile.mkstemp(prefix="run_module_", suffix=".log", dir=cwd)[1])
    code = fork_server(env).run(module, args, cwd, env, log, timeout=600)
    text = log.read_text(errors="replace")
    log.unlink()
    assert code == 0, text[-3000:]
    return text


def write_released_checkpoint(folder: Path, tokenizer: Path, norm_stats: dict) -> Path:
    """A tiny random OpenVLA saved as the Hub checkpoints are: `config.json` with `norm_stats`, the
    weights, `tokenizer.model`."""
    import shutil

    from lerobot_emma.model import OpenVLAModel
    from lerobot_emma.model import tiny_config as tiny_backbone_config

    torch.manual_seed(11)
    model = OpenVLAModel.from_config(tiny_backbone_config())
    model.config.norm_stats = norm_stats
    model.save_pretrained(folder)
    shutil.copy(tokenizer, folder / "tokenizer.model")
    return folder
