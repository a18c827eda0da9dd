"""Rollout videos that show what the policy said at every step (`emma-viz rollout`).

The episode runs through LeRobot's own `lerobot_eval.rollout` (same observation mapping, processors and
success bookkeeping as `lerobot-eval`); two of its hooks collect what is drawn: `render_callback` the env's
frame after the reset and after every step, `predicted_latents_callback` the policy's `last_reasoning`
right after each `select_action`. Frame t is the image the policy acted on at step t, drawn with that
step's subtask, predicted look-ahead pixel, movement text and executed action.
"""

# No `from __future__ import annotations`: LeRobot's `parser.wrap` needs `rollout_viz`'s annotation
# to be the config class itself.
import copy
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.eval import EvalPipelineConfig
from PIL import Image

from lerobot_emma.policy.processor_emma import EMMA_GRID
from lerobot_emma.reasoning.cot import ParsedReasoning
from lerobot_emma.utils.files import write_text_atomically
from lerobot_emma.utils.progress import progress
from lerobot_emma.viz.overlay import annotated_frame, caption_lines, same_size, segment_colour
from lerobot_emma.viz.video import write_video

NO_PIXEL = np.full(2, np.nan)
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip")
logger = logging.getLogger(__name__)


@dataclass
class RolloutTrace:
    """What `rollout()`'s hooks saw: env frames (T + 1 with the reset) and the policy's reasoning (T)."""

    frames: list[np.ndarray] = field(default_factory=list)
    reasoning: list[ParsedReasoning | None] = field(default_factory=list)
    gripper_px: list[np.ndarray] = field(default_factory=list)  # image fractions the prompt used, NaN = none
    refreshed: list[bool | None] = field(default_factory=list)  # generated on this frame (None: unknown)
    staleness: list[int | None] = field(default_factory=list)  # steps since its frame (None: unknown)

    def on_render(self, env: Any) -> None:
        """`render_callback`: the first sub-env's frame."""
        self.frames.append(np.asarray(env.call("render")[0]))

    def on_policy(self, policy: Any) -> None:
        """`predicted_latents_callback`: a copy of row 0's reasoning (the policy reuses its objects)."""
        rows = getattr(policy, "last_reasoning", None) or [None]
        self.reasoning.append(copy.deepcopy(rows[0]))
        pixels = getattr(policy, "last_gripper_px", None) or [None]
        self.gripper_px.append(NO_PIXEL if pixels[0] is None else np.asarray(pixels[0], float) / EMMA_GRID)
        self.refreshed.append((getattr(policy, "last_refreshed", None) or [None])[0])
        self.staleness.append((getattr(policy, "last_staleness", None) or [None])[0])


@dataclass(frozen=True)
class RolloutStep:
    """One control step as drawn: the frame, what the policy said, what was executed."""

    frame: np.ndarray  # (H, W, 3) uint8
    reasoning: ParsedReasoning | None
    action: np.ndarray  # (7,) as sent to the env
    gripper_px: np.ndarray  # (2,) image fractions of the current gripper, NaN = unknown
    refreshed: bool | None = None  # the reasoning was regenerated this step (False: reused), None = unknown
    staleness: int | None = None  # steps since the frame the reasoning was generated on, None = unknown


def lookahead_fraction(reasoning: ParsedReasoning | None) -> np.ndarray:
    """The predicted NEXT GRIPPER (Emma-X) or last GRIPPER POSITION (ECoT) as image fractions."""
    if reasoning is None:
        return NO_PIXEL
    pixel = reasoning.gripper_next or (reasoning.gripper_positions or [None])[-1]
    return NO_PIXEL if pixel is None else np.asarray(pixel, dtype=float) / EMMA_GRID


def step_caption(step: RolloutStep, task: str) -> list[str]:
    said = step.reasoning or ParsedReasoning(problems=["no reasoning (not an Emma policy?)"])
    action = " ".join(f"{name}={value:+.3f}" for name, value in zip(ACTION_NAMES, step.action, strict=False))
    parts = [
        f"Task: {task}",
        f"Subtask: {said.subtask or said.plan or '-'}",
        f"Reason: {said.reason or said.move_reason or '-'}",
        f"Movement: {said.movement or said.move or '-'}",
        f"Action: {action}",
    ]
    if step.refreshed is not None and (said.subtask or said.plan):
        parts.append("Reasoning: " + ("regenerated" if step.refreshed else _reused(step.staleness)))
    if not said.complete and said.problems:
        parts.append("Unparsed: " + "; ".join(said.problems[:2]))
    return parts


def _reused(staleness: int | None) -> str:
    if staleness is None:
        return "reused from an earlier step"
    return f"from {staleness} step{'s' if staleness != 1 else ''} ago"


def render_rollout(steps: list[RolloutStep], task: str, success: bool, size: int = 384) -> list[Image.Image]:
    """Every step's frame with its reasoning; the last frame also says how the episode ended."""
    rendered = []
    for t, step in enumerate(steps):
        parts = step_caption(step, task)
        if t == len(steps) - 1:
            parts.append(f"Episode ended after {len(steps)} steps: {'SUCCESS' if success else 'failure'}")
        rendered.append(
            annotated_frame(
                step.frame,
                size,
                now=step.gripper_px,
                target=lookahead_fraction(step.reasoning),
                colour=segment_colour(0 if success else 3),
                chip=f" step {t + 1}/{len(steps)} ",
                lines=caption_lines(parts, size),
            )
        )
    return same_size(rendered)


def trace_steps(trace: RolloutTrace, data: dict[str, Any]) -> list[RolloutStep]:
    """Pair the hooks' frames/reasoning with `rollout()`'s actions, up to the first env's end."""
    actions = data["action"][0].numpy()
    done = data["done"][0].numpy()
    n_steps = int(np.argmax(done)) + 1 if done.any() else len(actions)
    return [
        RolloutStep(
            trace.frames[t],
            trace.reasoning[t],
            actions[t],
            trace.gripper_px[t],
            trace.refreshed[t],
            trace.staleness[t],
        )
        for t in range(n_steps)
    ]


def reasoning_record(reasoning: ParsedReasoning | None) -> dict[str, Any]:
    """The parsed reasoning of one step as JSON-able text (for `rollout_info.json`)."""
    if reasoning is None:
        return {}
    keys = ("subtask", "reason", "gripper_next", "movement", "plan", "move", "complete", "problems")
    return {key: getattr(reasoning, key) for key in keys}


def run_episode(
    env: Any, policy: Any, processors: tuple[Any, Any, Any, Any], seed: int | None
) -> tuple[list[RolloutStep], bool, str]:
    """One episode of the first sub-env through LeRobot's `rollout`; (steps, success, task)."""
    from lerobot.scripts.lerobot_eval import rollout

    trace = RolloutTrace()
    env_pre, env_post, pre, post = processors
    with torch.no_grad():
        data = rollout(
            env, policy, env_pre, env_post, pre, post,
            seeds=None if seed is None else [seed],
            render_callback=trace.on_render,
            predicted_latents_callback=trace.on_policy,
        )  # fmt: skip
    steps = trace_steps(trace, data)
    success = bool(data["success"][0, : len(steps)].any())
    task = _task(env)
    return steps, success, task


def _task(env: Any) -> str:
    for name in ("task_description", "task"):
        try:
            return str(next(iter(env.call(name))))
        except (AttributeError, NotImplementedError):
            continue
    return ""


def write_rollout(
    steps: list[RolloutStep], success: bool, task: str, out_dir: Path, episode: int, size: int, fps: float
) -> dict[str, Any]:
    """The episode's video, its first annotated frame as PNG, and its per-step record."""
    frames = render_rollout(steps, task, success, size)
    video = write_video(frames, out_dir / f"rollout_episode{episode}.mp4", fps)
    still = out_dir / f"rollout_episode{episode}_first.png"
    frames[0].save(still)
    return {
        "episode": episode,
        "task": task,
        "success": success,
        "steps": len(steps),
        "video": video.name,
        "reasoning": [reasoning_record(s.reasoning) for s in steps],
        "refreshed": [s.refreshed for s in steps],
        "staleness": [s.staleness for s in steps],
        "actions": [s.action.round(5).tolist() for s in steps],
    }


def save_summary(records: list[dict[str, Any]], out_dir: Path) -> Path:
    """`rollout_info.json`, written atomically."""
    summary = {
        "n_episodes": len(records),
        "success_rate": float(np.mean([r["success"] for r in records])) if records else 0.0,
        "episodes": records,
    }
    path = out_dir / "rollout_info.json"
    write_text_atomically(path, json.dumps(summary, indent=2))
    return path


@dataclass
class RolloutVizConfig(EvalPipelineConfig):
    """`lerobot-eval`'s flags (`--policy.path`, `--env.*`, `--eval.n_episodes`, `--seed`, `--rename_map`,
    `--output_dir`) plus how to draw; runs one env at a time."""

    size: int = 384  # display size of the square frame in px (Bridge's 256 px frames are upscaled)
    fps: float = 0.0  # video frame rate; 0 = the env's `fps` (5 for Bridge tasks)


def rollout_viz(cfg: RolloutVizConfig) -> Path:
    """Build env, policy and processors as `lerobot-eval` does, run `eval.n_episodes` drawn episodes."""
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    if cfg.policy is None:
        raise ValueError("emma-viz rollout needs --policy.path (or --policy.type for random weights)")
    envs = make_env(cfg.env, n_envs=1, use_async_envs=False)
    env = next(iter(next(iter(envs.values())).values()))
    policy = make_policy(cfg=cfg.policy, env_cfg=cfg.env, rename_map=cfg.rename_map)
    policy.eval()
    overrides = {
        "device_processor": {"device": str(policy.config.device)},
        "rename_observations_processor": {"rename_map": cfg.rename_map},
    }
    pre, post = make_pre_post_processors(
        policy_cfg=cfg.policy, pretrained_path=cfg.policy.pretrained_path, preprocessor_overrides=overrides
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
    out_dir = Path(cfg.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fps = cfg.fps or float(getattr(cfg.env, "fps", 5))
    records = []
    try:
        for episode in progress(range(cfg.eval.n_episodes), desc="rollouts", unit="episode"):
            seed = None if cfg.seed is None else cfg.seed + episode
            steps, success, task = run_episode(env, policy, (env_pre, env_post, pre, post), seed)
            records.append(write_rollout(steps, success, task, out_dir, episode, cfg.size, fps))
            outcome = "success" if success else "failure"
            logger.info("episode %d: %s after %d steps", episode, outcome, len(steps))
    finally:
        env.close()
    return save_summary(records, out_dir)
