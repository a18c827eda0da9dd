"""`--robot.type=simpler_bridge`: the Bridge sim as a LeRobot robot, driven as hardware is driven.

LeRobot's `RobotClient` (async inference), `lerobot-rollout` and `lerobot-record` talk to a `Robot`:
named motor values and camera frames in, named actions out. This robot wraps one `SimplerBridgeEnv`
(the same env `lerobot-eval --env.type=simpler_bridge` builds, from the same `SimplerBridgeEnvConfig`),
so the serving stack is tested end to end without a WidowX:

- observation: the Bridge 7-D end-effector state as `x, y, z, roll, pitch, yaw, gripper`, the camera frame
  under `camera_name` (`observation.images.image_0` once LeRobot names it), and, with
  `include_gripper_pixel`, the privileged gripper pixel as `gripper_px.x`, `gripper_px.y` (fractions of
  width/height; `emma-serve --gripper-pixel=robot` reads them, see `lerobot_emma.serve`);
- action: the Bridge 7-D delta `dx .. dyaw, gripper` (gripper 0..1, 1 = open).

An episode ends on success or after `episode_length` actions; the robot then records it in `episodes`
and resets onto the next layout (`episode + 1`), as a person resets a real table.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot

from lerobot_emma import schema
from lerobot_emma.envs.simpler_bridge import GRIPPER_PX_KEY, SimplerBridgeEnvConfig

logger = logging.getLogger(__name__)


@RobotConfig.register_subclass("simpler_bridge")
@dataclass(kw_only=True)
class SimplerBridgeRobotConfig(RobotConfig):
    """The sim robot's settings; the env fields mean what they mean in `SimplerBridgeEnvConfig`."""

    # Short task name or full ManiSkill id, as `--env.task`.
    task: str = "put_carrot_on_plate"
    # Layout (and seed) of the first episode, as `lerobot-eval`'s `--seed`; the next ones follow.
    episode: int = 0
    # Actions per episode before it is cut; None = the task's own limit.
    episode_length: int | None = None
    observation_height: int = 256
    observation_width: int = 256
    camera_name: str = "image_0"
    # Report the privileged gripper pixel as two motor-like values, `gripper_px.x` and `gripper_px.y`.
    include_gripper_pixel: bool = True
    action_scale: float = 1.0

    def env_config(self) -> SimplerBridgeEnvConfig:
        """The env config `lerobot-eval` would build with the same flags."""
        return SimplerBridgeEnvConfig(
            task=self.task,
            episode_length=self.episode_length,
            observation_height=self.observation_height,
            observation_width=self.observation_width,
            camera_name=self.camera_name,
            include_gripper_pixel=self.include_gripper_pixel,
            action_scale=self.action_scale,
        )


@dataclass
class EpisodeResult:
    """One finished episode of the sim robot."""

    episode: int
    steps: int
    success: bool


class SimplerBridgeRobot(Robot):
    """A `SimplerBridgeEnv` behind LeRobot's `Robot` interface (see the module docstring)."""

    config_class = SimplerBridgeRobotConfig
    name = "simpler_bridge"

    def __init__(self, config: SimplerBridgeRobotConfig) -> None:
        super().__init__(config)
        self.config = config
        self.env_config = config.env_config()
        self.env: Any = None
        self.episode = config.episode
        self.steps = 0  # actions sent in this episode
        self.episodes: list[EpisodeResult] = []
        self._observation: dict[str, Any] | None = None

    @property
    def observation_features(self) -> dict:
        features: dict[str, Any] = dict.fromkeys(schema.POSE_NAMES, float)
        if self.config.include_gripper_pixel:
            features.update(dict.fromkeys(schema.ROBOT_GRIPPER_PX, float))
        features[self.config.camera_name] = (self.config.observation_height, self.config.observation_width, 3)
        return features

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(schema.ACTION_NAMES, float)

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        """Build the sim (the same constructor arguments as `lerobot-eval`'s env) and start an episode."""
        from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv  # imports the simulator

        if self.env is None:
            self.env = SimplerBridgeEnv(**self.env_config.env_kwargs)
            self._reset()

    def calibrate(self) -> None:
        """Nothing to calibrate in a simulator."""

    def configure(self) -> None:
        """Nothing to configure in a simulator."""

    def get_observation(self) -> dict[str, Any]:
        self._require_connected()
        raw = self._observation
        state = np.asarray(raw["agent_pos"], dtype=np.float32)
        observation: dict[str, Any] = {
            name: float(value) for name, value in zip(schema.POSE_NAMES, state, strict=True)
        }
        if self.config.include_gripper_pixel:
            pixel = np.asarray(raw[GRIPPER_PX_KEY], dtype=np.float32)
            observation.update(
                {name: float(v) for name, v in zip(schema.ROBOT_GRIPPER_PX, pixel, strict=True)}
            )
        observation[self.config.camera_name] = raw["pixels"][self.config.camera_name]
        return observation

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        """Step the sim with `action` (named as `action_features`); a finished episode is recorded and the
        next layout set up."""
        self._require_connected()
        missing = [name for name in schema.ACTION_NAMES if name not in action]
        if missing:
            raise ValueError(f"action lacks {missing}; the sim robot takes {list(schema.ACTION_NAMES)}")
        values = np.asarray([float(action[name]) for name in schema.ACTION_NAMES], dtype=np.float32)
        self._observation, _, terminated, _, info = self.env.step(values)
        self.steps += 1
        if terminated or self.steps >= self.env_config.episode_length:
            result = EpisodeResult(self.episode, self.steps, bool(info["is_success"]))
            logger.info("sim robot: episode %d ended after %d steps, success=%s", *vars(result).values())
            self.episodes.append(result)
            self.episode += 1
            self._reset()
        return {name: float(v) for name, v in zip(schema.ACTION_NAMES, values, strict=True)}

    def disconnect(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def _reset(self) -> None:
        self._observation, _ = self.env.reset(seed=self.episode)
        self.steps = 0

    def _require_connected(self) -> None:
        if self.env is None:
            raise RuntimeError("the sim robot is not connected: call connect() first")
