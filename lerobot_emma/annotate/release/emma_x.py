"""The Emma-X-GCOT release (`declare-lab/Emma-X-GCOT`, `dataset/<tag>/second_version.json`): its samples
read and checked, and split back into the fields our columns hold (`../shared/reference/emma_x.md` §1-3, §6).

A sample is `{current_image_path: "<file_path>|<episode_id>/im_<i>.jpg", user, assistant_reason_level,
assistant_position_level, assistant_movement_level, assistant_action_policy: [[7 normalised actions], ...],
delta_full_state: [7], delta_full_state_norm: [7]}`; the release's loader trains on
`In: {user}\\nOut: {reason}\\n{position}\\n{movement}\\nPOLICIES:\\n{groups}</s>`, the strings stripped.
Frame `i` is the release's own frame index, which starts one RLDS step after ours (its pipeline drops
each episode's step 0): it is our frame at RLDS step `i + 1`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

from lerobot_emma.annotate.release.index import Record, Rejected
from lerobot_emma.reasoning.prompts import EMMA_X_USER_TEMPLATE

TAGS = ("single_policy", "multiple_policy", "aug_multiple_policy")
FILE_NAME = "second_version.json"
STATISTICS = "dataset_statistics.json"
MAX_TEXT = 1 << 16  # characters in one field: far beyond any real sample, a guard against a corrupt file
TEXT_FIELDS = ("current_image_path", "user", "assistant_reason_level", "assistant_position_level",
               "assistant_movement_level")  # fmt: skip
ACTION_BINS = np.linspace(-1.0, 1.0, 256)
_IMAGE_PATH = re.compile(r"^(?P<trajectory>.+\|(?P<episode>\d+))/im_(?P<frame>\d+)\.jpg$", re.S)
_REASON = re.compile(r"^REASONING: (?P<reason>.*)\nSUBTASK: (?P<subtask>.*)\n$", re.S)
_POSITION = re.compile(r"^NEXT GRIPPER: \[(?P<x>-?\d{1,6}), (?P<y>-?\d{1,6})\]\n$")
_MOVEMENT = re.compile(r"^MOVEMENT:\n(?P<movement>.*)\n$", re.S)
_USER = re.compile(
    "^"
    + re.escape(EMMA_X_USER_TEMPLATE)
    .replace(re.escape("{instruction}"), "(?P<instruction>.*)")
    .replace(re.escape("{gripper}"), r"\[(?P<x>-?\d{1,6}), (?P<y>-?\d{1,6})\]")
    + "$",
    re.S,
)


@dataclass(frozen=True)
class EmmaSample:
    """One released sample split into our fields; a block the templates cannot split is None (the
    sample is then trained from its verbatim text)."""

    frame: int
    user: str
    instruction: str | None
    gripper: tuple[int, int] | None  # CURRENT GRIPPER on the 224 grid
    reason: str | None
    subtask: str | None
    gripper_next: tuple[int, int] | None  # NEXT GRIPPER on the 224 grid
    movement: str | None
    answer: str  # the text before `POLICIES:`, as the release assembles it
    policy_bins: list[list[int]]  # the POLICIES block's bins (0..255), as the release tokenises them
    delta_full_state: list[float]

    @property
    def span(self) -> int:
        """Frames from this one to its look-ahead frame (`t_next - t`)."""
        return len(self.policy_bins)

    @property
    def renders(self) -> bool:
        """Whether every block splits, so the columns reproduce the sample's text."""
        fields = (self.instruction, self.gripper, self.reason, self.subtask, self.gripper_next, self.movement)
        return all(value is not None for value in fields)


def release_bins(actions: Any) -> list[list[int]]:
    """The release's action tokenizer on normalised actions: `digitize(clip(a, -1, 1), linspace(-1, 1,
    256))`, id `32000 - d`, as our bins (`d - 1`, 0..255; `reasoning.cot.bins_to_ids` gives the ids)."""
    values = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    return (np.digitize(values, ACTION_BINS) - 1).astype(int).tolist()


def _check(sample: Any) -> str | None:
    """Why `sample` is not a usable release sample, or None."""
    if not isinstance(sample, dict):
        return f"a sample is a JSON object, got {type(sample).__name__}"
    for name in TEXT_FIELDS:
        value = sample.get(name)
        if not isinstance(value, str):
            return f"field {name!r} must be a string, got {type(value).__name__}"
        if len(value) > MAX_TEXT:
            return f"field {name!r} is {len(value):,} characters (limit {MAX_TEXT:,})"
    policy = sample.get("assistant_action_policy")
    if not isinstance(policy, list) or not policy or not all(_numbers(group, 7) for group in policy):
        return "field 'assistant_action_policy' must be a non-empty list of 7 finite numbers each"
    if not _numbers(sample.get("delta_full_state"), 7):
        return "field 'delta_full_state' must be 7 finite numbers"
    return None


def _numbers(values: Any, count: int) -> bool:
    return (
        isinstance(values, list)
        and len(values) == count
        and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values)
    )


def read_samples(stream: BinaryIO) -> Iterator[Record | Rejected]:
    """Records of a `second_version.json` stream (a JSON list of samples), streamed."""
    import ijson  # the streaming parser, needed only here

    for number, sample in enumerate(ijson.items(stream, "item", use_float=True)):
        problem = _check(sample)
        match = _IMAGE_PATH.match(sample["current_image_path"]) if problem is None else None
        if problem is None and match is None:
            problem = (
                f"current_image_path {sample['current_image_path'][:80]!r} is not '<file>|<id>/im_<i>.jpg'"
            )
        if problem is not None:
            yield Rejected(number, _trajectory_of(sample), problem)
            continue
        yield Record(number, match["trajectory"], int(match["frame"]), sample)


def _trajectory_of(sample: Any) -> str | None:
    path = sample.get("current_image_path") if isinstance(sample, dict) else None
    match = _IMAGE_PATH.match(path) if isinstance(path, str) else None
    return match["trajectory"] if match else None


def _point(match: re.Match | None) -> tuple[int, int] | None:
    return None if match is None else (int(match["x"]), int(match["y"]))


def split_sample(frame: int, sample: dict[str, Any]) -> EmmaSample:
    """A checked sample (`read_samples`) split into our fields."""
    user, reason_level = sample["user"], sample["assistant_reason_level"]
    position, movement = sample["assistant_position_level"], sample["assistant_movement_level"]
    user_match, reason_match = _USER.match(user), _REASON.match(reason_level)
    movement_match = _MOVEMENT.match(movement)
    return EmmaSample(
        frame=frame,
        user=user,
        instruction=user_match["instruction"] if user_match else None,
        gripper=_point(user_match),
        reason=reason_match["reason"] if reason_match else None,
        subtask=reason_match["subtask"] if reason_match else None,
        gripper_next=_point(_POSITION.match(position)),
        movement=movement_match["movement"] if movement_match else None,
        answer=f"{reason_level}\n{position}\n{movement}\n",
        policy_bins=release_bins(sample["assistant_action_policy"]),
        delta_full_state=[float(v) for v in sample["delta_full_state"]],
    )
