"""`--robot.type=simpler_bridge`: the Bridge sim driven as a robot. LeRobot's `RobotClient` through
`emma-serve` plays a whole episode and takes exactly the actions of `lerobot-eval`'s rollout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.policies.factory import make_pre_post_processors
from lerobot.robots.utils import make_robot_from_config
from lerobot.scripts.lerobot_eval import rollout
from serve_fixtures import drive, running_server

from lerobot_emma import schema
from lerobot_emma.envs import SimplerBridgeRobot, SimplerBridgeRobotConfig
from lerobot_emma.policy.modeling_emma import EmmaPolicy

STEPS = 6
SEED = 1000


def lerobot_eval_actions(checkpoint: Path, config: SimplerBridgeRobotConfig) -> np.ndarray:
    """The actions of `lerobot-eval`'s `rollout` on the same env, policy and seed."""
    env_config = config.env_config()
    policy = EmmaPolicy.from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_config, policy_cfg=policy.config)
    vector_env = make_env(env_config, n_envs=1)["simpler_bridge"][0]
    try:
        with torch.no_grad():
            result = rollout(vector_env, policy, env_pre, env_post, pre, post, seeds=[config.episode])
    finally:
        vector_env.close()
    return result["action"][0].numpy()


@pytest.fixture
def recording(monkeypatch: pytest.MonkeyPatch) -> None:
    """The sim robot also keeps every action it executed, in `actions`."""
    send = SimplerBridgeRobot.send_action

    def send_and_keep(robot: SimplerBridgeRobot, action: dict) -> dict:
        robot.__dict__.setdefault("actions", []).append(np.asarray([action[n] for n in schema.ACTION_NAMES]))
        return send(robot, action)

    monkeypatch.setattr(SimplerBridgeRobot, "send_action", send_and_keep)
    monkeypatch.setattr(SimplerBridgeRobot, "actions", [], raising=False)  # before the first action


def test_the_robot_observes_and_acts_in_bridge_conventions(sim_ready):
    robot = make_robot_from_config(SimplerBridgeRobotConfig(episode=3, episode_length=2))
    assert isinstance(robot, SimplerBridgeRobot)
    robot.connect()
    try:
        observation = robot.get_observation()
        assert set(observation) == {*schema.POSE_NAMES, *schema.ROBOT_GRIPPER_PX, "image_0"}
        assert observation["image_0"].shape == (256, 256, 3) and observation["image_0"].dtype == np.uint8
        assert 0 < observation["gripper_px.x"] < 1 and 0 < observation["gripper_px.y"] < 1
        stay = dict.fromkeys(schema.ACTION_NAMES, 0.0) | {"gripper": 1.0}
        robot.send_action(stay)
        robot.send_action(stay)  # the episode's limit: recorded, and the next layout set up
        assert [(e.episode, e.steps, e.success) for e in robot.episodes] == [(3, 2, False)]
        assert robot.episode == 4 and robot.steps == 0
        with pytest.raises(ValueError, match="action lacks"):
            robot.send_action({"dx": 0.0})
    finally:
        robot.disconnect()


def test_robot_client_through_emma_serve_takes_lerobot_eval_s_actions(sim_ready, tiny_checkpoint, recording):
    """A whole (short) episode, one action per chunk, the same checkpoint and seed: equal actions."""
    config = SimplerBridgeRobotConfig(episode=SEED, episode_length=STEPS)
    expected = lerobot_eval_actions(tiny_checkpoint, config)
    assert expected.shape == (STEPS, 7)
    with running_server(tiny_checkpoint) as server:
        robot, _ = drive(server.port, tiny_checkpoint, config, STEPS, task="put carrot on plate")
        assert list(server.service.refusals) == []
    np.testing.assert_array_equal(np.stack(robot.actions[:STEPS]).astype(np.float32), expected)
    assert robot.episodes[0].episode == SEED and robot.episodes[0].steps == STEPS
