"""The chain-of-thought formats of Emma-X, ECoT and OpenVLA: their tags, the fields a sample's reasoning
holds, the ablations, which tokens carry the loss, and action bins <-> ids. `targets` writes a sample as
token ids, `parse` reads generated ids back.

Actions are bins 0..255 in `ActionTokenizer` order: bin `b` is id `vocab_size - 1 - b` (digitize index
minus one), so bin 0 is the lowest value (-1) and bin 255 the highest.
"""

from __future__ import annotations

import json
import operator
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

from lerobot_emma.labels.motion import MotionPlan
from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer

COT_FORMATS: tuple[str, ...] = ("emma_x", "ecot", "openvla")
# Which tokens carry the loss. `release`: as each format's authors trained it (`prompt_in_loss`);
# `answer`: the target only, the prompt masked, for every format.
LABEL_MASKS = ("release", "answer")
ACTION_DIM = 7
EMMA_GRID = 224  # CURRENT / NEXT GRIPPER pixels (off-frame points fall off it, written as they are)
EMMA_TAGS = ("REASONING", "SUBTASK", "NEXT GRIPPER", "MOVEMENT", "POLICIES")
ECOT_TAGS = (
    "TASK",
    "PLAN",
    "VISIBLE OBJECTS",
    "SUBTASK REASONING",
    "SUBTASK",
    "MOVE REASONING",
    "MOVE",
    "GRIPPER POSITION",
    "ACTION",
)
ACTION_MARKER = {"emma_x": "POLICIES", "ecot": "ACTION"}
# Emma-X tags open a line; ECoT tags follow a space. Longer tags first so `SUBTASK REASONING` wins.
TAG_RE = {
    "emma_x": re.compile(r"(?m)^[ \t]*(" + "|".join(EMMA_TAGS) + "):"),
    "ecot": re.compile(r"\b(" + "|".join(ECOT_TAGS) + "):"),
}


@dataclass(frozen=True)
class Ablations:
    """The paper's ablations; for Emma-X they give the release's data mixes.

    `without_motion_plan` = `no_movement`, `without_lookahead_gripper` = `no_position`,
    `without_grounded_reasoning` = `no_reason`; two of them give `movement_policy` etc., all three
    `action_policy_only`. For ECoT they drop the matching tags (MOVE REASONING + MOVE; GRIPPER POSITION;
    SUBTASK REASONING + SUBTASK), like its `EXCLUDE_TAGS`. OpenVLA has nothing to drop.
    """

    without_motion_plan: bool = False
    without_lookahead_gripper: bool = False
    without_grounded_reasoning: bool = False


@dataclass(frozen=True)
class CotFields:
    """One sample's reasoning and actions. Text fields round-trip when stripped and on one line.

    `gripper_next` is the look-ahead pixel on the 224 grid (unclamped, as the release writes it);
    `actions` are groups of 7 bins (0..255).
    `head`, when set, is the Emma-X text before `POLICIES:` as a source wrote it (a release sample the
    fields cannot render), used instead of the REASONING ... MOVEMENT blocks.
    The ECoT-only fields: `gripper_positions` are 256-grid pixels, unclamped as ECoT's fit writes them
    (none: ECoT's empty value),
    `visible_objects` the rendered `name [x0, y0, x1, y1], ...` string, `move` the move primitive.
    """

    subtask: str = ""
    reason: str = ""
    gripper_next: tuple[int, int] | None = None
    movement: str = ""
    actions: list[list[int]] = field(default_factory=list)
    head: str | None = None
    task: str = ""
    plan: str = ""
    visible_objects: str = ""
    move_reason: str = ""
    move: str = ""
    gripper_positions: list[tuple[int, int]] = field(default_factory=list)


@dataclass(frozen=True)
class TargetIds:
    """Target continuation ids (ending with EOS) and the indices of its action ids, for split losses."""

    ids: list[int]
    action_positions: list[int]


@dataclass(frozen=True)
class ParsedReasoning:
    """What could be read from generated output; `problems` says what could not, `complete` if nothing."""

    subtask: str | None = None
    reason: str | None = None
    gripper_next: tuple[int, int] | None = None
    movement: str | None = None
    movement_plan: MotionPlan | None = None
    actions: list[list[int]] = field(default_factory=list)
    task: str | None = None
    plan: str | None = None
    visible_objects: str | None = None
    move_reason: str | None = None
    move: str | None = None
    gripper_positions: list[tuple[int, int]] | None = None
    complete: bool = False
    problems: list[str] = field(default_factory=list)


def check_format(cot_format: str) -> None:
    if cot_format not in COT_FORMATS:
        raise ValueError(f"unknown cot_format {cot_format!r}; choose one of {COT_FORMATS}")


def prompt_in_loss(cot_format: str, label_mask: str) -> bool:
    """Whether the prompt's ids are labels too.

    Under `release` only ECoT's are: its labels equal its input ids, the Vicuna system prompt and the user
    turn included (`../shared/reference/ecot.md` §1.4). Emma-X masks the prompt up to `Out:` (`mask_inst`,
    emma_x.md §7) and OpenVLA trains only its action ids and EOS (openvla.md), which is what the target
    after our inference prompt holds for both. `answer` masks the prompt for every format.
    """
    check_format(cot_format)
    if label_mask not in LABEL_MASKS:
        raise ValueError(f"unknown label_mask {label_mask!r}; choose one of {LABEL_MASKS}")
    return label_mask == "release" and cot_format == "ecot"


def parse_policy_bins(text: str, n_bins: int = 256) -> list[list[int]]:
    """A POLICIES block's bins as a dataset stores them (`schema.POLICY_BINS`: JSON `[[7 bins], ...]`);
    `ValueError` unless it is one or more groups of 7 ints in 0..n_bins-1."""
    try:
        groups = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"policy bins are not JSON: {text[:60]!r} ({error})") from None
    valid = (
        isinstance(groups, list)
        and groups
        and all(
            isinstance(g, list)
            and len(g) == ACTION_DIM
            and all(type(b) is int and 0 <= b < n_bins for b in g)
            for g in groups
        )
    )
    if not valid:
        raise ValueError(
            f"policy bins must be groups of {ACTION_DIM} ints in 0..{n_bins - 1}, got {text[:60]!r}"
        )
    return groups


def bins_to_ids(bins: Sequence[int], action_tokenizer: ActionTokenizer) -> list[int]:
    """Bins 0..n_bins-1 -> action ids (`vocab_size - 1 - bin`); `ValueError` outside the range."""
    out = []
    for value in bins:
        b = operator.index(value)
        if not 0 <= b < action_tokenizer.n_bins:
            raise ValueError(f"action bin {b} outside 0..{action_tokenizer.n_bins - 1}")
        out.append(action_tokenizer.last_id - b)
    return out


def ids_to_bins(ids: Sequence[int], action_tokenizer: ActionTokenizer) -> list[int]:
    """Action ids -> bins; the inverse of `bins_to_ids` (callers check `is_action` first)."""
    return [action_tokenizer.last_id - int(i) for i in ids]


def ecot_dropped_tags(ablations: Ablations) -> set[str]:
    """The ECoT tags an ablation drops, like ECoT's `EXCLUDE_TAGS`."""
    dropped = set()
    if ablations.without_motion_plan:
        dropped |= {"MOVE REASONING", "MOVE"}
    if ablations.without_lookahead_gripper:
        dropped.add("GRIPPER POSITION")
    if ablations.without_grounded_reasoning:
        dropped |= {"SUBTASK REASONING", "SUBTASK"}
    return dropped
