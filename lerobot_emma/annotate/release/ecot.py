"""ECoT's released features (`Embodied-CoT/embodied_features_bridge`, `embodied_features_bridge.json`):
its episodes read and checked, and each step's tag values as ECoT's loader writes them
(`../shared/reference/ecot.md` §1.2, §3.3, §4.2).

The file is `{file_path: {episode_id: {"reasoning": {step: {task, plan, subtask, subtask_reason, move,
move_reason}}, "features": {"gripper_position": [[x, y], ...], "bboxes": [[[prob, name, box], ...], ...],
...}, "metadata": {...}}}}`, steps being raw RLDS steps. ECoT's loader (`make_tf_dict`) writes, per step,
the six text values unstripped, GRIPPER POSITION as `str()` of the flat pixels of steps t..t+4 (the last
pair repeated past the end of the track), VISIBLE OBJECTS as `name [x0, y0, x1, y1]` joined by `", "`,
and `""` for anything absent.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, BinaryIO

from lerobot_emma.annotate.release.index import Record, Rejected

REASONING_KEYS = ("task", "plan", "subtask_reason", "subtask", "move_reason", "move")
GRIPPER_LOOKAHEAD = 5  # ECoT's `gripper_lookahead_n`
MAX_TEXT = 1 << 16


def _check(record: Any) -> str | None:
    """Why `record` is not a usable ECoT episode, or None."""
    if not isinstance(record, dict):
        return f"an episode is a JSON object, got {type(record).__name__}"
    reasoning = record.get("reasoning", {})
    if not isinstance(reasoning, dict):
        return f"'reasoning' must be an object of steps, got {type(reasoning).__name__}"
    for step, values in reasoning.items():
        if not step.isdigit() or not isinstance(values, dict):
            return f"reasoning step {step!r} must be a step number holding an object"
        for key in REASONING_KEYS:
            value = values.get(key, "")
            if not isinstance(value, str):
                return f"reasoning step {step} field {key!r} must be a string, got {type(value).__name__}"
            if len(value) > MAX_TEXT:
                return (
                    f"reasoning step {step} field {key!r} is {len(value):,} characters (limit {MAX_TEXT:,})"
                )
    features = record.get("features", {})
    if not isinstance(features, dict):
        return f"'features' must be an object, got {type(features).__name__}"
    track = features.get("gripper_position")
    if track is not None and not (isinstance(track, list) and all(_pixel(xy) for xy in track)):
        return "features 'gripper_position' must be a list of [x, y] integer pixels"
    return None


def _pixel(xy: Any) -> bool:
    return (
        isinstance(xy, list)
        and len(xy) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in xy)
    )


def read_episodes(stream: BinaryIO) -> Iterator[Record | Rejected]:
    """One record per episode of an `embodied_features_bridge.json` stream, streamed by file path."""
    import ijson  # the streaming parser, needed only here

    number = 0
    for file_path, episodes in ijson.kvitems(stream, "", use_float=True):
        if not isinstance(episodes, dict):
            yield Rejected(number, None, f"file path {file_path[:80]!r} must hold an object of episodes")
            number += 1
            continue
        for episode_id, record in episodes.items():
            trajectory = f"{file_path}|{episode_id}"
            problem = _check(record) or (
                None if episode_id.isdigit() else f"episode id {episode_id!r} is not a number"
            )
            yield Rejected(number, trajectory, problem) if problem else Record(number, trajectory, -1, record)
            number += 1


def gripper_value(track: list[list[int]] | None, step: int) -> str:
    """GRIPPER POSITION at `step`: `str()` of the flat pixels of steps step..step+4, the last pair repeated
    past the end of the track; `""` without a track or past its end."""
    if not track or step >= len(track):
        return ""
    window = [track[min(step + k, len(track) - 1)] for k in range(GRIPPER_LOOKAHEAD)]
    return str([v for xy in window for v in xy])


def boxes_value(boxes: Any, step: int) -> str:
    """VISIBLE OBJECTS at `step`: `name [x0, y0, x1, y1]` per `(prob, name, box)` entry, `", "`-joined."""
    if not isinstance(boxes, list) or step >= len(boxes) or not isinstance(boxes[step], list):
        return ""
    return ", ".join(
        f"{entry[1]} {entry[2]}" for entry in boxes[step] if isinstance(entry, list) and len(entry) == 3
    )


def step_values(record: dict[str, Any], step: int) -> dict[str, str] | None:
    """ECoT's eight tag values at `step` (keys: `REASONING_KEYS` + `gripper`, `bboxes`), or None when the
    release has no reasoning for that step (ECoT's loader then trains with an empty reasoning)."""
    reasoning = record.get("reasoning", {}).get(str(step))
    if reasoning is None:
        return None
    features = record.get("features", {})
    values = {key: reasoning.get(key, "") for key in REASONING_KEYS}
    values["gripper"] = gripper_value(features.get("gripper_position"), step)
    values["bboxes"] = boxes_value(features.get("bboxes"), step)
    return values


def gripper_pixel(record: dict[str, Any], step: int) -> tuple[int, int] | None:
    """ECoT's 256-grid gripper pixel at `step`, None without one."""
    track = record.get("features", {}).get("gripper_position")
    return tuple(track[step]) if track and 0 <= step < len(track) else None  # type: ignore[return-value]
