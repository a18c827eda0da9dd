"""The processor steps on actions, registered under the names checkpoints store: the raw gripper carried past
the (un)normaliser (OpenVLA leaves it raw; see `processor_emma`), the clip to [-1, 1], and a released
checkpoint's own `norm_stats` un-normalisation."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import EnvTransition, ProcessorStep, ProcessorStepRegistry, TransitionKey

from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer
from lerobot_emma.reasoning.normalization import BoundsQ99

logger = logging.getLogger(__name__)
GRIPPER_DIM = 6  # Bridge action layout: 6 end-effector deltas, then the gripper

# Complementary-data key under which the raw gripper column rides past the (un)normaliser.
RAW_GRIPPER = "_emma_raw_gripper"


@dataclass
class _ActionStep(ProcessorStep):
    """A step that rewrites only the action: features unchanged, nothing to save."""

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="emma_stash_gripper")
@dataclass
class EmmaStashGripperStep(_ActionStep):
    """Before the (un)normaliser: copy the raw gripper column (last dim of (B, 7) or (B, K, 7)) aside."""

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if action is None:
            return transition
        data = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        data[RAW_GRIPPER] = torch.as_tensor(action)[..., GRIPPER_DIM].clone()
        transition = transition.copy()
        transition[TransitionKey.COMPLEMENTARY_DATA] = data
        return transition


@dataclass
class _RestoreGripperStep(_ActionStep):
    """After the (un)normaliser: put the gripper column `emma_stash_gripper` kept back, and drop it."""

    def finish(self, action: torch.Tensor) -> torch.Tensor:
        """The action once the raw gripper is back (subclasses clip it)."""
        return action

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if action is None:
            return transition
        data = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        if RAW_GRIPPER not in data:
            raise KeyError(f"{type(self).__name__} needs emma_stash_gripper before the (un)normaliser")
        action = torch.as_tensor(action).clone()
        action[..., GRIPPER_DIM] = data.pop(RAW_GRIPPER).to(action.device, action.dtype)
        transition = transition.copy()
        transition[TransitionKey.ACTION] = self.finish(action)
        transition[TransitionKey.COMPLEMENTARY_DATA] = data
        return transition


@ProcessorStepRegistry.register(name="emma_clamp_action")
@dataclass
class EmmaClampActionStep(_RestoreGripperStep):
    """After the normaliser: the raw gripper back (OpenVLA's mask), the action clipped to [-1, 1]."""

    def finish(self, action: torch.Tensor) -> torch.Tensor:
        return action.clamp(-1.0, 1.0)


@ProcessorStepRegistry.register(name="emma_gripper_passthrough")
@dataclass
class EmmaGripperPassthroughStep(_RestoreGripperStep):
    """After the unnormaliser: the predicted gripper back as the model wrote it."""


@ProcessorStepRegistry.register(name="emma_unnormalize_norm_stats")
@dataclass
class EmmaNormStatsUnnormalizeStep(_ActionStep):
    """Instead of the dataset unnormaliser (`--policy.action_statistics=checkpoint`): a released
    checkpoint's own `norm_stats[unnorm_key]`, bit for bit as OpenVLA's `predict_action` (`openvla.md`
    §8): `where(mask, 0.5 * (a + 1) * (q99 - q01) + q01, a)` in float64 on the exact bin centres, then
    float32. The policy hands over float32 bin centres; each is read back as the float64 centre it rounds.
    Dims outside the mask (the gripper) pass as the policy wrote them."""

    unnorm_key: str = ""
    q01: list[float] = field(default_factory=list)
    q99: list[float] = field(default_factory=list)
    mask: list[bool] = field(default_factory=list)
    n_action_bins: int = 256

    @classmethod
    def from_norm_stats(
        cls, norm_stats: dict[str, Any] | None, unnorm_key: str, n_action_bins: int
    ) -> EmmaNormStatsUnnormalizeStep:
        """The step for `norm_stats[unnorm_key]["action"]` (empty key: the only entry)."""
        if not norm_stats:
            raise ValueError(
                "--policy.action_statistics=checkpoint: the backbone checkpoint has no norm_stats in its "
                "config.json (use the dataset's statistics: --policy.action_statistics=dataset)"
            )
        key = unnorm_key or None
        bounds = BoundsQ99.from_norm_stats(norm_stats, key)
        key = key or next(iter(norm_stats))
        return cls(key, bounds.q01.tolist(), bounds.q99.tolist(), bounds.mask.tolist(), n_action_bins)

    def __post_init__(self) -> None:
        mask = np.asarray(self.mask, dtype=bool)
        self._bounds = BoundsQ99(np.asarray(self.q01), np.asarray(self.q99), mask, np.zeros_like(mask))
        self._action_tokenizer = ActionTokenizer(n_bins=self.n_action_bins)
        logger.info("emma: actions un-normalised with the checkpoint's norm_stats[%r]", self.unnorm_key)

    def get_config(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if action is None:
            return transition
        action = torch.as_tensor(action)
        mask = self._bounds.mask
        values = action.detach().cpu().double().numpy()
        values[..., mask] = self._action_tokenizer.exact_centres(values[..., mask])
        transition = transition.copy()
        transition[TransitionKey.ACTION] = torch.from_numpy(self._bounds.unnormalize(values)).to(
            action.device, torch.float32
        )
        return transition
