"""Helpers of the serving tests: a tiny checkpoint, a scripted robot, and LeRobot's real `RobotClient`
driving a robot through `emma-serve` on loopback."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.async_inference import robot_client
from lerobot.async_inference.configs import RobotClientConfig
from lerobot.async_inference.robot_client import RobotClient
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot
from policy_fixtures import tiny_config

from lerobot_emma import schema
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors
from lerobot_emma.serve.server import Running, ServeConfig, start_server

IMAGE_SIZE = 64
CONNECTING = threading.Lock()
TASKS = ("put carrot on plate", "put the spoon on the towel", "stack the green block on the yellow block")


def write_tiny_checkpoint(folder: Path, tokenizer: Path, **overrides: Any) -> Path:
    """A tiny random-weight Emma policy (64x64 camera `image_0`, 7-D state) with hand-set statistics,
    saved as `lerobot-train` saves one."""
    torch.manual_seed(0)
    config = tiny_config(tokenizer, tiny_patch_size=28, max_new_tokens=24, **overrides)
    config.input_features = {
        config.camera_key: PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMAGE_SIZE, IMAGE_SIZE)),
        schema.STATE: PolicyFeature(type=FeatureType.STATE, shape=(7,)),
    }
    config.output_features = {schema.ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    stats = {key: _stats(7, scale) for key, scale in ((schema.STATE, 0.3), (schema.ACTION, 0.02))}
    policy = EmmaPolicy(config)
    pre, post = make_emma_pre_post_processors(config, dataset_stats=stats)
    for part in (policy, pre, post):
        part.save_pretrained(folder)
    return folder


def _stats(dim: int, scale: float) -> dict[str, torch.Tensor]:
    low, high = torch.full((dim,), -scale), torch.full((dim,), scale)
    low[-1], high[-1] = 0.0, 1.0  # the gripper
    return {"min": low, "max": high, "q01": low, "q99": high, "mean": (low + high) / 2, "std": high - low}


# ------------------------------------------------------------------------------------------- the robot


@RobotConfig.register_subclass("emma_test_scripted")
@dataclass(kw_only=True)
class ScriptedRobotConfig(RobotConfig):
    """A robot whose observations are a fixed function of (seed, step): what a client sees is repeatable."""

    seed: int = 0
    gripper_pixel: bool = True


class ScriptedRobot(Robot):
    """Observations from `seed` and the number of actions executed; every action is recorded."""

    config_class = ScriptedRobotConfig
    name = "emma_test_scripted"

    def __init__(self, config: ScriptedRobotConfig) -> None:
        super().__init__(config)
        self.config = config
        self.actions: list[np.ndarray] = []
        self.connected = False

    @property
    def observation_features(self) -> dict:
        features: dict[str, Any] = dict.fromkeys(schema.POSE_NAMES, float)
        if self.config.gripper_pixel:
            features.update(dict.fromkeys(schema.ROBOT_GRIPPER_PX, float))
        return {**features, "image_0": (IMAGE_SIZE, IMAGE_SIZE, 3)}

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(schema.ACTION_NAMES, float)

    @property
    def is_connected(self) -> bool:
        return self.connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        self.connected = True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict[str, Any]:
        rng = np.random.default_rng([self.config.seed, len(self.actions)])
        state = rng.uniform(-0.2, 0.2, 7)
        observation = {name: float(v) for name, v in zip(schema.POSE_NAMES, state, strict=True)}
        if self.config.gripper_pixel:
            pixel = rng.uniform(0.1, 0.9, 2)
            observation.update({n: float(v) for n, v in zip(schema.ROBOT_GRIPPER_PX, pixel, strict=True)})
        observation["image_0"] = rng.integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        return observation

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        self.actions.append(np.asarray([action[name] for name in schema.ACTION_NAMES], dtype=np.float64))
        return action

    def disconnect(self) -> None:
        self.connected = False


# ------------------------------------------------------------------------------------------ serving


@contextlib.contextmanager
def running_server(checkpoint: Path, **settings: Any) -> Iterator[Running]:
    """`emma-serve` for `checkpoint` on a free loopback port, stopped afterwards."""
    defaults = {"port": 0, "obs_queue_timeout": 0.3, "batch_window_ms": 250.0}
    running = start_server(ServeConfig(policy_path=str(checkpoint), **{**defaults, **settings}))
    try:
        yield running
    finally:
        running.stop(grace=0)


@contextlib.contextmanager
def own_connection() -> Iterator[None]:
    """Each `RobotClient` made inside gets a gRPC connection of its own.

    gRPC shares one connection between the channels of a process to the same address, so clients in one
    process would be one peer to the server (one robot per process is the real case). The local subchannel
    pool gives each channel its own connection; nothing else of the client changes.
    """
    original = robot_client.grpc_channel_options

    def options(*args: Any, **kwargs: Any) -> list[tuple[str, Any]]:
        return [*original(*args, **kwargs), ("grpc.use_local_subchannel_pool", 1)]

    robot_client.grpc_channel_options = options
    try:
        yield
    finally:
        robot_client.grpc_channel_options = original


def drive(
    port: int,
    checkpoint: Path,
    robot: RobotConfig,
    steps: int,
    task: str = TASKS[0],
    timeout_s: float = 120.0,
    **client: Any,
) -> tuple[Robot, RobotClient]:
    """LeRobot's `RobotClient` drives `robot` (one that records its `actions`) through the server until
    `steps` actions were executed, as `python -m lerobot.async_inference.robot_client` runs it: an action
    thread and the control loop."""
    settings = {"actions_per_chunk": 1, "fps": 50, "policy_type": "emma", **client}
    config = RobotClientConfig(
        pretrained_name_or_path=str(checkpoint),
        robot=robot,
        server_address=f"127.0.0.1:{port}",
        task=task,
        **settings,
    )
    with CONNECTING, own_connection():  # one at a time: own_connection patches the client module
        client_ = RobotClient(config)
    executed = client_.robot
    if not client_.start():
        client_.stop()
        raise RuntimeError("the RobotClient could not start (refused)")
    threads = [
        threading.Thread(target=client_.receive_actions, daemon=True),
        threading.Thread(target=client_.control_loop, args=(task,), daemon=True),
    ]
    for thread in threads:
        thread.start()
    deadline = time.monotonic() + timeout_s
    while len(executed.actions) < steps and time.monotonic() < deadline:
        time.sleep(0.01)
    client_.shutdown_event.set()
    for thread in threads:
        thread.join(timeout=10)
    client_.stop()
    return executed, client_
