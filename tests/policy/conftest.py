"""Fixtures of the policy tests: the Emma dataset built from the real Bridge sample, a tiny policy."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy
from policy_fixtures import tiny_config

from lerobot_emma.convert import BuildConfig, build
from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors

REPO_ID = "local/bridge_sample_emma"


@pytest.fixture(scope="session")
def emma_dataset_root(bridge_rlds_sample: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("emma_ds") / "ds"
    build(BuildConfig(data_dir=bridge_rlds_sample, root=root, use_videos=False))
    return root


@pytest.fixture(scope="session")
def emma_dataset(emma_dataset_root: Path) -> LeRobotDataset:
    return LeRobotDataset(REPO_ID, root=emma_dataset_root)


@pytest.fixture
def make_tiny(emma_dataset: LeRobotDataset, llama2_tokenizer_model: Path):
    """Build (policy, preprocessor, postprocessor) as `lerobot-train` does, from the built dataset."""

    def _make(**overrides):
        torch.manual_seed(0)
        config = tiny_config(llama2_tokenizer_model, **overrides)
        policy = make_policy(config, ds_meta=emma_dataset.meta)
        pre, post = make_emma_pre_post_processors(config, dataset_stats=emma_dataset.meta.stats)
        return policy, pre, post

    return _make
