"""`SimplerBridgeEnv` in the real simulator: observations, Bridge action/state conventions, gripper pixel,
layouts, and the setup errors. Few steps each: the env is shared by the session."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from lerobot_emma.envs.maniskill_bridge import CAMERA

FINGER_LINKS = ("left_finger_link", "right_finger_link")
HOLD = np.array([0, 0, 0, 0, 0, 0, 1], dtype=np.float32)


def _steps(env, action: np.ndarray, n: int) -> dict:
    for _ in range(n):
        observation, *_ = env.step(np.asarray(action, dtype=np.float32))
    return observation


def test_observations_match_the_declared_spaces(carrot_env):
    observation, info = carrot_env.reset(seed=0)
    assert carrot_env.observation_space.contains(observation)
    assert observation["pixels"]["image_0"].shape == (256, 256, 3)
    assert observation["pixels"]["image_0"].dtype == np.uint8
    assert observation["agent_pos"].shape == (7,) and observation["agent_pos"].dtype == np.float32
    assert carrot_env.render().shape == (480, 640, 3)
    assert carrot_env.task_description == "put carrot on plate"
    assert info == {"is_success": False, "episode_id": 0}
    x, y, z, roll, pitch, yaw, gripper = observation["agent_pos"]
    assert 0.25 < x < 0.35 and abs(y) < 0.05 and 0.1 < z < 0.2  # in Bridge's state range (base frame)
    assert max(abs(roll), abs(pitch), abs(yaw)) < 0.1  # near Bridge's top-down reference
    assert gripper == pytest.approx(1.08, abs=0.01)  # open


def test_seeds_pick_layouts_and_unseeded_resets_advance(carrot_env):
    positions = {}
    for seed in (3, 4):
        carrot_env.reset(seed=seed)
        positions[seed] = carrot_env.objects()["target"].centre
    _, info = carrot_env.reset()
    assert info["episode_id"] == 5
    carrot_env.reset(seed=3)
    np.testing.assert_allclose(carrot_env.objects()["target"].centre, positions[3], atol=2e-3)
    assert not np.allclose(positions[3], positions[4], atol=0.02)  # layouts 3 and 4 differ


def test_bridge_actions_move_the_end_effector_in_the_base_frame(carrot_env):
    start = carrot_env.reset(seed=0)[0]["agent_pos"]
    moved = _steps(carrot_env, [0.04, 0, 0, 0, 0, 0, 1], 2)
    moved = _steps(carrot_env, HOLD, 2)["agent_pos"]
    delta = moved - start
    assert delta[0] == pytest.approx(0.08, abs=0.015) and abs(delta[1]) < 0.01 and abs(delta[2]) < 0.015
    turned = _steps(carrot_env, [0, 0, 0, 0, 0, 0.2, 1], 1)
    turned = _steps(carrot_env, HOLD, 2)["agent_pos"]
    assert turned[5] - moved[5] == pytest.approx(0.2, abs=0.03)  # Bridge yaw delta = state yaw change
    closed = _steps(carrot_env, [0, 0, 0, 0, 0, 0, 0], 3)["agent_pos"]
    assert closed[6] < 0.3  # gripper 0 closes (Bridge state falls towards 0)


def test_gripper_pixel_lands_on_the_closed_fingers(carrot_env):
    """The projected TCP is on the fingers' segmentation mask when they are closed, in several poses."""
    carrot_env.reset(seed=0)
    links = carrot_env.sim.agent.robot.links_map
    finger_ids = [int(links[name].per_scene_id[0]) for name in FINGER_LINKS]
    observation = _steps(carrot_env, [0, 0, 0, 0, 0, 0, 0], 3)
    for action in ([0, 0, 0, 0, 0, 0, 0], [0, 0.04, -0.02, 0, 0, 0, 0], [0, 0.04, -0.02, 0, 0, 0, 0]):
        observation = _steps(carrot_env, action, 2)
        segmentation = carrot_env.sim.get_obs()["sensor_data"][CAMERA]["segmentation"][0, ..., 0].numpy()
        rows, cols = np.nonzero(np.isin(segmentation, finger_ids))
        u, v = observation["emma.gripper_px"] * [640, 480] - 0.5  # back to OpenCV pixel coordinates
        assert np.hypot(cols - u, rows - v).min() < 2.0, (u, v)


def test_an_episode_is_the_same_whatever_ran_before_it(carrot_env):
    """ManiSkill's plain reset keeps physics state: after layout 17, layout 18's expert episode moved
    otherwise than from a fresh env. Every reset rebuilds the scene, so states and frames are equal."""
    from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv
    from lerobot_emma.envs.recorder import ExpertActor, rollout

    rollout(carrot_env, ExpertActor(), seed=17, max_steps=60)
    after = rollout(carrot_env, ExpertActor(), seed=18, max_steps=60).episode
    fresh_env = SimplerBridgeEnv("put_carrot_on_plate", terminate_on_success=False)
    try:
        fresh = rollout(fresh_env, ExpertActor(), seed=18, max_steps=60).episode
    finally:
        fresh_env.close()
    np.testing.assert_array_equal(after.states, fresh.states)
    np.testing.assert_array_equal(after.images["image_0"], fresh.images["image_0"])


def test_twins_of_different_scenes_live_side_by_side(carrot_env):
    """A sink-scene env built after the flat-table one changes neither its photo nor its kept objects."""
    from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv

    carrot_env.reset(seed=0)
    photo = carrot_env.sim._rgb_overlay_images[CAMERA]
    eggplant = SimplerBridgeEnv("put_eggplant_in_basket")
    try:
        eggplant.reset(seed=0)
        kept = set(eggplant.sim._segmentation_ids_to_keep.tolist())
        robot = {int(link.per_scene_id[0]) for link in eggplant.sim.agent.robot.get_links()}
        assert kept == robot | {int(eggplant.sim.objs["eggplant"].per_scene_id[0])}
        assert carrot_env.sim._rgb_overlay_images[CAMERA] is photo
        assert not np.array_equal(eggplant.sim._rgb_overlay_images[CAMERA].numpy(), photo.numpy())
    finally:
        eggplant.close()


def test_setup_errors_name_the_fix_and_never_prompt(sim_ready, tmp_path):
    """`check_sim_setup()` in fresh processes (ManiSkill fixes its asset folder at import), in parallel."""
    code = "from lerobot_emma.envs.maniskill_bridge import check_sim_setup; check_sim_setup()"
    broken = {
        "assets": {"MS_ASSET_DIR": str(tmp_path)},
        "renderer": {"VK_ICD_FILENAMES": str(tmp_path / "missing_icd.json")},
    }
    runs = {
        name: subprocess.Popen(
            [sys.executable, "-c", code],
            env={**os.environ, **environ},
            stdin=subprocess.DEVNULL,  # a y/n prompt would fail on EOF instead of hanging
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, environ in broken.items()
    }
    errors = {name: run.communicate(timeout=300)[1] for name, run in runs.items()}
    assert all(run.returncode != 0 for run in runs.values())
    assert "SimSetupError" in errors["assets"] and "MS_ASSET_DIR" in errors["assets"]
    assert "(y|n)" not in errors["assets"]
    assert "SimSetupError" in errors["renderer"] and "make sim-setup" in errors["renderer"]
