"""emma-viz rollout: LeRobot's `rollout` hooks collect frames + reasoning; markers land where the policy said.

A numpy-only env and a scripted policy with known outputs stand in for the simulator and the model, so
the drawing can be checked pixel by pixel; the simulator run is in tests/envs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import av
import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from lerobot.envs.utils import freeze_after_episode_end
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from PIL import Image

from lerobot_emma.reasoning.cot import ParsedReasoning
from lerobot_emma.viz.overlay import LOOKAHEAD_COLOUR, segment_colour
from lerobot_emma.viz.rollout import run_episode, save_summary, step_caption, write_rollout

TASK = "put carrot on plate"
STEPS = 4  # the env succeeds after this many steps
IMAGE = 64
SIZE = 256


class GreyEnv(gym.Env):
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self) -> None:
        super().__init__()
        self.task_description = self.task = TASK
        self.observation_space = gym.spaces.Dict(
            {"pixels": gym.spaces.Dict({"image_0": gym.spaces.Box(0, 255, (IMAGE, IMAGE, 3), np.uint8)})}
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)
        self._t = 0

    def _observation(self) -> dict[str, Any]:
        return {"pixels": {"image_0": self.render()}}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self._t = 0
        return self._observation(), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self._t += 1
        done = self._t >= STEPS
        return self._observation(), float(done), done, False, {"is_success": done}

    def render(self) -> np.ndarray:
        return np.full((IMAGE, IMAGE, 3), 90, dtype=np.uint8)


class ScriptedPolicy(torch.nn.Module):
    """Says a known subtask and look-ahead pixel (moving right each step), as `EmmaPolicy` exposes them."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0
        self.last_reasoning: list[ParsedReasoning] = []
        self.last_gripper_px: list[tuple[int, int] | None] = []
        self.last_refreshed: list[bool] = []
        self.last_staleness: list[int] = []

    def reset(self) -> None:
        self.calls = 0

    def select_action(self, batch: dict[str, Any]) -> torch.Tensor:
        self.last_reasoning = [
            ParsedReasoning(
                subtask=f"reach the carrot {self.calls}",
                reason="the gripper is open",
                gripper_next=(56 + 28 * self.calls, 112),
                movement="move forward",
                complete=True,
            )
        ]
        self.last_gripper_px = [(28, 168)]
        self.last_refreshed = [self.calls % 2 == 0]  # regenerated every other step
        self.last_staleness = [self.calls % 2]
        self.calls += 1
        return torch.full((1, 7), 0.25)


def identity_processors() -> tuple[Any, Any, Any, Any]:
    def observations() -> PolicyProcessorPipeline:
        return PolicyProcessorPipeline(steps=[])

    def actions() -> PolicyProcessorPipeline:
        return PolicyProcessorPipeline(
            steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
        )

    return observations(), observations(), observations(), actions()  # env pre/post, policy pre/post


def vector_env() -> gym.vector.SyncVectorEnv:
    def one() -> gym.Env:
        return gym.wrappers.TimeLimit(GreyEnv(), max_episode_steps=STEPS + 2)

    return gym.vector.SyncVectorEnv([freeze_after_episode_end(one)], autoreset_mode=AutoresetMode.SAME_STEP)


def test_rollout_frames_show_what_the_policy_said(tmp_path: Path):
    env = vector_env()
    try:
        steps, success, task = run_episode(env, ScriptedPolicy(), identity_processors(), seed=0)
    finally:
        env.close()
    assert success and task == TASK and len(steps) == STEPS
    assert [s.reasoning.subtask for s in steps] == [f"reach the carrot {t}" for t in range(STEPS)]
    np.testing.assert_allclose(steps[0].action, 0.25)

    record = write_rollout(steps, success, task, tmp_path, episode=0, size=SIZE, fps=5)
    assert record["success"] and record["steps"] == STEPS
    assert record["reasoning"][2]["gripper_next"] == (112, 112)
    assert record["refreshed"] == [True, False, True, False]
    assert record["staleness"] == [0, 1, 0, 1]
    assert "Reasoning: from 1 step ago" in step_caption(steps[1], task)
    assert "Reasoning: regenerated" in step_caption(steps[2], task)
    with av.open(str(tmp_path / "rollout_episode0.mp4")) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == STEPS and frames[0].shape[1] == SIZE

    first = np.asarray(Image.open(tmp_path / "rollout_episode0_first.png"))
    ring = first[SIZE // 2, round(56 / 224 * SIZE) - SIZE // 48 + 1]  # left edge of the look-ahead ring
    assert tuple(ring) == LOOKAHEAD_COLOUR
    dot = first[round(168 / 224 * SIZE), round(28 / 224 * SIZE)]  # current gripper, success colour
    assert tuple(dot) == segment_colour(0)
    assert tuple(first[10, SIZE - 10]) == (90, 90, 90)  # untouched background

    summary = json.loads(save_summary([record], tmp_path).read_text())
    assert summary["success_rate"] == 1.0 and summary["episodes"][0]["video"] == "rollout_episode0.mp4"
