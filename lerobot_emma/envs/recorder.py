"""Simulator rollouts as a source of Episodes, written by the dataset builder like BridgeV2 episodes.

A rollout becomes an `Episode` (T observations, the T actions taken after them; the final observation is
dropped, as Bridge's conversion does) that carries the exact projected gripper track
(`Episode.gripper_px`) and, for the scripted expert, the phase behind each action (`Episode.phases`). The
builder then labels, annotates and writes it with the same columns as the BridgeV2 converter, plus the
per-frame `provenance.phase` column. Candidates are (task, seed) pairs with stable ordinals, so
`--dataset.resume=true` and sharding work as for BridgeV2, and a rerun reproduces the same episodes.

emma-record-expert --episodes_per_task=20 --dataset.root=outputs/datasets/sim_expert
python -m lerobot_emma.envs.recorder --tasks='[put_carrot_on_plate]' --episodes_per_task=2 ...
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from lerobot_emma.convert import BuildConfig, BuildSummary, build
from lerobot_emma.convert.episodes import SkipEpisode
from lerobot_emma.envs.expert import OPEN, BridgeExpert, ExpertConfig, expert_config
from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv, SimSetupError, check_sim_setup
from lerobot_emma.envs.simpler_bridge import (
    CONTROL_FPS,
    GRIPPER_PX_KEY,
    OBJECT_BOXES_KEY,
    SimplerBridgeEnvConfig,
)
from lerobot_emma.episode import Episode, EpisodeCandidate, EpisodeSource
from lerobot_emma.utils.cli import parse_config, setup_console

SOURCE_PREFIX = "maniskill3/"  # Episode.source = maniskill3/<env id>; Episode.episode_id = the seed


class Actor(Protocol):
    """Anything that acts in a `SimplerBridgeEnv` with Bridge 7-D actions (the expert, a policy wrapper)."""

    def reset(self, observation: dict[str, Any], env: SimplerBridgeEnv) -> None: ...

    def act(self, observation: dict[str, Any], env: SimplerBridgeEnv) -> np.ndarray: ...


class ExpertActor:
    """The scripted expert as an `Actor`: privileged object boxes from the env, the phase per step.

    With `noise_std` > 0 the executed translation gets Gaussian noise (metres, per axis, from a generator
    seeded by `noise_seed`) while the recorded label stays the expert's clean action, and the expert is
    told of the shift: DART-style noise injection, so the demonstrations show how to recover from the
    small errors a learned policy makes.
    """

    def __init__(self, noise_std: float = 0.0, noise_seed: int = 0) -> None:
        self.expert: BridgeExpert | None = None
        self.noise_std = noise_std
        self.rng = np.random.default_rng(noise_seed)

    def reset(self, observation: dict[str, Any], env: SimplerBridgeEnv) -> None:
        config = expert_config(env.env_id)
        if self.noise_std:  # every executed step moves the command off its waypoint: arrive within 2 std
            config = dataclasses.replace(config, command_tolerance=2 * self.noise_std * math.sqrt(3))
        self.expert = BridgeExpert(config)
        self.expert.reset(observation["agent_pos"], env.objects())

    def act(self, observation: dict[str, Any], env: SimplerBridgeEnv) -> np.ndarray:
        return self.expert.act(observation["agent_pos"], env.objects())

    def executed(self, action: np.ndarray) -> np.ndarray:
        """The action sent to the env for the recorded `action` (noise added, the expert told)."""
        if not self.noise_std:
            return action
        noise = self.rng.normal(0.0, self.noise_std, 3)
        self.expert.perturbed(noise)
        return np.concatenate([action[:3] + noise, action[3:]]).astype(np.float32)

    @property
    def phase(self) -> str:
        return self.expert.phase

    @property
    def done(self) -> bool:
        return self.expert.done


@dataclass
class Rollout:
    """One episode as an `Episode`, and whether the task succeeded at its last step."""

    episode: Episode
    success: bool


@dataclass
class Step:
    """One recorded step: the observation, the label, what the env was sent, the expert's phase."""

    observation: dict[str, Any]
    action: np.ndarray
    executed: np.ndarray
    phase: str | None


def is_noop(action: np.ndarray, previous_gripper: float | None) -> bool:
    """An action that neither moves the arm nor changes the gripper command (the expert waiting)."""
    arm_still = not np.any(action[:6])
    return arm_still and previous_gripper is not None and float(action[6]) == previous_gripper


def perturbed_start(
    rng: np.random.Generator, offset: float, yaw: float, settle_steps: int = 3
) -> list[np.ndarray]:
    """Bridge actions that move the arm from its home pose to a random start and let it settle: x and y
    uniform in +-`offset` (metres), z in +-`offset` / 2, yaw in +-`yaw` (radians), in steps within the
    expert's own limits, gripper open. Demos that start there show the way to the object from other poses
    than home (`RecordConfig.shared_starts` says whether a pose is one layout's or every layout's)."""
    limits = ExpertConfig()
    move = rng.uniform(-1.0, 1.0, 4) * np.array([offset, offset, offset / 2, yaw])
    steps = max(
        1,
        math.ceil(np.linalg.norm(move[:3]) / limits.max_step),
        math.ceil(abs(move[3]) / limits.max_yaw_step),
    )
    step = np.array([*move[:3] / steps, 0.0, 0.0, move[3] / steps, OPEN], dtype=np.float32)
    still = np.array([0.0] * 6 + [OPEN], dtype=np.float32)
    return [step] * steps + [still] * settle_steps


def start_prelude(cfg: RecordConfig, seed: int, layout_count: int) -> list[np.ndarray]:
    """The perturbed start of a repeat (`seed` >= `layout_count`), from a stream of its own (the action
    noise's stays as it was): per demo, or per round of repeats (`shared_starts`: seed // layout_count,
    the same for every layout's k-th repeat); [] when starts are not perturbed."""
    if not (cfg.start_offset or cfg.start_yaw):
        return []
    key = seed // layout_count if cfg.shared_starts else seed
    return perturbed_start(np.random.default_rng([key, 1]), cfg.start_offset, cfg.start_yaw)


def rollout(
    env: SimplerBridgeEnv,
    actor: Actor,
    seed: int,
    max_steps: int,
    drop_noops: bool = False,
    prelude: Sequence[np.ndarray] = (),
    replay_action: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Rollout:
    """Run one seeded episode until the env ends it, the actor is done (`actor.done`) or `max_steps`;
    success is the task's own check after the last executed action.

    `prelude`: actions executed after the reset and before the actor starts, not recorded (a start away
    from the home pose, `perturbed_start`); they count toward `max_steps`.

    `drop_noops`: the no-op actions (`is_noop`) are dropped, as OpenVLA's LIBERO fine-tuning did (a policy
    cloned from demonstrations full of pauses learns to stand still), and the kept actions are replayed
    from the same reset without the waits (`replay`): the frames and the success are the replay's. A
    policy acting like the demonstration then sees exactly the recorded frames (the simulator is
    deterministic), not frames of an arm that settled during waits the policy never makes. An actor with
    `executed` (the expert with noise injection) says what is sent to the env.

    `replay_action` (with `drop_noops`): what the replay sends for each kept action instead, e.g. the
    action a policy acting on a discrete action grid sends when it predicts that action exactly. The
    labels stay the expert's; only the frames (and the success) are the replay's.
    """
    if not env.include_gripper_pixel:
        raise ValueError("recording needs the gripper track: build the env with include_gripper_pixel=True")
    if replay_action is not None and not drop_noops:
        raise ValueError("replay_action changes the replay, which only drop_noops makes")
    observation, info = _start(env, seed, prelude)
    actor.reset(observation, env)
    steps: list[Step] = []
    previous_gripper = None
    for _ in range(max_steps - len(prelude)):
        action = np.asarray(actor.act(observation, env), dtype=np.float32)
        if getattr(actor, "done", False):  # nothing left to do: the episode ends before this no-op
            break
        noop = drop_noops and is_noop(action, previous_gripper)
        previous_gripper = float(action[6])
        executed = actor.executed(action) if hasattr(actor, "executed") else action
        if not noop:
            steps.append(Step(observation, action, executed, getattr(actor, "phase", None)))
        observation, _, terminated, truncated, info = env.step(executed)
        if terminated or truncated:
            break
    success = bool(info["is_success"])
    if drop_noops:
        sent = [step.executed if replay_action is None else replay_action(step.executed) for step in steps]
        observations, success = replay(env, seed, sent, prelude)
        steps = [
            dataclasses.replace(step, observation=seen)
            for step, seen in zip(steps, observations, strict=True)
        ]
    return Rollout(_episode(env, seed, steps), success)


def replay(
    env: SimplerBridgeEnv, seed: int, actions: list[np.ndarray], prelude: Sequence[np.ndarray] = ()
) -> tuple[list[dict], bool]:
    """Execute `actions` from `reset(seed)` and the `prelude`: the observation before each, and the
    task's success after the last."""
    observation, info = _start(env, seed, prelude)
    observations = []
    for action in actions:
        observations.append(observation)
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return observations, bool(info["is_success"])


def _start(env: SimplerBridgeEnv, seed: int, prelude: Sequence[np.ndarray]) -> tuple[dict, dict]:
    """Reset with `seed`, then execute the `prelude`: the observation and info where the actor starts."""
    observation, info = env.reset(seed=seed)
    for action in prelude:
        observation, _, _, _, info = env.step(action)
    return observation, info


def _episode(env: SimplerBridgeEnv, seed: int, steps: list[Step]) -> Episode:
    phases = tuple(step.phase for step in steps)
    return Episode(
        instruction=env.task_description,
        states=np.stack([step.observation["agent_pos"] for step in steps]),
        actions=np.stack([step.action for step in steps]),
        images={env.camera_name: np.stack([step.observation["pixels"][env.camera_name] for step in steps])},
        fps=CONTROL_FPS,
        source=f"{SOURCE_PREFIX}{env.env_id}",
        episode_id=seed,
        gripper_px=np.stack([step.observation[GRIPPER_PX_KEY] for step in steps]),
        phases=None if phases[0] is None else phases,
        object_boxes=_object_boxes(env, steps),
    )


def _object_boxes(env: SimplerBridgeEnv, steps: list[Step]) -> dict[str, np.ndarray] | None:
    """Name -> (T, 4) image boxes, from an env built with `include_object_boxes`."""
    if not env.include_object_boxes:
        return None
    boxes = np.stack([step.observation[OBJECT_BOXES_KEY] for step in steps])  # (T, 2, 4)
    return {name: boxes[:, k] for k, name in enumerate(env.object_names)}


@dataclass
class RecordConfig:
    # Tasks (short names or ManiSkill ids, see `lerobot_emma.envs.TASKS`); the eggplant task's assets are
    # stand-ins (its eggplant renders untextured), so it is not recorded by default.
    tasks: list[str] = field(
        default_factory=lambda: [
            "put_carrot_on_plate",
            "put_spoon_on_towel",
            "stack_green_block_on_yellow_block",
        ]
    )
    # Episodes per task, with seeds start_seed .. start_seed + episodes_per_task - 1. A seed picks the
    # layout seed % (the task's layout count: 24, eggplant 64), as `lerobot-eval`'s seeds do.
    episodes_per_task: int = 20
    start_seed: int = 0
    # Explicit seeds instead (then episodes_per_task and start_seed are ignored), e.g. '[0,24,48]' for
    # three demonstrations of layout 0.
    seeds: list[int] = field(default_factory=list)
    # Record only the steps that move the arm or change the gripper command (`recorder.is_noop`), the
    # frames being those of the kept actions replayed without the waits (`recorder.rollout`). Behaviour
    # cloning on demonstrations with pauses learns to stand still.
    drop_noops: bool = False
    # DART-style noise injection: std (metres, per axis) of Gaussian noise added to the executed
    # translation of a layout's repeats (seeds >= the layout count; the first pass over the layouts stays
    # clean), the recorded label being the expert's clean action. 0 = off.
    action_noise: float = 0.0
    # Perturbed starts on a layout's repeats (seeds >= the layout count): before recording, the arm moves
    # from its home pose by a random offset, x and y uniform in +-start_offset (metres), z in
    # +-start_offset / 2, yaw in +-start_yaw (radians), and settles (`recorder.perturbed_start`). The demo
    # then shows the way to the object from there. 0 = off.
    start_offset: float = 0.0
    start_yaw: float = 0.0
    # The perturbed starts drawn per round of repeats, not per demo: every layout's k-th repeat starts from
    # the same pose. Drawn per demo, each start pose is one layout's alone, so the arm's pose identifies the
    # layout as well as the objects do and a policy can learn that first frame from the arm; shared, the
    # layouts differ there only in their objects, as at the home pose (the sim study, docs/simulation.md
    # item 24).
    shared_starts: bool = False
    # Also write episodes the expert failed (default: skip them, reported as `unsuccessful rollout`).
    keep_failures: bool = False
    # Most steps per episode; None = the task's own limit (60, eggplant 120). The expert needs ~35.
    episode_length: int | None = None
    # Image size written as observation.images.image_0 (the 640x480 frame squashed, like Bridge's 256x256).
    observation_height: int = 256
    observation_width: int = 256
    # How the dataset is written: root, repo_id, labels preset, annotator, videos, resume, shards, ... (see
    # `BuildConfig`); its BridgeV2 reader fields (source, data_dir, split) do not apply here.
    dataset: BuildConfig = field(
        default_factory=lambda: BuildConfig(
            root=Path("outputs/datasets/sim_expert"), repo_id="local/sim_expert"
        )
    )

    def __post_init__(self) -> None:
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        if any(seed < 0 for seed in self.seeds) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and >= 0, got {self.seeds}")
        for name in ("action_noise", "start_offset", "start_yaw"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @property
    def seed_list(self) -> list[int]:
        """The seeds recorded per task."""
        return self.seeds or list(range(self.start_seed, self.start_seed + self.episodes_per_task))


def _env_config(cfg: RecordConfig, task: str) -> SimplerBridgeEnvConfig:
    """The task's env settings (validated like `--env.*`); recordings keep going after success and
    observe the objects' boxes."""
    return SimplerBridgeEnvConfig(
        task=task,
        episode_length=cfg.episode_length,
        observation_height=cfg.observation_height,
        observation_width=cfg.observation_width,
        include_gripper_pixel=True,
        include_object_boxes=True,
        terminate_on_success=False,
    )


class ExpertRecording:
    """The expert's rollouts as an `EpisodeSource`; one env per task, built at its first episode and
    closed when the next task starts. `replay_action`: see `rollout` (its `str` goes on the card)."""

    def __init__(
        self, cfg: RecordConfig, replay_action: Callable[[np.ndarray], np.ndarray] | None = None
    ) -> None:
        if replay_action is not None and not cfg.drop_noops:
            raise ValueError("replay_action changes the replay of the kept actions: set drop_noops=true")
        self.cfg = cfg
        self.replay_action = replay_action
        self.env_configs = [_env_config(cfg, task) for task in cfg.tasks]
        self.envs: dict[int, SimplerBridgeEnv] = {}

    def source(self) -> EpisodeSource:
        seeds = self.cfg.seed_list
        settings = {
            "origin": "Scripted-expert rollouts in the ManiSkill3 BridgeData V2 twins (WidowX 250, 5 Hz)",
            "source": "maniskill3 scripted expert (lerobot_emma.envs.expert)",
            "tasks": [env_cfg.env_id for env_cfg in self.env_configs],
            "seeds": f"{_ranges(seeds)} per task",
            "keep_failures": self.cfg.keep_failures,
            "drop_noops": self.cfg.drop_noops,
            "action_noise": self.cfg.action_noise,
            "start_offset": self.cfg.start_offset,
            "start_yaw": self.cfg.start_yaw,
            "shared_starts": self.cfg.shared_starts,
            "replayed_as": "the recorded actions" if self.replay_action is None else str(self.replay_action),
        }
        return EpisodeSource(candidates=self._candidates, settings=settings)

    def _candidates(self) -> Iterator[EpisodeCandidate]:
        seeds = self.cfg.seed_list
        for index, env_cfg in enumerate(self.env_configs):
            for k, seed in enumerate(seeds):
                yield EpisodeCandidate(
                    ordinal=index * len(seeds) + k,
                    where=f"{env_cfg.env_id} seed {seed}",
                    load=functools.partial(self._load, index, seed),
                )

    def _load(self, index: int, seed: int, decode_images: bool) -> Episode:
        """Run one expert episode (images are always rendered: `decode_images` has nothing to skip)."""
        env_cfg = self.env_configs[index]
        if index not in self.envs:
            self.close()  # candidates come task by task: the previous task's env is done
            self.envs[index] = SimplerBridgeEnv(**env_cfg.env_kwargs)
        env = self.envs[index]
        repeat = seed >= env.layout_count
        actor = ExpertActor(noise_std=self.cfg.action_noise if repeat else 0.0, noise_seed=seed)
        prelude = start_prelude(self.cfg, seed, env.layout_count) if repeat else []
        result = rollout(
            env,
            actor,
            seed,
            env_cfg.episode_length,
            drop_noops=self.cfg.drop_noops,
            prelude=prelude,
            replay_action=self.replay_action,
        )
        if not result.success and not self.cfg.keep_failures:
            raise SkipEpisode(
                "unsuccessful rollout", f"{env_cfg.env_id} seed {seed}: the expert did not succeed"
            )
        return result.episode

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def _ranges(values: list[int]) -> str:
    """[0, 1, 2, 5] -> '0..2, 5' (for the dataset card)."""
    parts, start = [], None
    for i, value in enumerate(values):
        start = value if start is None else start
        if i + 1 == len(values) or values[i + 1] != value + 1:
            parts.append(str(value) if value == start else f"{start}..{value}")
            start = None
    return ", ".join(parts)


def record_expert(
    cfg: RecordConfig, replay_action: Callable[[np.ndarray], np.ndarray] | None = None
) -> BuildSummary:
    """Roll the expert out over every (task, seed) and write the successful episodes as one dataset
    (`replay_action`: see `rollout`)."""
    check_sim_setup()
    recording = ExpertRecording(cfg, replay_action)
    try:
        return build(cfg.dataset, recording.source())
    finally:
        recording.close()


def main(args: list[str] | None = None) -> int:
    """`emma-record-expert`: exit status 1 when nothing was written (or the simulator is not set up)."""
    from lerobot_emma.convert.cli import print_episodes, print_summary

    setup_console()
    cfg = parse_config(RecordConfig, args, prog="emma-record-expert")
    try:
        summary = record_expert(cfg)
    except SimSetupError as error:
        print(f"emma-record-expert: {error}", file=sys.stderr)
        return 1
    print_summary(summary)
    if summary.converted:
        print_episodes(summary.root, cfg.dataset.repo_id)
    return 0 if summary.converted else 1


if __name__ == "__main__":
    sys.exit(main())
