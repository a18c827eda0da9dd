"""The scripted expert solves a carrot layout acting only through Bridge 7-D actions."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_emma.envs.expert import PHASES
from lerobot_emma.envs.recorder import (
    ExpertActor,
    RecordConfig,
    is_noop,
    perturbed_start,
    replay,
    rollout,
    start_prelude,
)


def test_expert_solves_a_carrot_layout(carrot_env):
    result = rollout(carrot_env, ExpertActor(), seed=1, max_steps=60)  # layout 1: the carrot turned 90°
    assert result.success
    phases = result.episode.phases
    assert list(dict.fromkeys(phases)) == list(PHASES[:-1])  # every phase, in order, then done
    grasp, release = phases.index("grasp"), phases.index("release")
    assert result.episode.actions[grasp, 6] == 0.0 and result.episode.actions[release, 6] == 1.0
    assert len(result.episode) < 50


def test_expert_recovers_from_injected_noise_and_records_clean_labels(carrot_env):
    """DART-style noise on the executed moves: the expert still succeeds, and the recorded labels are its
    own clean actions, not what was executed."""
    actor = ExpertActor(noise_std=0.005, noise_seed=26)
    executed: list[np.ndarray] = []
    clean_executed = actor.executed
    actor.executed = lambda action: executed.append(clean_executed(action)) or executed[-1]
    result = rollout(carrot_env, actor, seed=26, max_steps=60)
    assert result.success
    labels, sent = result.episode.actions, np.stack(executed)[: len(result.episode)]
    np.testing.assert_array_equal(labels[:, 3:], sent[:, 3:])  # rotation and gripper untouched
    noise = sent[:, :3] - labels[:, :3]
    assert 0.002 < noise.std() < 0.008


def test_dropping_noops_records_the_frames_a_policy_acting_like_the_demo_sees(carrot_env):
    """The waits are dropped and the kept actions replayed without them: executing the recorded actions
    from the reset reproduces every recorded state, which the expert's own run (with waits) would not."""
    with_waits = rollout(carrot_env, ExpertActor(), seed=0, max_steps=60)
    result = rollout(carrot_env, ExpertActor(), seed=0, max_steps=60, drop_noops=True)
    assert result.success
    episode = result.episode
    assert not any(_noops(episode.actions))
    assert len(episode) < len(with_waits.episode)
    observations, success = replay(carrot_env, 0, list(episode.actions))
    assert success
    np.testing.assert_array_equal(np.stack([o["agent_pos"] for o in observations]), episode.states)
    kept = ~np.array(_noops(with_waits.episode.actions))
    np.testing.assert_array_equal(with_waits.episode.actions[kept], episode.actions)  # the same moves ...
    assert not np.array_equal(with_waits.episode.states[kept], episode.states)  # ... seen from elsewhere


def _noops(actions: np.ndarray) -> list[bool]:
    previous = [None, *actions[:-1, 6]]
    return [is_noop(action, gripper) for action, gripper in zip(actions, previous, strict=True)]


def test_a_perturbed_start_is_replayed_unrecorded_and_the_expert_still_succeeds(carrot_env):
    """The prelude moves the arm off home before recording: the first recorded state is there (not at
    home), the recording replays from the same prelude, and the expert solves the layout from it."""
    home = carrot_env.reset(seed=2)[0]["agent_pos"]
    prelude = perturbed_start(np.random.default_rng(0), offset=0.05, yaw=0.4)
    moves = np.stack(prelude)
    assert np.all(np.linalg.norm(moves[:, :3], axis=1) <= 0.04) and np.all(np.abs(moves[:, 5]) <= 0.25)
    assert np.all(moves[:, 6] == 1.0) and not np.any(moves[-1, :6])  # gripper open, then settling
    result = rollout(carrot_env, ExpertActor(), seed=2, max_steps=60, drop_noops=True, prelude=prelude)
    assert result.success
    states = result.episode.states
    offset = states[0, :3] - home[:3]
    np.testing.assert_allclose(offset, moves[:, :3].sum(axis=0), atol=0.005)  # where the prelude went
    assert np.linalg.norm(offset) > 0.01
    observations, success = replay(carrot_env, 2, list(result.episode.actions), prelude)
    assert success
    np.testing.assert_array_equal(np.stack([o["agent_pos"] for o in observations]), states)


def _snap(action: np.ndarray) -> np.ndarray:
    """A 2 mm grid for every action dimension."""
    return (np.round(action * 500) / 500).astype(np.float32)


def test_a_replay_action_changes_the_frames_not_the_labels(carrot_env):
    """`replay_action` (the policy's action grid in the study): the labels stay the expert's, and the
    frames are those of the mapped actions, so an actor that sends exactly those reproduces the states."""
    plain = rollout(carrot_env, ExpertActor(), seed=3, max_steps=60, drop_noops=True)
    snapped = rollout(carrot_env, ExpertActor(), seed=3, max_steps=60, drop_noops=True, replay_action=_snap)
    np.testing.assert_array_equal(snapped.episode.actions, plain.episode.actions)
    observations, _ = replay(carrot_env, 3, [_snap(action) for action in snapped.episode.actions])
    np.testing.assert_array_equal(np.stack([o["agent_pos"] for o in observations]), snapped.episode.states)
    assert not np.array_equal(snapped.episode.states, plain.episode.states)
    with pytest.raises(ValueError, match="drop_noops"):
        rollout(carrot_env, ExpertActor(), seed=3, max_steps=60, replay_action=_snap)


def _inside(point: np.ndarray, box: np.ndarray) -> bool:
    return bool((box[:2] <= point).all() and (point <= box[2:]).all())


def test_object_boxes_hold_the_carrot_where_it_is_grasped_and_on_the_plate_at_the_end(sim_ready):
    """The projected boxes (ECoT's VISIBLE OBJECTS in recordings) are where the objects are: the gripper
    closes inside the carrot's box, and the carrot ends inside the plate's."""
    from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv

    env = SimplerBridgeEnv("put_carrot_on_plate", include_object_boxes=True, terminate_on_success=False)
    try:
        result = rollout(env, ExpertActor(), seed=1, max_steps=60)
    finally:
        env.close()
    episode = result.episode
    assert result.success and sorted(episode.object_boxes) == ["carrot", "plate"]
    carrot, plate = episode.object_boxes["carrot"], episode.object_boxes["plate"]
    assert np.isfinite(carrot).all() and np.isfinite(plate).all()
    assert ((carrot >= 0) & (carrot <= 1)).all() and (carrot[:, :2] < carrot[:, 2:]).all()
    grasp = episode.phases.index("grasp")
    assert _inside(episode.gripper_px[grasp], carrot[grasp])
    centre = (carrot[-1, :2] + carrot[-1, 2:]) / 2
    assert _inside(centre, plate[-1]) and not _inside((carrot[0, :2] + carrot[0, 2:]) / 2, plate[0])


def test_shared_starts_give_every_layouts_kth_repeat_the_same_pose():
    """Per demo, layout 3's and layout 7's first repeats (seeds 27, 31) start apart; shared, together,
    and the second round elsewhere."""
    per_demo = RecordConfig(tasks=["put_carrot_on_plate"], start_offset=0.05, start_yaw=0.3)
    shared = RecordConfig(tasks=["put_carrot_on_plate"], start_offset=0.05, start_yaw=0.3, shared_starts=True)
    same = lambda a, b: np.array_equal(np.array(a), np.array(b))  # noqa: E731  (n, 7) steps each
    assert not same(start_prelude(per_demo, 27, 24), start_prelude(per_demo, 31, 24))
    assert same(start_prelude(shared, 27, 24), start_prelude(shared, 31, 24))
    assert not same(start_prelude(shared, 27, 24), start_prelude(shared, 51, 24))
    assert same(start_prelude(per_demo, 27, 24), perturbed_start(np.random.default_rng([27, 1]), 0.05, 0.3))
    assert start_prelude(RecordConfig(tasks=["put_carrot_on_plate"]), 27, 24) == []
