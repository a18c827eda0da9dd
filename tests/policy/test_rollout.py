"""`EmmaPolicy.select_action` driven by LeRobot's own eval loop (`lerobot_eval.rollout`).

`rollout()` takes a gymnasium `VectorEnv` directly, so no env plugin or `EnvConfig` registration is needed:
the test builds the vector env the way `EnvConfig.create_envs` does (`SyncVectorEnv`, `SAME_STEP` autoreset,
each sub-env behind `FreezeAfterEpisodeEnd`) around a numpy-only Bridge-like env (`fake_bridge_env`), and
loads the policy and its processors from a saved checkpoint the way `lerobot-eval` does
(`make_pre_post_processors` with the `device_processor` / `rename_observations_processor` overrides, env
processors from `make_env_pre_post_processors`). What is checked is the wiring: observation keys, the task
string, the (B, 7) action contract and the success bookkeeping, not the quality of a random-weight policy.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import torch
from fake_bridge_env import EPISODE_STEPS, IMAGE_SIZE, TASK, FakeBridgeEnvConfig, make_vector_env
from lerobot.envs.factory import make_env_pre_post_processors
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_pre_post_processors
from lerobot.scripts.lerobot_eval import rollout

from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.reasoning.cot import ParsedReasoning


@pytest.fixture
def emma_checkpoint(make_tiny, tmp_path: Path) -> Path:
    """A tiny random-weight policy saved with its processors, as `lerobot-train` leaves a checkpoint."""
    policy, pre, post = make_tiny()
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path)
    return tmp_path


def load_for_eval(checkpoint: Path, rename_map: dict[str, str]) -> tuple[EmmaPolicy, Any, Any]:
    """Policy + processors loaded the way `lerobot_eval.eval_main` does, with its by-name overrides."""
    policy = EmmaPolicy.from_pretrained(checkpoint)
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=policy.config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={
            "device_processor": {"device": str(policy.config.device)},
            "rename_observations_processor": {"rename_map": rename_map},
        },
    )
    return policy, pre, post


def test_preprocess_observation_maps_the_env_keys():
    """Which env layout reaches the policy's camera key without a rename (LeRobot hard-codes the map)."""
    for layout, image_key in (("dict", "observation.images.image_0"), ("single", "observation.image")):
        env = make_vector_env(1, layout)
        observation, _ = env.reset(seed=0)
        mapped = preprocess_observation(observation)
        assert set(mapped) == {image_key, "observation.state"}, (layout, sorted(mapped))
        assert mapped[image_key].shape == (1, 3, IMAGE_SIZE, IMAGE_SIZE)
        assert mapped[image_key].dtype == torch.float32 and mapped[image_key].max() <= 1.0
        assert list(env.call("task_description")) == [TASK]
        env.close()


def test_a_bare_pixels_env_needs_the_rename_map(emma_checkpoint: Path):
    """Without `--rename_map` the policy's pack step names the missing camera instead of failing later."""
    _, pre, _ = load_for_eval(emma_checkpoint, rename_map={})
    env = make_vector_env(1, "single")
    observation, _ = env.reset(seed=0)
    env.close()
    with pytest.raises(KeyError, match=re.escape("observation.images.image_0")):
        pre({**preprocess_observation(observation), "task": [TASK]})


@pytest.mark.parametrize(
    ("n_envs", "image_layout", "rename_map"),
    [
        (2, "dict", {}),
        (1, "single", {"observation.image": "observation.images.image_0"}),
    ],
    ids=["pixels/image_0-2envs", "pixels-renamed-1env"],
)
def test_lerobot_rollout_drives_select_action(
    emma_checkpoint: Path, n_envs: int, image_layout: str, rename_map: dict[str, str]
):
    policy, pre, post = load_for_eval(emma_checkpoint, rename_map)
    env_pre, env_post = make_env_pre_post_processors(FakeBridgeEnvConfig(), policy.config)
    assert len(env_pre) == 0 and len(env_post) == 0  # identity for a generic env, as lerobot-eval uses

    calls: list[tuple[tuple[int, ...], Any]] = []
    select_action = policy.select_action

    def recording_select_action(batch: dict[str, Any]) -> torch.Tensor:
        """Record what `rollout` hands the policy (after the processors) and what it gets back."""
        actions = select_action(batch)
        calls.append((tuple(actions.shape), batch.get("task")))
        return actions

    policy.select_action = recording_select_action  # type: ignore[method-assign]
    env = make_vector_env(n_envs, image_layout)
    try:
        with torch.no_grad():
            result = rollout(env, policy, env_pre, env_post, pre, post, seeds=list(range(n_envs)))
    finally:
        env.close()

    assert calls == [((n_envs, 7), [TASK] * n_envs)] * EPISODE_STEPS  # task from env.call("task_description")
    actions = result["action"]
    assert actions.shape == (n_envs, EPISODE_STEPS, 7) and torch.isfinite(actions).all()
    assert result["done"][:, -1].all() and result["success"][:, -1].all()  # via info["final_info"]
    assert len(policy.last_reasoning) == n_envs
    assert all(isinstance(r, ParsedReasoning) for r in policy.last_reasoning)
