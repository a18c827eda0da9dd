"""`SimplerBridgeEnv`: a ManiSkill3 Bridge twin behind Bridge-convention numpy observations and actions.

The ManiSkill env (CPU physics, CPU rendering, one sub-scene) is built at the first `reset`, so vector
envs, `lerobot-eval`'s policy construction and forked workers stay cheap until they run. Conventions
(state, action, pixels) are in `lerobot_emma.envs.conventions`.

Layouts: each task has a fixed list of object placements (`episode_id` modulo 24, eggplant 64). A
seeded `reset(seed=s)` uses layout `s`, as SimplerEnv's ManiSkill3 evaluation does (episode_id = seed),
so `lerobot-eval`'s consecutive seeds walk through the layouts; an unseeded reset (gymnasium's autoreset)
takes the next layout; `options={"episode_id": k}` picks one explicitly.

Every reset after the first rebuilds the ManiSkill scene (`reconfigure`), so an episode is the same
whatever ran before it in this env. ManiSkill's plain reset keeps physics state across episodes: after
an expert episode of layout 17, the first step of layout 18 moved the gripper 5 mm and 0.15 rad
otherwise than from a fresh env, and its episode differed; rebuilt, every state, gripper pixel and image
of it is the fresh env's (about 1 s per reset here).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch

from lerobot_emma.envs.conventions import bridge_state, bridge_to_env_action, pixel_fractions, project_points
from lerobot_emma.envs.simpler_bridge import CONTROL_FPS, GRIPPER_PX_KEY, OBJECT_BOXES_KEY, resolve_task
from lerobot_emma.utils.images import squash

CAMERA = "3rd_view_camera"  # the Bridge twins' over-the-shoulder camera (Bridge's image_0)
TCP_LINK = "ee_gripper_link"  # between the fingertips; the controller's end-effector link
SCENE_BUILD_NOTICES = ("No initial pose set for", "Mimic targets dictionary is missing")
REQUIRED_ASSETS = ("robots/widowx/wx250s.urdf", "tasks/bridge_v2_real2sim_dataset/custom")
SETUP_HINT = "run `make sim-setup` then `source .sim/env.sh`"


class SimSetupError(RuntimeError):
    """The simulator cannot run here; the message says what is missing and how to fix it."""


@functools.cache
def check_sim_setup() -> None:
    """Fail early and clearly: ManiSkill would otherwise crash on rendering or prompt y/n for downloads."""
    try:
        import sapien
    except ImportError as error:
        raise SimSetupError(f"mani-skill 3.0.1 is not installed ({error}): {SETUP_HINT}") from error
    try:
        summary = sapien.render.get_device_summary()
    except RuntimeError as error:
        raise SimSetupError(f"no Vulkan rendering device for SAPIEN ({error}): {SETUP_HINT}") from error
    if "Supported: 1" not in summary:
        raise SimSetupError(f"no Vulkan device SAPIEN supports ({summary.strip()!r}): {SETUP_HINT}")
    try:
        import mani_skill
    except ImportError as error:
        raise SimSetupError(f"mani-skill 3.0.1 is not installed ({error}): {SETUP_HINT}") from error
    assets = Path(mani_skill.ASSET_DIR)
    missing = [path for path in REQUIRED_ASSETS if not (assets / path).exists()]
    if missing:
        raise SimSetupError(
            f"ManiSkill Bridge assets missing under {assets}: {missing}. Set MS_ASSET_DIR (before Python "
            "starts) to the folder holding data/, e.g. $EMMA_SHARED/data/maniskill_bridge_assets; "
            f"{SETUP_HINT}"
        )


@dataclass(frozen=True)
class ObjectPose:
    """An object's bounding box in the robot base frame (privileged: for scripted experts and checks)."""

    centre: np.ndarray  # (3,) box centre, metres
    rotation: np.ndarray  # (3, 3) the object's axes as columns
    half_size: np.ndarray  # (3,) half extents along those axes

    @property
    def half_height(self) -> float:
        """Vertical half extent of the (rotated) box."""
        return float(np.abs(self.rotation[2]) @ self.half_size)

    @property
    def long_axis(self) -> np.ndarray:
        """Unit vector (base frame) of the object axis with the longest horizontal footprint."""
        footprint = self.half_size * np.linalg.norm(self.rotation[:2], axis=0)
        return self.rotation[:, int(np.argmax(footprint))]

    @property
    def long_axis_yaw(self) -> float:
        """Heading (rad, base frame) of `long_axis`."""
        return float(np.arctan2(self.long_axis[1], self.long_axis[0]))


def _numpy(value: Any) -> np.ndarray:
    """First sub-scene of a ManiSkill tensor as numpy."""
    return value[0].cpu().numpy() if hasattr(value, "cpu") else np.asarray(value)[0]


def _not_a_scene_build_notice(record: logging.LogRecord) -> bool:
    """Drop the warnings ManiSkill logs at every scene build (now every reset), harmless for the Bridge
    twins: objects built without a pose (every one is placed when an episode starts) and the WidowX
    gripper's mimic joint assumed to follow its first joint (the twins' own controller config)."""
    return not record.getMessage().startswith(SCENE_BUILD_NOTICES)


class SimplerBridgeEnv(gym.Env):
    """One ManiSkill3 Bridge task with Bridge observations (see `SimplerBridgeEnvConfig`)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FPS}

    def __init__(
        self,
        task: str = "put_carrot_on_plate",
        observation_height: int = 256,
        observation_width: int = 256,
        camera_name: str = "image_0",
        include_gripper_pixel: bool = True,
        include_object_boxes: bool = False,
        terminate_on_success: bool = True,
        action_scale: float = 1.0,
        render_mode: str = "rgb_array",
    ) -> None:
        super().__init__()
        self.env_id = resolve_task(task).env_id
        self.layout_count = resolve_task(task).layouts
        self.object_names = resolve_task(task).objects  # the source and target, as the instruction says
        self.height, self.width = observation_height, observation_width
        self.camera_name = camera_name
        self.include_gripper_pixel = include_gripper_pixel
        self.include_object_boxes = include_object_boxes
        self.terminate_on_success = terminate_on_success
        self.action_scale = action_scale
        self.render_mode = render_mode
        spaces = {
            "pixels": gym.spaces.Dict(
                {camera_name: gym.spaces.Box(0, 255, (observation_height, observation_width, 3), np.uint8)}
            ),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (7,), np.float32),
        }
        if include_gripper_pixel:
            spaces[GRIPPER_PX_KEY] = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        if include_object_boxes:
            spaces[OBJECT_BOXES_KEY] = gym.spaces.Box(0.0, 1.0, (2, 4), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        low, high = np.array([-1.0] * 6 + [0.0], np.float32), np.ones(7, np.float32)
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._env: gym.Env | None = None
        self._frame: np.ndarray | None = None  # last full-size camera frame, for render()
        self.episode_id: int | None = None

    # ------------------------------------------------------------------ the ManiSkill env, built lazily

    @property
    def sim(self) -> Any:
        """The unwrapped ManiSkill env (built on first use)."""
        return self._maniskill().unwrapped

    def _maniskill(self) -> gym.Env:
        if self._env is None:
            check_sim_setup()
            import mani_skill.envs  # noqa: F401  (registers the Bridge tasks)
            from mani_skill.envs.tasks.digital_twins.base_env import BaseDigitalTwinEnv
            from mani_skill.utils.logging_utils import logger as maniskill_logger

            maniskill_logger.addFilter(_not_a_scene_build_notice)  # once per filter: adding is idempotent

            # mani-skill 3.0.1 keeps two pieces of per-env state in class attributes shared by every twin
            # in the process: the objects kept out of the green screen (a list that only grows) and the
            # green-screen photos (a dict each new env overwrites). Start the list empty and give this
            # env its own photos, so twins of different scenes (flat table, sink) can live side by side.
            BaseDigitalTwinEnv._objects_to_remove_from_greenscreen.clear()
            self._env = gym.make(
                self.env_id,
                obs_mode="rgb+segmentation",
                num_envs=1,
                sim_backend="physx_cpu",
                render_backend="cpu",
            )
            self._env.unwrapped._rgb_overlay_images = dict(self._env.unwrapped._rgb_overlay_images)
        return self._env

    @property
    def task_description(self) -> str:
        return self.sim.get_language_instruction()[0]

    @property
    def task(self) -> str:
        return self.task_description

    # ------------------------------------------------------------------------------------ gym API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        if "episode_id" in options:
            self.episode_id = int(options["episode_id"])
        elif seed is not None:
            self.episode_id = seed
        else:
            self.episode_id = 0 if self.episode_id is None else self.episode_id + 1
        rebuild = self._env is not None  # a newly built scene has no history to forget
        raw, _ = self._maniskill().reset(
            seed=seed, options={"episode_id": torch.tensor([self.episode_id]), "reconfigure": rebuild}
        )
        return self._observation(raw), {"is_success": False, "episode_id": self.episode_id}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        raw, _, _, _, info = self._maniskill().step(bridge_to_env_action(action, self.action_scale))
        success = bool(_numpy(info["success"]))
        stats = {
            "is_success": success,
            "is_src_obj_grasped": bool(_numpy(info["is_src_obj_grasped"])),
            "src_on_target": bool(_numpy(info["src_on_target"])),
            "episode_id": self.episode_id,
        }
        return self._observation(raw), float(success), success and self.terminate_on_success, False, stats

    def render(self) -> np.ndarray:
        """The last full-size (480x640) camera frame, for `lerobot-eval`'s videos."""
        if self._frame is None:
            raise RuntimeError("render() before reset()")
        return self._frame

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    # ------------------------------------------------------------------------------ observations

    def _observation(self, raw: dict[str, Any]) -> dict[str, Any]:
        self._frame = _numpy(raw["sensor_data"][CAMERA]["rgb"])
        observation: dict[str, Any] = {
            "pixels": {self.camera_name: squash(self._frame, self.height, self.width)},
            "agent_pos": self.state(),
        }
        if self.include_gripper_pixel:
            observation[GRIPPER_PX_KEY] = self.gripper_pixel(raw)
        if self.include_object_boxes:
            observation[OBJECT_BOXES_KEY] = self.object_boxes(raw)
        return observation

    def state(self) -> np.ndarray:
        """Bridge 7-D state of the end effector in the robot base frame (see `conventions`)."""
        pose = self.sim.agent.controller.controllers["arm"].ee_pose_at_base
        fingers = _numpy(self.sim.agent.robot.get_qpos())[-2:]
        return bridge_state(_numpy(pose.p), _numpy(pose.q), fingers)

    def gripper_pixel(self, raw: dict[str, Any]) -> np.ndarray:
        """The TCP projected into the camera, as (x, y) fractions of width/height."""
        params = raw["sensor_param"][CAMERA]
        tcp = _numpy(self.sim.agent.robot.links_map[TCP_LINK].pose.p)
        pixels = project_points(tcp, _numpy(params["extrinsic_cv"]), _numpy(params["intrinsic_cv"]))
        height, width = self._frame.shape[:2]
        return pixel_fractions(pixels, width, height)[0]

    def object_boxes(self, raw: dict[str, Any]) -> np.ndarray:
        """Privileged: (2, 4) image boxes of the source and target, [x0, y0, x1, y1] fractions of
        width/height: the 8 corners of each object's 3-D bounding box projected, their extent clipped to
        the image; NaN when the object is out of view."""
        params = raw["sensor_param"][CAMERA]
        extrinsic, intrinsic = _numpy(params["extrinsic_cv"]), _numpy(params["intrinsic_cv"])
        height, width = self._frame.shape[:2]
        boxes = np.full((2, 4), np.nan, dtype=np.float32)
        for k, name in enumerate((self.sim.source_obj_name, self.sim.target_obj_name)):
            corners = pixel_fractions(
                project_points(self._corners(name), extrinsic, intrinsic), width, height
            )
            low, high = np.clip(corners.min(axis=0), 0, 1), np.clip(corners.max(axis=0), 0, 1)
            if np.isfinite(corners).all() and (low < high).all():
                boxes[k] = [*low, *high]
        return boxes

    def _corners(self, name: str) -> np.ndarray:
        """(8, 3) world corners of an object's (scaled) model bounding box at its pose."""
        pose = self.sim.objs[name].pose
        rotation, low, high = self._model_box(name, pose)
        local = np.array([[(low, high)[i >> b & 1][b] for b in range(3)] for i in range(8)])
        return _numpy(pose.p) + local @ rotation.T

    def _model_box(self, name: str, pose: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rotation of `pose`, and the low and high corners of the object's scaled model bounding box
        in its own frame."""
        from scipy.spatial.transform import Rotation

        rotation = Rotation.from_quat(_numpy(pose.q), scalar_first=True).as_matrix()
        box = self.sim.model_db[name]["bbox"]
        scale = float(self.sim.episode_model_scales[name])
        return rotation, np.asarray(box["min"]) * scale, np.asarray(box["max"]) * scale

    def objects(self) -> dict[str, ObjectPose]:
        """Privileged: the source and target objects' boxes in the robot base frame."""
        to_base = self.sim.agent.robot.pose.inv()
        poses = {}
        for role, name in (("source", self.sim.source_obj_name), ("target", self.sim.target_obj_name)):
            pose = to_base * self.sim.objs[name].pose
            rotation, low, high = self._model_box(name, pose)
            centre = _numpy(pose.p) + rotation @ ((low + high) / 2)
            poses[role] = ObjectPose(centre=centre, rotation=rotation, half_size=(high - low) / 2)
        return poses
