"""LeRobot's real `RobotClient` against `emma-serve` on loopback: one client gets what the policy does in
process; several at once each get what they get alone (no cross-talk of reasoning state), batched."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import (
    RemotePolicyConfig,
    TimedObservation,
    map_robot_keys_to_lerobot_features,
)
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_pre_post_processors
from serve_fixtures import (
    TASKS,
    ScriptedRobot,
    ScriptedRobotConfig,
    drive,
    running_server,
    write_tiny_checkpoint,
)

from lerobot_emma import schema
from lerobot_emma.envs.simpler_bridge import GRIPPER_PX_KEY
from lerobot_emma.policy import refresh
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.serve.server import ServeConfig, ServedPolicy
from lerobot_emma.serve.wire import check_instructions

STEPS = 5
KEPT_IDS = 10  # of a kept reasoning (`kept_reasoning`)
REUSE = ["--reasoning_refresh=every_n_steps", "--reasoning_refresh_steps=3", "--reuse_scope=all_reasoning"]


@pytest.fixture(scope="module")
def checkpoint(llama2_tokenizer_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_checkpoint(tmp_path_factory.mktemp("serve") / "tiny", llama2_tokenizer_model)


def reference_actions(checkpoint: Path, seed: int, task: str, overrides: list[str]) -> np.ndarray:
    """The scripted robot stepped in process as `lerobot-eval` steps an env: LeRobot's
    `preprocess_observation`, the policy's processors, `select_action`, one action per step."""
    config = PreTrainedConfig.from_pretrained(checkpoint, cli_overrides=overrides)
    policy = EmmaPolicy.from_pretrained(checkpoint, config=config).eval()
    pre, post = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    robot = ScriptedRobot(ScriptedRobotConfig(seed=seed))
    policy.reset()
    for _ in range(STEPS):
        raw = robot.get_observation()
        env_observation = {
            "pixels": {"image_0": raw["image_0"][None]},
            "agent_pos": np.asarray([[raw[n] for n in schema.POSE_NAMES]], dtype=np.float32),
            GRIPPER_PX_KEY: np.asarray([[raw[n] for n in schema.ROBOT_GRIPPER_PX]], dtype=np.float32),
        }
        batch = {**preprocess_observation(env_observation), "task": [task]}
        with torch.inference_mode():
            action = post(policy.select_action(pre(batch)))
        robot.send_action(dict(zip(schema.ACTION_NAMES, action[0].tolist(), strict=True)))
    return np.stack(robot.actions)


def drive_all(port: int, checkpoint: Path, seeds: list[int]) -> list[np.ndarray]:
    """One RobotClient per seed, all at once (threads), each with its own task."""

    def one(seed: int) -> np.ndarray:
        robot, _ = drive(
            port, checkpoint, ScriptedRobotConfig(seed=seed), STEPS, task=TASKS[seed % len(TASKS)]
        )
        return np.stack(robot.actions[:STEPS])

    with ThreadPoolExecutor(len(seeds)) as pool:
        return list(pool.map(one, seeds))


def test_one_client_gets_the_actions_the_policy_takes_in_process(checkpoint: Path):
    with running_server(checkpoint) as server:
        robot, _ = drive(server.port, checkpoint, ScriptedRobotConfig(seed=0), STEPS)
        assert list(server.service.refusals) == []
    np.testing.assert_array_equal(
        np.stack(robot.actions[:STEPS]), reference_actions(checkpoint, 0, TASKS[0], [])
    )


@pytest.fixture
def kept_reasoning(monkeypatch: pytest.MonkeyPatch) -> None:
    """Random weights write no tags, so a refresh mode would keep no reasoning and every step would start
    afresh: keep the first generated ids, a newline and the action marker as the reasoning instead. A
    reused reasoning then decides the next steps' action ids, so a client acting on another's shows."""

    def first_ids(reasoner: refresh.Reasoner, ids: list[int], scope: str | None = None) -> list[int]:
        newline = reasoner.tokenizer.convert_tokens_to_ids("<0x0A>")
        return [*ids[:KEPT_IDS], newline, *reasoner.action_marker()]

    monkeypatch.setattr(refresh.Reasoner, "prefix", first_ids)


@pytest.mark.parametrize("mode", ["every_step", "every_n_steps", "until_segment_end", "background"])
def test_two_clients_at_once_each_get_what_they_get_alone(checkpoint: Path, mode: str, kept_reasoning):
    overrides = [f"--reasoning_refresh={mode}", "--reasoning_refresh_steps=3", "--reuse_scope=all_reasoning"]
    seeds = [1, 2]
    with running_server(checkpoint, policy_overrides=overrides) as server:
        together = drive_all(server.port, checkpoint, seeds)
        batched = server.service.batcher.largest_batch
    for seed, actions in zip(seeds, together, strict=True):
        alone = reference_actions(checkpoint, seed, TASKS[seed % len(TASKS)], overrides)
        np.testing.assert_array_equal(actions, alone, err_msg=f"client {seed} ({mode})")
    assert batched == 2, "the two clients' observations were never stepped in one batch"


def test_four_clients_at_once_are_batched_and_kept_apart(checkpoint: Path, kept_reasoning):
    seeds = [3, 4, 5, 6]
    with running_server(checkpoint, batch_window_ms=200.0, policy_overrides=REUSE) as server:
        together = drive_all(server.port, checkpoint, seeds)
        batcher = server.service.batcher
        assert len(server.service.sessions) == 4
    for seed, actions in zip(seeds, together, strict=True):
        alone = reference_actions(checkpoint, seed, TASKS[seed % len(TASKS)], REUSE)
        np.testing.assert_array_equal(actions, alone, err_msg=f"client {seed}")
    assert batcher.largest_batch >= 3, batcher.largest_batch
    assert batcher.batches < batcher.rows, (batcher.batches, batcher.rows)


def test_a_new_ready_restarts_that_client_alone(checkpoint: Path):
    """A client that reconnects starts a new episode (its reasoning state is new): it gets the same
    actions again, as after `policy.reset()`."""
    with running_server(checkpoint) as server:
        first, _ = drive(server.port, checkpoint, ScriptedRobotConfig(seed=7), STEPS)
        second, _ = drive(server.port, checkpoint, ScriptedRobotConfig(seed=7), STEPS)
    np.testing.assert_array_equal(np.stack(first.actions[:STEPS]), np.stack(second.actions[:STEPS]))


@pytest.mark.parametrize(("source", "expected"), [("detector", [0.25, 0.75]), ("none", [float("nan")] * 2)])
def test_the_gripper_pixel_comes_from_the_server_when_the_robot_has_none(checkpoint: Path, source, expected):
    """`--gripper-pixel=detector|none`: a robot that reports no gripper_px.x/y is served, and the prompt's
    pixel is the detector's (here a stand-in for OWLv2 + SAM) or none."""
    config = ServeConfig(policy_path=str(checkpoint), gripper_pixel=source)
    loaded = ServedPolicy.load(ServeConfig(policy_path=str(checkpoint), gripper_pixel="none"))
    locate = (lambda frame: (0.25, 0.75)) if source == "detector" else loaded.locate_gripper
    served = ServedPolicy(loaded.policy, loaded.preprocessor, loaded.postprocessor, locate)
    robot = ScriptedRobot(ScriptedRobotConfig(gripper_pixel=False))
    features = map_robot_keys_to_lerobot_features(robot)
    spec = check_instructions(RemotePolicyConfig("emma", config.policy_path, features, 1), served.needs)
    assert spec.gripper_names == ()
    raw = robot.get_observation() | {"task": TASKS[0]}
    batch = served._batch([(spec, TimedObservation(0.0, 0, raw))])
    np.testing.assert_array_equal(batch[schema.GRIPPER_PX].numpy(), [expected])
