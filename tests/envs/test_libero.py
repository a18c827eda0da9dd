"""Emma on LeRobot's own LIBERO env: the gripper conversion, and `lerobot-eval --env.type=libero` end to end.

The end-to-end test runs only after `lerobot_emma.setup.libero` (hf-libero, the asset wheels, LIBERO's
`config.yaml`); it skips, naming what is missing, otherwise. It evaluates a tiny random-weight checkpoint
shaped like a Bridge-trained one (camera `observation.images.image_0`, a 7-D state with its statistics) for
one short episode: what is checked is that the flags below are all such a checkpoint needs, not its skill.
"""

from __future__ import annotations

import importlib.metadata as metadata
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from policy_fixtures import tiny_config

from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors
from lerobot_emma.reasoning.gripper_conventions import bridge_to_libero_gripper, transform_gripper

REPO_ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = Path(os.environ.get("LIBERO_CONFIG_PATH") or REPO_ROOT / ".sim" / "libero")
CAMERA = "observation.images.image_0"
EPISODE_STEPS = 5
# What a Bridge-trained Emma checkpoint needs under `--env.type=libero` (README, LIBERO section).
EMMA_LIBERO_FLAGS = [
    '--rename_map={"observation.images.image": "observation.images.image_0"}',
    "--env.obs_type=pixels",
    "--policy.gripper_transform=bridge_to_libero",
]
# Only for speed: one camera (each render costs ~150 ms on llvmpipe), small frames, one short episode.
FAST_FLAGS = [
    "--env.task=libero_spatial",
    "--env.task_ids=[0]",
    "--env.camera_name=agentview_image",
    "--env.observation_height=128",
    "--env.observation_width=128",
    f"--env.episode_length={EPISODE_STEPS}",
    "--eval.n_episodes=1",
    "--eval.batch_size=1",
    "--policy.device=cpu",
]


# ----------------------------------------------------------------------------------- gripper (no sim)


def test_bridge_gripper_maps_to_robosuite_sign_convention():
    actions = torch.tensor([[0.1, -0.2, 0.3, 0.01, 0.02, 0.03, g] for g in (1.0, 0.0, 0.5, -0.5)])
    converted = bridge_to_libero_gripper(actions)
    assert converted[:, -1].tolist() == [-1.0, 1.0, 0.0, 1.0]  # open, close, hold, close (clipped from 2)
    assert torch.equal(converted[:, :6], actions[:, :6])
    assert actions[0, -1] == 1.0  # the input is not modified


def test_transform_gripper_on_action_chunks():
    chunk = torch.rand(2, 3, 7)  # grippers in [0, 1): nothing to clip
    assert transform_gripper(chunk, "none") is chunk
    assert torch.equal(transform_gripper(chunk, "bridge_to_libero")[..., -1], 1 - 2 * chunk[..., -1])
    with pytest.raises(ValueError, match="bridge_to_libero"):
        transform_gripper(chunk, "libero")


def test_converted_gripper_commands_what_robosuite_documents():
    """robosuite's PandaGripper (LIBERO's gripper): -1 opens, +1 closes; compare on fresh grippers."""
    grippers = pytest.importorskip("robosuite.models.grippers", reason="robosuite not installed (hf-libero)")
    for bridge, robosuite_command in ((1.0, -1.0), (0.0, 1.0), (0.5, 0.0)):
        converted = bridge_to_libero_gripper(torch.tensor([bridge])).numpy()
        expected = grippers.PandaGripper().format_action(np.array([robosuite_command]))
        assert np.array_equal(grippers.PandaGripper().format_action(converted), expected), bridge


# ----------------------------------------------------------------------------------- lerobot-eval


def libero_missing() -> str | None:
    """Why LIBERO cannot run here, or None; checked without importing `libero.libero` (it may prompt)."""
    try:
        assets = Path(str(metadata.distribution("hf-libero").locate_file("libero/libero/assets")))
    except metadata.PackageNotFoundError:
        return "hf-libero not installed"
    if not assets.is_dir():
        return f"LIBERO assets missing at {assets}"
    if not (CONFIG_DIR / "config.yaml").is_file():
        return f"no LIBERO config.yaml in {CONFIG_DIR} (set LIBERO_CONFIG_PATH)"
    return None


LIBERO_MISSING = libero_missing()


@pytest.fixture
def bridge_like_checkpoint(llama2_tokenizer_model: Path, tmp_path: Path) -> Path:
    """A tiny random Emma saved with its processors, with the features and stats a Bridge training gives."""
    config = tiny_config(
        llama2_tokenizer_model,
        max_new_tokens=16,
        input_features={
            CAMERA: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)),
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(7,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))},
    )
    low, high = [-0.02] * 3 + [-0.1] * 3 + [0.0], [0.02] * 3 + [0.1] * 3 + [1.0]  # metres, radians, gripper
    stats = {
        "observation.state": {"q01": -torch.ones(7), "q99": torch.ones(7)},
        "action": {"q01": torch.tensor(low), "q99": torch.tensor(high)},
    }
    torch.manual_seed(0)
    policy = EmmaPolicy(config)
    preprocessor, postprocessor = make_emma_pre_post_processors(config, dataset_stats=stats)
    checkpoint = tmp_path / "checkpoint"
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(checkpoint)
    return checkpoint


@pytest.mark.skipif(
    LIBERO_MISSING is not None,
    reason=f"{LIBERO_MISSING}: run `python -m lerobot_emma.setup.libero` (or `make sim-setup`)",
)
def test_lerobot_eval_on_libero(bridge_like_checkpoint: Path, tmp_path: Path):
    out = tmp_path / "eval"
    command = [
        str(Path(sys.executable).with_name("lerobot-eval")),
        f"--policy.path={bridge_like_checkpoint}",
        "--env.type=libero",
        *FAST_FLAGS,
        *EMMA_LIBERO_FLAGS,
        f"--output_dir={out}",
    ]
    env = {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", **os.environ}
    env |= {"LIBERO_CONFIG_PATH": str(CONFIG_DIR), "HF_HUB_OFFLINE": "1"}
    result = subprocess.run(
        command, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]

    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    (task,) = info["per_task"]
    assert (task["task_group"], task["task_id"]) == ("libero_spatial", 0)
    (video,) = task["metrics"]["video_paths"]
    assert video.endswith(".mp4") and Path(video).stat().st_size > 0
