"""The action-token grid a policy acts on: what the env gets when a policy predicts an action exactly.
The demos are replayed on it (`record`) and the scripted expert runs on it (`references`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_emma.envs.recorder import ExpertActor
from lerobot_emma.study.common import REPO_ID, normalization_mapping


@dataclass(frozen=True)
class PolicyGrid:
    """The real preprocessor's action steps (raw gripper aside, normalisation with a dataset's statistics,
    clip), the action-token bins and back to their centres, the real postprocessor's (unnormalisation,
    gripper as predicted)."""

    to_model: list
    to_env: list
    action_tokenizer: Any
    name: str

    @classmethod
    def from_dataset(cls, root: Path, n_bins: int, action_mode: str) -> PolicyGrid:
        from lerobot.configs import NormalizationMode
        from lerobot.datasets import LeRobotDataset
        from lerobot.processor import NormalizerProcessorStep, UnnormalizerProcessorStep
        from lerobot.utils.feature_utils import dataset_to_policy_features

        from lerobot_emma.policy import action_steps as emma
        from lerobot_emma.policy.configuration_emma import EmmaConfig
        from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors
        from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer

        meta = LeRobotDataset(REPO_ID, root=root).meta
        mapping = {k: NormalizationMode(v) for k, v in normalization_mapping(action_mode).items()}
        config = EmmaConfig(
            backbone="tiny",
            device="cpu",
            dtype="float32",
            n_action_bins=n_bins,
            normalization_mapping=mapping,
        )
        config.output_features = {"action": dataset_to_policy_features(meta.features)["action"]}
        pre, post = make_emma_pre_post_processors(config, dataset_stats=meta.stats)
        model_side = (emma.EmmaStashGripperStep, NormalizerProcessorStep, emma.EmmaClampActionStep)
        env_side = (emma.EmmaStashGripperStep, UnnormalizerProcessorStep, emma.EmmaGripperPassthroughStep)
        return cls(
            [step for step in pre.steps if isinstance(step, model_side)],
            [step for step in post.steps if isinstance(step, env_side)],
            ActionTokenizer(vocab_size=32000, n_bins=n_bins),
            f"{action_mode} + {n_bins}-bin action tokens of {root.name}",
        )

    def __call__(self, action: np.ndarray) -> np.ndarray:
        normalised = _through(self.to_model, torch.as_tensor(action, dtype=torch.float32)[None])
        centres = self.action_tokenizer.decode(self.action_tokenizer.encode(normalised))
        return _through(self.to_env, centres)[0].numpy().astype(np.float32)

    def __str__(self) -> str:
        return self.name


class QuantisedExpert(ExpertActor):
    """The scripted expert whose every action goes the way a policy's does (`PolicyGrid`). The expert
    keeps aiming from its own commands, as a policy that predicts the demonstrated action for what it sees
    would."""

    def __init__(self, grid: PolicyGrid) -> None:
        super().__init__()
        self.grid = grid

    def executed(self, action: np.ndarray) -> np.ndarray:
        return self.grid(action)


def _through(steps: list, action: torch.Tensor) -> torch.Tensor:
    """Run processor steps on a transition that holds only an action."""
    from lerobot.processor import TransitionKey
    from lerobot.processor.converters import create_transition

    transition = create_transition(observation={}, action=action)
    for step in steps:
        transition = step(transition)
    return transition[TransitionKey.ACTION]
