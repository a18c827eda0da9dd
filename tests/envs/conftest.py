"""Fixtures of the simulator tests. Everything that needs ManiSkill goes through `sim_ready`, which skips
with the reason (mani-skill not installed, no Vulkan device SAPIEN supports, no Bridge assets) and the fix.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy
from policy_fixtures import tiny_config

from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors
from lerobot_emma.utils.paths import shared_dir

# ManiSkill reads MS_ASSET_DIR once, at import: point it at the shared assets before anything imports it.
os.environ.setdefault("MS_ASSET_DIR", str(shared_dir() / "data" / "maniskill_bridge_assets"))

EPISODE_STEPS = 8  # recorded test episodes: short, so CI stays fast (the expert needs ~35 to finish)


@pytest.fixture(scope="session")
def sim_ready(maniskill_assets: Path) -> None:
    """Skip (naming the missing piece and the fix) unless the Bridge twins can run here."""
    from lerobot_emma.envs.maniskill_bridge import SimSetupError, check_sim_setup

    try:
        check_sim_setup()
    except SimSetupError as error:
        pytest.skip(f"simulator not set up: {error}")


@pytest.fixture(scope="session")
def carrot_env(sim_ready: None) -> Iterator:
    """One carrot env for the session (the first ManiSkill env in a process costs ~9 s, later ones ~1 s)."""
    from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv

    env = SimplerBridgeEnv("put_carrot_on_plate", terminate_on_success=False)
    yield env
    env.close()


@pytest.fixture(scope="session")
def sim_dataset(sim_ready: None, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short expert episodes (seeds 0 and 1) recorded with `emma-record-expert` into a dataset."""
    from lerobot_emma.envs.recorder import main

    root = tmp_path_factory.mktemp("sim") / "sim_expert"
    args = [
        "--tasks=[put_carrot_on_plate]",
        "--episodes_per_task=2",
        f"--episode_length={EPISODE_STEPS}",
        "--keep_failures=true",
        f"--dataset.root={root}",
        "--dataset.repo_id=local/sim_expert",
        "--dataset.use_videos=false",
    ]
    assert main(args) == 0
    return root


@pytest.fixture(scope="session")
def tiny_checkpoint(sim_dataset: Path, llama2_tokenizer_model: Path, tmp_path_factory) -> Path:
    """A tiny random-weight Emma policy with processors fitted to the recorded sim demos."""
    torch.manual_seed(0)
    config = tiny_config(llama2_tokenizer_model, max_new_tokens=32)
    meta = LeRobotDataset("local/sim_expert", root=sim_dataset).meta
    policy = make_policy(config, ds_meta=meta)
    pre, post = make_emma_pre_post_processors(config, dataset_stats=meta.stats)
    checkpoint = tmp_path_factory.mktemp("emma") / "checkpoint"
    for part in (policy, pre, post):
        part.save_pretrained(checkpoint)
    return checkpoint
