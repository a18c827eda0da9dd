"""Offline subtasks and reasons from gripper events and end-effector motion; no network, no model.

Per segment, the binarised gripper *action* (1 = open) decides the subtask: a close inside the segment is
"grasp", an open is "release"; otherwise the segment is before the first grasp ("reach"), while holding
(lift / move / place / hold, by the dominant motion) or after a release ("retreat"). A gripper change
between frames t-1 and t belongs to the segment of frame t.

Objects come from the instruction (`task_objects`): the words after the verb (and a particle such as
"up") up to the first preposition are the object; the words after the first destination preposition that
follows are the target. "put carrot on plate" -> carrot, on, plate; "put cup from counter or drying rack
into sink" -> cup, into, sink ("from ..." names the source and is skipped).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from lerobot_emma.annotate.config import AnnotationRequest
from lerobot_emma.labels.gripper import binarize_gripper

MOVE_THRESHOLD_M = 0.01  # displacement below 1 cm counts as no motion
_PARTICLES = {"up", "down", "out", "off", "over", "away", "on"}
_ARTICLES = {"the", "a", "an", "some"}
_SOURCE_WORDS = {"from", "out", "off"}
_DESTINATIONS = (  # longest first, so "on top of" wins over "on"
    ("on", "top", "of"),
    ("in", "front", "of"),
    ("next", "to"),
    ("onto",),
    ("into",),
    ("inside",),
    ("on",),
    ("in",),
    ("to",),
    ("towards",),
    ("toward",),
    ("under",),
    ("over",),
    ("near",),
    ("behind",),
    ("beside",),
    ("at",),
)
_CLAUSE_ENDS = {"and", "then", ",", ".", ";"}
_SINGLE_PREPOSITIONS = {words[0] for words in _DESTINATIONS if len(words) == 1} | _SOURCE_WORDS
_DIRECTIONS = (("forward", "backward"), ("left", "right"), ("up", "down"))  # +x, +y, +z in Bridge's frame


@dataclass(frozen=True)
class TaskObjects:
    """What the instruction manipulates and where it goes (`relation` "on", "into", ...; None = no target)."""

    object: str
    relation: str | None = None
    target: str | None = None


def task_objects(instruction: str) -> TaskObjects:
    tokens = re.findall(r"[a-z0-9']+|[,.;]", instruction.lower())
    i = 1  # tokens[0] is the verb
    while i < len(tokens) and tokens[i] in _PARTICLES | _ARTICLES:
        i += 1
    start = i
    while i < len(tokens) and tokens[i] not in _SINGLE_PREPOSITIONS | _CLAUSE_ENDS:
        i += 1
    obj = _phrase(tokens[start:i]) or "object"
    while i < len(tokens):
        words = _destination_at(tokens, i)
        if words:
            end = i + len(words)
            while end < len(tokens) and tokens[end] not in _CLAUSE_ENDS:
                end += 1
            target = _phrase(tokens[i + len(words) : end])
            if target:
                return TaskObjects(obj, " ".join(words), target)
        i += 1
    return TaskObjects(obj)


def _destination_at(tokens: list[str], i: int) -> tuple[str, ...] | None:
    return next((words for words in _DESTINATIONS if tuple(tokens[i : i + len(words)]) == words), None)


def _phrase(tokens: list[str]) -> str:
    return " ".join(t for t in tokens if t not in _ARTICLES)


def heuristic_annotation(request: AnnotationRequest) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(subtasks, reasons), one per segment of `request`."""
    objects = task_objects(request.instruction)
    command = binarize_gripper(request.actions[:, 6])
    ids = np.asarray(request.segment_ids)
    holding = command[0] < 0.5
    released = False
    subtasks, reasons = [], []
    for segment in range(request.num_segments):
        frames = np.flatnonzero(ids == segment)
        first, last = int(frames[0]), int(frames[-1])
        changes = np.diff(command[max(first - 1, 0) : last + 1])
        events = ["grasp" if change < 0 else "release" for change in changes[changes != 0]]
        motion = request.states[min(last + 1, len(ids) - 1), :3] - request.states[first, :3]
        if events:
            subtask, reason = _event_text(events, objects)
            holding = events[-1] == "grasp"
            released = released or "release" in events
        else:
            subtask, reason = _motion_text(motion, objects, holding, released)
        subtasks.append(subtask)
        reasons.append(reason)
    return tuple(subtasks), tuple(reasons)


def _event_text(events: list[str], objects: TaskObjects) -> tuple[str, str]:
    obj = objects.object
    if len(set(events)) > 1:
        return f"{events[0]} and {events[1]} the {obj}", f"the gripper {_verbs(events)} on the {obj}"
    if events[0] == "grasp":
        return f"grasp the {obj}", f"the gripper has reached the {obj} and closes on it"
    where = f" {objects.relation} the {objects.target}" if objects.target else ""
    return f"release the {obj}", f"the {obj} is{where or ' in place'}, so the gripper opens to let go of it"


def _verbs(events: list[str]) -> str:
    return " and then ".join("closes" if event == "grasp" else "opens" for event in events[:2])


def _motion_text(motion: np.ndarray, objects: TaskObjects, holding: bool, released: bool) -> tuple[str, str]:
    obj = objects.object
    direction = _direction_words(motion)
    moving = f"moving {direction}" if direction else "not moving"
    if not holding:
        if released:
            return "retreat", f"the {obj} has been released, so the gripper is open and {moving} away from it"
        return f"reach the {obj}", f"the gripper is open and {moving} toward the {obj}"
    horizontal, vertical = float(np.linalg.norm(motion[:2])), float(motion[2])
    toward = f" toward the {objects.target}" if objects.target else ""
    if max(horizontal, abs(vertical)) < MOVE_THRESHOLD_M:
        return f"hold the {obj}", f"the gripper is closed on the {obj} and {moving}"
    if horizontal >= abs(vertical):
        return f"move the {obj}{toward}", f"the gripper holds the {obj} and carries it {direction}"
    if vertical > 0:
        return f"lift the {obj}", f"the gripper holds the {obj} and raises it off the surface"
    if objects.target:
        placement = f"place the {obj} {objects.relation} the {objects.target}"
        return placement, f"the gripper holds the {obj} and lowers it{toward}"
    return f"lower the {obj}", f"the gripper holds the {obj} and lowers it"


def _direction_words(motion: np.ndarray) -> str:
    """Axes moved by at least `MOVE_THRESHOLD_M`, in x, y, z order (as Emma-X's movement plan): e.g.
    "forward and down". Not largest first: which axis moved most flips between near-identical scenes,
    where the directions do not (docs/simulation.md, item 21)."""
    words = [
        positive if motion[axis] > 0 else negative
        for axis, (positive, negative) in enumerate(_DIRECTIONS)
        if abs(motion[axis]) >= MOVE_THRESHOLD_M
    ]
    return " and ".join(words)
