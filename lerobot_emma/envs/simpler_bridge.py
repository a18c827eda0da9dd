"""`--env.type=simpler_bridge`: the ManiSkill3 BridgeData V2 digital twins (SimplerEnv's WidowX tasks).

Importing this module registers the config with LeRobot and the gym id `lerobot_emma/SimplerBridge-v0`
(entry point `lerobot_emma.envs.maniskill_bridge:SimplerBridgeEnv`); it does not import the simulator.
LeRobot's generic `EnvConfig.create_envs` then builds the vector env with `gym.make(gym_id, **gym_kwargs)`,
so `lerobot-eval --env.type=simpler_bridge --env.task=put_carrot_on_plate` needs nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import freeze_after_episode_end

GYM_ID = "lerobot_emma/SimplerBridge-v0"
OBJECT_BOXES_KEY = "emma.object_boxes"  # privileged, for recordings: (2, 4) boxes, see SimplerBridgeEnv
GRIPPER_PX_KEY = "emma.gripper_px"  # LeRobot's preprocess_observation makes it observation.emma.gripper_px
CONTROL_FPS = 5  # the Bridge twins' control rate (sim 500 Hz), as BridgeData V2 was recorded


@dataclass(frozen=True)
class BridgeTask:
    """One ManiSkill3 Bridge task: its env id, its own step limit, its number of object layouts
    (`episode_id` is taken modulo it) and what its instruction calls the source and target objects."""

    env_id: str
    max_steps: int
    objects: tuple[str, str]
    layouts: int = 24


TASKS: dict[str, BridgeTask] = {
    "put_carrot_on_plate": BridgeTask("PutCarrotOnPlateInScene-v1", 60, ("carrot", "plate")),
    "put_spoon_on_towel": BridgeTask("PutSpoonOnTableClothInScene-v1", 60, ("spoon", "towel")),
    "stack_green_block_on_yellow_block": BridgeTask(
        "StackGreenCubeOnYellowCubeBakedTexInScene-v1", 60, ("green block", "yellow block")
    ),
    "put_eggplant_in_basket": BridgeTask("PutEggplantInBasketScene-v1", 120, ("eggplant", "basket"), 64),
}


def resolve_task(name: str) -> BridgeTask:
    """A short task name or a full ManiSkill id -> its task; anything else names the choices."""
    if name in TASKS:
        return TASKS[name]
    for task in TASKS.values():
        if task.env_id == name:
            return task
    choices = ", ".join(f"{short} ({task.env_id})" for short, task in TASKS.items())
    raise ValueError(f"unknown simpler_bridge task {name!r}; choose one of: {choices}")


if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="lerobot_emma.envs.maniskill_bridge:SimplerBridgeEnv")


@EnvConfig.register_subclass("simpler_bridge")
@dataclass
class SimplerBridgeEnvConfig(EnvConfig):
    """A ManiSkill3 Bridge twin with Bridge-convention observations and actions (see `maniskill_bridge`).

    Observations: `pixels/<camera_name>` (the 640x480 third-person view squashed to
    observation_height x observation_width, as Bridge's 256x256 images were), `agent_pos` (Bridge 7-D
    end-effector state in the base frame) and, with `include_gripper_pixel`, `emma.gripper_px`. Actions:
    Bridge 7-D deltas with a 0..1 gripper (1 = open), converted as SimplerEnv does.
    """

    # Short name (put_carrot_on_plate, put_spoon_on_towel, stack_green_block_on_yellow_block,
    # put_eggplant_in_basket) or the full ManiSkill id (e.g. PutCarrotOnPlateInScene-v1).
    task: str = "put_carrot_on_plate"
    # Control rate; the twins only run at Bridge's 5 Hz.
    fps: int = CONTROL_FPS
    # Steps before truncation; None = the task's own limit (60, eggplant 120).
    episode_length: int | None = None
    # Size of the policy image: the 640x480 camera frame is resized to it without keeping the aspect
    # ratio (PIL LANCZOS, like Bridge's 640x480 -> 256x256 conversion); 480 x 640 keeps the frame as is.
    observation_height: int = 256
    observation_width: int = 256
    # Camera key, so the policy sees `observation.images.<camera_name>` (Bridge's primary view: image_0).
    camera_name: str = "image_0"
    # Privileged: also observe the gripper (the `ee_gripper_link`, i.e. the point Bridge's state xyz
    # describes) projected into the image, as (x, y) fractions of width/height, the unit of
    # `observation.emma.gripper_px`. It stands in for Emma-X's OWLv2+SAM gripper detector at inference.
    include_gripper_pixel: bool = True
    # Privileged, for recordings (ECoT's VISIBLE OBJECTS), not a policy input: also observe the source
    # and target objects' boxes in the image, `emma.object_boxes` (2, 4), each the image box of the
    # object's 3-D bounding box projected, [x0, y0, x1, y1] fractions of width/height, NaN out of view.
    include_object_boxes: bool = False
    # End the episode (terminated=True) once the task reports success; recorders may keep going instead.
    terminate_on_success: bool = True
    # SimplerEnv's action_scale: multiplies the translation and the rotation vector.
    action_scale: float = 1.0
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        bridge_task = resolve_task(self.task)
        if self.fps != CONTROL_FPS:
            raise ValueError(f"the Bridge twins run at {CONTROL_FPS} Hz control, got fps={self.fps}")
        if self.episode_length is None:
            self.episode_length = bridge_task.max_steps
        if self.episode_length < 1 or self.observation_height < 1 or self.observation_width < 1:
            raise ValueError("episode_length, observation_height and observation_width must be >= 1")
        image = f"pixels/{self.camera_name}"
        self.features = {
            "action": PolicyFeature(type=FeatureType.ACTION, shape=(7,)),
            image: PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
            ),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(7,)),
        }
        self.features_map = {
            "action": "action",
            image: f"observation.images.{self.camera_name}",
            "agent_pos": "observation.state",
        }
        if self.include_gripper_pixel:
            self.features[GRIPPER_PX_KEY] = PolicyFeature(type=FeatureType.STATE, shape=(2,))
            self.features_map[GRIPPER_PX_KEY] = f"observation.{GRIPPER_PX_KEY}"

    @property
    def env_id(self) -> str:
        return resolve_task(self.task).env_id

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def env_kwargs(self) -> dict:
        """Constructor arguments of `SimplerBridgeEnv`."""
        return {
            "task": self.env_id,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "camera_name": self.camera_name,
            "include_gripper_pixel": self.include_gripper_pixel,
            "include_object_boxes": self.include_object_boxes,
            "terminate_on_success": self.terminate_on_success,
            "action_scale": self.action_scale,
        }

    @property
    def gym_kwargs(self) -> dict:
        # max_episode_steps is gym.make's: its TimeLimit truncates, and LeRobot's rollout reads the limit
        return {**self.env_kwargs, "max_episode_steps": self.episode_length}

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """LeRobot's vector env, each sub-env held still once its episode has ended.

        `lerobot-eval` steps every sub-env until the slowest is done. Without the hold, a finished sub-env
        is auto-reset onto the next layout and simulated for nothing; with LeRobot's
        `FreezeAfterEpisodeEnd` it replays its terminal step instead, so a batch of envs evaluates each
        seed's layout exactly as one env would, and finished envs cost no simulation.
        """
        env_cls = gym.vector.AsyncVectorEnv if (use_async_envs and n_envs > 1) else gym.vector.SyncVectorEnv
        make_one = freeze_after_episode_end(
            lambda: gym.make(self.gym_id, disable_env_checker=self.disable_env_checker, **self.gym_kwargs)
        )
        extra = {"context": "forkserver"} if env_cls is gym.vector.AsyncVectorEnv else {}
        vector = env_cls([make_one] * n_envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP, **extra)
        return {self.type: {0: vector}}
