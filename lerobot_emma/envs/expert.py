"""A scripted pick-and-place expert for the Bridge twins that acts only through Bridge 7-D actions.

It sees what a policy sees (the Bridge state) plus privileged object boxes (`SimplerBridgeEnv.objects`),
and emits `[dx, dy, dz, droll, dpitch, dyaw, gripper]` deltas with a 0/1 gripper, exactly what a Bridge
policy sends through the same conversion: if the conventions were wrong, it would miss. Phases:
approach -> descend -> grasp -> lift -> move -> place -> release -> retreat -> done.

The WidowX controller moves a *target* pose by each delta (`use_target=True`) and the arm lags it by a
step or two, so the expert integrates its own commanded position and aims the next delta from it, not
from the measured one (which would overshoot); the measured state only decides when a waypoint is reached.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_emma.envs.maniskill_bridge import ObjectPose

PHASES = ("approach", "descend", "grasp", "lift", "move", "place", "release", "retreat", "done")
OPEN, CLOSED = 1.0, 0.0


@dataclass(frozen=True)
class ExpertConfig:
    """Waypoint geometry and pacing (metres, radians, 5 Hz steps)."""

    hover: float = 0.07  # approach height above the source's centre, and the lift height
    grasp_depth: float = 0.0  # TCP height relative to the source's centre when the fingers close
    # Grasp point shift along the source's long axis (its model-frame direction): off a thin neck
    # around which the object would pivot out of the fingers (the spoon's).
    grasp_shift: float = 0.0
    min_tcp_height: float = 0.012  # ... but at least this far above the source's bottom
    place_clearance: float = 0.01  # gap between the carried object's bottom and the target's top
    retreat: float = 0.05  # rise after releasing
    max_step: float = 0.04  # translation per step (Bridge clips executed actions at 0.05)
    carry_step: float = 0.025  # ... while holding the object, gentler so it does not slip out
    max_yaw_step: float = 0.25  # yaw per step (Bridge's rotation clip)
    tolerance: float = 0.006  # measured distance at which a waypoint counts as reached
    settle_steps: int = 3  # most steps spent waiting for the arm once the command has arrived
    grasp_steps: int = 3  # steps with the gripper closing before lifting
    release_steps: int = 2  # steps with the gripper opening before retreating
    lifted: float = 0.02  # the source must rise this much during the lift, else the grasp is retried
    max_retries: int = 1
    # How near the commanded position must come to a waypoint to count as there: 0 = exactly (the
    # commands land on it); with noise injection the command is moved off it by every executed step.
    command_tolerance: float = 0.0


# Per-task settings (by ManiSkill env id); other tasks use the defaults.
TASK_CONFIGS = {"PutSpoonOnTableClothInScene-v1": ExpertConfig(grasp_shift=0.03)}


def expert_config(env_id: str) -> ExpertConfig:
    return TASK_CONFIGS.get(env_id, ExpertConfig())


def aligned_yaw(current_yaw: float, long_axis_yaw: float) -> float:
    """Gripper yaw that puts the fingers across an object's long axis, the nearer of the two (mod pi).

    At Bridge yaw 0 the WidowX fingers close along the base y axis, so yaw = the long axis heading.
    """
    offset = float((long_axis_yaw - current_yaw + np.pi) % (2 * np.pi) - np.pi)
    if offset > np.pi / 2:
        offset -= np.pi
    elif offset < -np.pi / 2:
        offset += np.pi
    return current_yaw + offset


@dataclass(frozen=True)
class Waypoint:
    """What a phase does: move the TCP to `position` with `yaw` (and stay `hold` steps), gripper as given."""

    position: np.ndarray
    yaw: float
    gripper: float
    hold: int = 0


class BridgeExpert:
    """Stateful expert: `reset` with the first state, then `act` each step; `phase` names the current one.

    Each phase's waypoint is fixed when the phase starts, from the objects as they are then: once grasped,
    the source moves (and tilts) with the gripper, so later waypoints must not chase it.
    """

    def __init__(self, config: ExpertConfig | None = None) -> None:
        self.config = config or ExpertConfig()
        self.phase = PHASES[0]

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def reset(self, state: np.ndarray, objects: dict[str, ObjectPose]) -> None:
        self._command = np.asarray(state[:3], dtype=np.float64).copy()
        self._yaw = float(state[5])
        self._retries = 0
        self._source_z0 = float(objects["source"].centre[2])
        self._grasp_z = self._command[2]
        self._carry = np.zeros(3)  # source centre - TCP, measured after the lift
        self._enter(PHASES[0], objects)

    def act(self, state: np.ndarray, objects: dict[str, ObjectPose]) -> np.ndarray:
        """The Bridge action for this step (moving on from finished phases first)."""
        while self._finished(state):
            self._advance(state, objects)
        return self._move()

    def perturbed(self, translation: np.ndarray) -> None:
        """The last action was executed with `translation` (metres) added: the controller's target moved
        by it, so the commanded position the next deltas are aimed from moves too (noise injection)."""
        self._command = self._command + np.asarray(translation, dtype=np.float64)

    # ---------------------------------------------------------------------------------- phases

    def _waypoint(self, objects: dict[str, ObjectPose]) -> Waypoint:
        """The current phase's waypoint, from the objects and the commanded pose as they are now."""
        cfg, source, target = self.config, objects["source"], objects["target"]
        here, yaw = self._command, self._yaw
        grasp_xy = (source.centre + cfg.grasp_shift * source.long_axis)[:2]
        if self.phase == "approach":
            above = np.array([*grasp_xy, source.centre[2] + cfg.hover])
            return Waypoint(above, aligned_yaw(yaw, source.long_axis_yaw), OPEN)
        if self.phase == "descend":
            bottom = source.centre[2] - source.half_height
            grasp_z = max(source.centre[2] + cfg.grasp_depth, bottom + cfg.min_tcp_height)
            return Waypoint(np.array([*grasp_xy, grasp_z]), yaw, OPEN)
        if self.phase == "grasp":
            return Waypoint(here, yaw, CLOSED, cfg.grasp_steps)
        if self.phase == "release":
            return Waypoint(here, yaw, OPEN, cfg.release_steps)
        place_z = target.centre[2] + target.half_height + source.half_height + cfg.place_clearance
        place_z -= self._carry[2]
        travel_z = max(self._grasp_z + cfg.hover, place_z + cfg.hover / 2)
        drop_xy = target.centre[:2] - self._carry[:2]
        if self.phase == "lift":
            return Waypoint(np.array([*here[:2], travel_z]), yaw, CLOSED)
        if self.phase == "move":
            return Waypoint(np.array([*drop_xy, travel_z]), yaw, CLOSED)
        if self.phase == "place":
            return Waypoint(np.array([*drop_xy, place_z]), yaw, CLOSED)
        if self.phase == "retreat":
            return Waypoint(here + np.array([0.0, 0.0, cfg.retreat]), yaw, OPEN)
        return Waypoint(here, yaw, OPEN)

    def _enter(self, phase: str, objects: dict[str, ObjectPose]) -> None:
        self.phase, self._waited = phase, 0
        self._goal = self._waypoint(objects)

    def _finished(self, state: np.ndarray) -> bool:
        """A hold phase after `hold` steps; a motion once commanded there and the arm is close (or waited)."""
        goal = self._goal
        if self.phase == "done":
            return False
        if goal.hold:
            return self._waited >= goal.hold
        off = float(np.linalg.norm(goal.position - self._command))
        arrived = off <= self.config.command_tolerance and goal.yaw == self._yaw
        close = np.linalg.norm(np.asarray(state[:3]) - goal.position) < self.config.tolerance
        return arrived and (close or self._waited >= self.config.settle_steps)

    def _advance(self, state: np.ndarray, objects: dict[str, ObjectPose]) -> None:
        source = objects["source"]
        if self.phase == "descend":
            self._grasp_z = self._command[2]
        if self.phase == "lift":
            self._carry = source.centre - np.asarray(state[:3], dtype=np.float64)
            failed = source.centre[2] - self._source_z0 < self.config.lifted
            if failed and self._retries < self.config.max_retries:  # dropped or missed: try again
                self._retries += 1
                self._enter("approach", objects)
                return
        self._enter(PHASES[PHASES.index(self.phase) + 1], objects)

    def _move(self) -> np.ndarray:
        """Step the commanded pose toward the waypoint within the per-step limits; the Bridge action."""
        cfg, goal = self.config, self._goal
        limit = cfg.carry_step if goal.gripper == CLOSED else cfg.max_step
        delta = goal.position - self._command
        distance = float(np.linalg.norm(delta))
        if distance > limit:
            delta *= limit / distance
        dyaw = float(np.clip(goal.yaw - self._yaw, -cfg.max_yaw_step, cfg.max_yaw_step))
        if distance <= cfg.command_tolerance and dyaw == 0.0:
            self._waited += 1
        # land exactly on the waypoint, so arrival is an equality and never float drift
        self._command = goal.position.copy() if distance <= limit else self._command + delta
        self._yaw = goal.yaw if abs(goal.yaw - self._yaw) <= cfg.max_yaw_step else self._yaw + dyaw
        return np.array([*delta, 0.0, 0.0, dyaw, goal.gripper], dtype=np.float32)
