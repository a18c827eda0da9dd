"""Chain-of-thought targets of Emma-X, ECoT and OpenVLA as token ids, and a parser of generated ids.

Targets are the ids that follow the inference prompt (`emma_x_prompt_ids`, `ecot_prompt`,
`openvla_prompt_ids`), so `prompt_ids + target.ids` is what the release tokenised from the whole
training string `{prompt} {assistant.strip()}</s>`. Action ids are inserted directly (never through
their characters); text segments are tokenised in the context they had in that whole string:

- the first segment follows the prompt's final `:` and a space (`Out: REASONING` -> `:`, `▁RE`), so it
  is encoded after an anchor `\\n:` that is dropped again;
- a segment after an action id (the `;` between groups) starts a fresh piece with no `▁`, so it is
  encoded after an anchor `\\n` (a byte piece that never merges) that is dropped again.

No Llama-2 piece merges an action character with a neighbour, so the result equals the whole-string
tokenisation (checked in the tests on every action id). As in the release, Prismatic's `PurePromptBuilder`
strips the assistant message, so the `\\n` that ends the POLICIES block is not trained: an Emma-X target
ends `...<7 ids>` + EOS. The parser accepts it either way.

Actions are bins 0..255 in `ActionTokenizer` order: bin `b` is id `vocab_size - 1 - b` (digitize index
minus one), so bin 0 is the lowest value (-1) and bin 255 the highest.
"""

from __future__ import annotations

import bisect
import functools
import json
import operator
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from lerobot_emma.labels.motion import MotionPlan, parse_motion_plan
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
_ACTION_MARKER = {"emma_x": "POLICIES", "ecot": "ACTION"}
# Emma-X tags open a line; ECoT tags follow a space. Longer tags first so `SUBTASK REASONING` wins.
TAG_RE = {
    "emma_x": re.compile(r"(?m)^[ \t]*(" + "|".join(EMMA_TAGS) + "):"),
    "ecot": re.compile(r"\b(" + "|".join(ECOT_TAGS) + "):"),
}
_POINT_RE = re.compile(r"^\[\s*(-?\d{1,6})\s*,\s*(-?\d{1,6})\s*\]$")
_POINTS_RE = re.compile(r"^\[\s*(-?\d{1,6}(?:\s*,\s*-?\d{1,6})*)?\s*\]$")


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


def _check_format(cot_format: str) -> None:
    if cot_format not in COT_FORMATS:
        raise ValueError(f"unknown cot_format {cot_format!r}; choose one of {COT_FORMATS}")


def prompt_in_loss(cot_format: str, label_mask: str) -> bool:
    """Whether the prompt's ids are labels too.

    Under `release` only ECoT's are: its labels equal its input ids, the Vicuna system prompt and the user
    turn included (`../shared/reference/ecot.md` §1.4). Emma-X masks the prompt up to `Out:` (`mask_inst`,
    emma_x.md §7) and OpenVLA trains only its action ids and EOS (openvla.md), which is what the target
    after our inference prompt holds for both. `answer` masks the prompt for every format.
    """
    _check_format(cot_format)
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


# ---------------------------------------------------------------------------------------------- build


def _point(xy: Sequence[int]) -> str:
    return f"[{int(xy[0])}, {int(xy[1])}]"  # Python list formatting, as the release writes it


def _emma_head(fields: CotFields, ablations: Ablations) -> str:
    """The text before the action ids: present blocks joined by a blank line, then `POLICIES:\\n`."""
    blocks = []
    if not ablations.without_grounded_reasoning:
        blocks.append(f"REASONING: {fields.reason}\nSUBTASK: {fields.subtask}\n")
    if not ablations.without_lookahead_gripper:
        if fields.gripper_next is None:
            raise ValueError(
                "gripper_next is None but the NEXT GRIPPER block is on (without_lookahead_gripper)"
            )
        _check_point(fields.gripper_next, "gripper_next")  # unclamped, as the release writes it
        blocks.append(f"NEXT GRIPPER: {_point(fields.gripper_next)}\n")
    if not ablations.without_motion_plan:
        blocks.append(f"MOVEMENT:\n{fields.movement}\n")
    return "".join(block + "\n" for block in blocks) + "POLICIES:\n"


def _ecot_tag_values(fields: CotFields, ablations: Ablations) -> list[tuple[str, str]]:
    for xy in fields.gripper_positions:
        _check_point(xy, "gripper_positions")
    flat = ", ".join(str(int(v)) for xy in fields.gripper_positions for v in xy)
    pairs = [
        ("TASK", fields.task),
        ("PLAN", fields.plan),
        ("VISIBLE OBJECTS", fields.visible_objects),
        ("SUBTASK REASONING", fields.reason),
        ("SUBTASK", fields.subtask),
        ("MOVE REASONING", fields.move_reason),
        ("MOVE", fields.move),
        ("GRIPPER POSITION", f"[{flat}]" if fields.gripper_positions else ""),  # ECoT's empty value
    ]
    return [(tag, value) for tag, value in pairs if tag not in _ecot_dropped(ablations)]


def _ecot_dropped(ablations: Ablations) -> set[str]:
    dropped = set()
    if ablations.without_motion_plan:
        dropped |= {"MOVE REASONING", "MOVE"}
    if ablations.without_lookahead_gripper:
        dropped.add("GRIPPER POSITION")
    if ablations.without_grounded_reasoning:
        dropped |= {"SUBTASK REASONING", "SUBTASK"}
    return dropped


def _ecot_head(fields: CotFields, ablations: Ablations) -> str:
    """ECoT's reasoning + ` ACTION: `, without the leading `TASK: ` that `ecot_prompt` already ends with."""
    text = " ".join(f"{tag}: {value}" for tag, value in _ecot_tag_values(fields, ablations)) + " ACTION: "
    return text.removeprefix("TASK: ")


def _check_point(xy: Sequence[int], name: str) -> None:
    """Two ints (any: the releases write off-frame points unclamped)."""
    try:
        values = [operator.index(v) for v in xy]
    except TypeError:
        values = []
    if len(values) != 2:
        raise ValueError(f"{name} must be two ints, got {xy!r}")


def _segments(
    fields: CotFields, cot_format: str, ablations: Ablations, action_tokenizer: ActionTokenizer
) -> list[str | tuple[int, ...]]:
    """The target as text pieces and action-id groups (tuples), in order, without EOS."""
    _check_format(cot_format)
    groups = [tuple(bins_to_ids(group, action_tokenizer)) for group in fields.actions]
    if not groups or any(len(group) != ACTION_DIM for group in groups):
        raise ValueError(f"actions must be one or more groups of {ACTION_DIM} bins, got {fields.actions!r}")
    if cot_format != "emma_x" and len(groups) != 1:
        raise ValueError(f"{cot_format} predicts one action per step, got {len(groups)} groups")
    if cot_format == "openvla":
        return [groups[0]]
    if cot_format == "ecot":
        return [_ecot_head(fields, ablations), groups[0]]
    if fields.head is not None and ablations != Ablations():
        raise ValueError("a verbatim head cannot be ablated: its blocks are not known apart")
    head = _emma_head(fields, ablations) if fields.head is None else fields.head + "POLICIES:\n"
    segments: list[str | tuple[int, ...]] = [head]
    for index, group in enumerate(groups):
        segments += [";", group] if index else [group]
    return segments


@functools.lru_cache(maxsize=8)
def _anchor_ids(tokenizer: Any, anchor: str) -> tuple[int, ...]:
    return tuple(tokenizer(anchor, add_special_tokens=False)["input_ids"])


def _encode_after(tokenizer: Any, anchor: str, text: str) -> list[int]:
    """Ids of `text` as tokenised right after `anchor` (dropped), so it gets the whole string's context."""
    prefix = _anchor_ids(tokenizer, anchor)
    ids = tokenizer(anchor + text, add_special_tokens=False)["input_ids"]
    if tuple(ids[: len(prefix)]) != prefix:
        raise RuntimeError(
            f"tokenizer merged the anchor {anchor!r} into {text[:20]!r}; not a Llama tokenizer?"
        )
    return ids[len(prefix) :]


def build_target(
    tokenizer: Any,
    fields: CotFields,
    cot_format: str,
    ablations: Ablations = Ablations(),
    action_tokenizer: ActionTokenizer | None = None,
) -> TargetIds:
    """Target ids to append after the format's inference prompt ids (see the module docstring)."""
    action_tokenizer = action_tokenizer or ActionTokenizer()
    ids: list[int] = []
    positions: list[int] = []
    for segment in _segments(fields, cot_format, ablations, action_tokenizer):
        if isinstance(segment, tuple):
            positions += range(len(ids), len(ids) + len(segment))
            ids += segment
        else:
            ids += _encode_after(tokenizer, "\n:" if not ids else "\n", (" " if not ids else "") + segment)
    return TargetIds(ids=[*ids, tokenizer.eos_token_id], action_positions=positions)


def target_text(
    tokenizer: Any,
    fields: CotFields,
    cot_format: str,
    ablations: Ablations = Ablations(),
    action_tokenizer: ActionTokenizer | None = None,
) -> str:
    """The release's assistant text (action ids as their characters): `f"{prompt} {text}</s>"` is its
    training string. A reference for tests and logs, never for building ids."""
    action_tokenizer = action_tokenizer or ActionTokenizer()
    parts = _segments(fields, cot_format, ablations, action_tokenizer)
    return "".join(
        "".join(tokenizer.convert_ids_to_tokens(list(part))) if isinstance(part, tuple) else part
        for part in parts
    )


def action_prefix_ids(tokenizer: Any, cot_format: str, after_prompt: bool = True) -> list[int]:
    """Ids that put the model straight into action decoding: `POLICIES:\\n` (Emma-X), `ACTION: ` (ECoT).

    `after_prompt` gives them as they follow the inference prompt (the release's `action_policy_only`
    layout); `False` gives `\\nPOLICIES:\\n` / ` ACTION: ` to append to generated text. OpenVLA: none.
    """
    _check_format(cot_format)
    if cot_format == "openvla":
        return []
    if after_prompt:
        text = " POLICIES:\n" if cot_format == "emma_x" else " ACTION: "
        return _encode_after(tokenizer, "\n:", text)
    return _encode_after(tokenizer, "\n", "\nPOLICIES:\n" if cot_format == "emma_x" else " ACTION: ")


# ---------------------------------------------------------------------------------------------- parse


def _split_tags(text: str, cot_format: str) -> tuple[dict[str, str], list[str]]:
    """Tag -> stripped value (first occurrence), and problems (repeats, leading text)."""
    matches = list(TAG_RE[cot_format].finditer(text))
    values: dict[str, str] = {}
    problems: list[str] = []
    lead = text[: matches[0].start() if matches else len(text)].strip()
    if cot_format == "ecot" and not any(m.group(1) == "TASK" for m in matches):
        values["TASK"] = lead  # the prompt ended in `TASK:`, so the output starts with its value
    elif lead:
        problems.append(f"text before the first tag: {lead[:40]!r}")
    for index, match in enumerate(matches):
        tag = match.group(1)
        end = matches[index + 1].start() if index + 1 < len(matches) else len(text)
        if tag in values:
            problems.append(f"{tag} repeated; kept the first")
            continue
        values[tag] = text[match.end() : end].strip()
    return values, problems


def _parse_point(value: str | None, name: str, problems: list[str]) -> tuple[int, int] | None:
    """`[x, y]`, any ints of up to 6 digits: the release writes NEXT GRIPPER unclamped (`[-2, 229]`)."""
    if value is None:
        return None
    match = _POINT_RE.match(value)
    if match is None:
        problems.append(f"{name} is not an [x, y] point: {value[:40]!r}")
        return None
    return int(match.group(1)), int(match.group(2))


def _parse_points(value: str | None, problems: list[str]) -> list[tuple[int, int]] | None:
    """ECoT's flat `[x0, y0, x1, y1, ...]` on the 256 grid, any ints of up to 6 digits (its fit's pixels
    are unclamped); `""` (its value for no track) is no points."""
    if value is None:
        return None
    if not value:
        return []
    match = _POINTS_RE.match(value)
    numbers = [int(v) for v in match.group(1).split(",")] if match and match.group(1) else []
    if match is None or len(numbers) % 2:
        problems.append(f"GRIPPER POSITION is not a list of [x, y] points: {value[:40]!r}")
        return None
    return list(zip(numbers[::2], numbers[1::2], strict=True))


def gripper_positions(value: str) -> list[tuple[int, int]]:
    """A GRIPPER POSITION value as ECoT writes it (`observation.ecot.gripper_position`) as its points;
    `""` (unknown) is none. `ValueError` when it is not one."""
    problems: list[str] = []
    points = _parse_points(value, problems)
    if points is None:
        raise ValueError(problems[0])
    return points


def _parse_plan(movement: str | None, problems: list[str]) -> MotionPlan | None:
    if movement is None:
        return None
    try:
        return parse_motion_plan(movement)
    except (ValueError, OverflowError) as error:
        problems.append(f"MOVEMENT is not a motion plan: {str(error)[:80]}")
        return None


def _expected_tags(cot_format: str, ablations: Ablations) -> list[str]:
    if cot_format == "ecot":
        return [tag for tag in ECOT_TAGS if tag not in _ecot_dropped(ablations)]
    tags = []
    if not ablations.without_grounded_reasoning:
        tags += ["REASONING", "SUBTASK"]
    if not ablations.without_lookahead_gripper:
        tags.append("NEXT GRIPPER")
    if not ablations.without_motion_plan:
        tags.append("MOVEMENT")
    return [*tags, "POLICIES"]


def parse_text(text: str, cot_format: str, ablations: Ablations = Ablations()) -> ParsedReasoning:
    """The reasoning part of decoded output (actions are read from ids). Never raises on `text`.

    `complete` means every block the format and ablations expect is there and readable, up to the
    action marker; `ValueError` only for an unknown `cot_format`.
    """
    _check_format(cot_format)
    if not isinstance(text, str):
        return ParsedReasoning(problems=[f"expected text, got {type(text).__name__}"])
    if cot_format == "openvla":
        return ParsedReasoning(complete=True)
    values, problems = _split_tags(text, cot_format)
    missing = [tag for tag in _expected_tags(cot_format, ablations) if tag not in values]
    problems += [f"{tag} missing" for tag in missing]
    n_problems = len(problems)
    if cot_format == "ecot":
        parsed = ParsedReasoning(
            subtask=values.get("SUBTASK"),
            reason=values.get("SUBTASK REASONING"),
            task=values.get("TASK"),
            plan=values.get("PLAN"),
            visible_objects=values.get("VISIBLE OBJECTS"),
            move_reason=values.get("MOVE REASONING"),
            move=values.get("MOVE"),
            gripper_positions=_parse_points(values.get("GRIPPER POSITION"), problems),
            problems=problems,
        )
    else:
        movement = values.get("MOVEMENT")
        parsed = ParsedReasoning(
            subtask=values.get("SUBTASK"),
            reason=values.get("REASONING"),
            gripper_next=_parse_point(values.get("NEXT GRIPPER"), "NEXT GRIPPER", problems),
            movement=movement,
            movement_plan=_parse_plan(movement, problems),
            problems=problems,
        )
    return _replace(parsed, complete=not missing and len(problems) == n_problems)


def _replace(parsed: ParsedReasoning, **changes: Any) -> ParsedReasoning:
    return ParsedReasoning(**{**parsed.__dict__, **changes})


@functools.lru_cache(maxsize=4)
def piece_table(tokenizer: Any) -> tuple[str, ...]:
    """Per id, the piece's text for locating tags (`▁` -> space, byte pieces -> one char, specials -> '')."""
    special = set(tokenizer.all_special_ids)
    pieces = tokenizer.convert_ids_to_tokens(list(range(len(tokenizer))))
    table = []
    for index, piece in enumerate(pieces):
        if index in special or piece is None:
            table.append("")
        elif re.fullmatch(r"<0x[0-9A-Fa-f]{2}>", piece):
            byte = int(piece[3:5], 16)
            table.append(chr(byte) if byte < 128 else "?")
        else:
            table.append(piece.replace("▁", " "))
    return tuple(table)


def _clean_ids(ids: Sequence[int], tokenizer: Any) -> tuple[list[int], bool, list[str]]:
    """Valid ids up to the first EOS, whether an EOS was seen, and what was dropped."""
    clean: list[int] = []
    dropped = 0
    table = piece_table(tokenizer)
    special = set(tokenizer.all_special_ids) - {tokenizer.eos_token_id}
    try:
        items = list(ids)
    except TypeError:
        return [], False, [f"ids are not a sequence: {type(ids).__name__}"]
    for item in items:
        try:
            value = operator.index(item)
        except TypeError:
            dropped += 1
            continue
        if value == tokenizer.eos_token_id:
            return clean, True, [f"dropped {dropped} invalid or special ids"] if dropped else []
        if 0 <= value < len(table) and value not in special:
            clean.append(value)
        else:
            dropped += 1
    return clean, False, [f"dropped {dropped} invalid or special ids"] if dropped else []


def _offsets(ids: Sequence[int], table: tuple[str, ...]) -> tuple[list[int], str]:
    """The pieces' text (for locating tags) and where each id's piece starts in it; unknown ids add ''."""
    starts, text = [], ""
    for i in ids:
        starts.append(len(text))
        text += table[i] if 0 <= i < len(table) else ""
    return starts, text


def _marker_index(ids: list[int], table: tuple[str, ...], cot_format: str) -> int | None:
    """Index of the first id after the action marker (`POLICIES:` / `ACTION:`), or None without one."""
    if cot_format == "openvla":
        return 0
    starts, text = _offsets(ids, table)
    match = next(
        (m for m in TAG_RE[cot_format].finditer(text) if m.group(1) == _ACTION_MARKER[cot_format]), None
    )
    if match is None:
        return None
    return next((k for k, start in enumerate(starts) if start >= match.end()), len(ids))


def tag_start(ids: Sequence[int], tokenizer: Any, cot_format: str, tags: Sequence[str]) -> int | None:
    """Index of the id holding the first character of the first of `tags` in generated ids (so an ECoT
    `▁MO` piece counts as the tag's), None when none of them occurs."""
    _check_format(cot_format)
    if cot_format == "openvla":
        return None
    starts, text = _offsets(ids, piece_table(tokenizer))
    positions = [m.start(1) for m in TAG_RE[cot_format].finditer(text) if m.group(1) in tags]
    return bisect.bisect_right(starts, min(positions)) - 1 if positions else None


def action_start(
    ids: Sequence[int], tokenizer: Any, action_tokenizer: ActionTokenizer, cot_format: str
) -> int | None:
    """Index of the first action id after the action marker (`POLICIES:` / `ACTION:`) in generated ids,
    None without one: what precedes it is the whole reasoning plus the marker, where action decoding
    resumes (an all-reasoning reuse)."""
    _check_format(cot_format)
    ids = list(ids)
    marker = _marker_index(ids, piece_table(tokenizer), cot_format)
    if marker is None:
        return None
    first, last = action_tokenizer.first_id, action_tokenizer.last_id
    return next((k for k in range(marker, len(ids)) if first <= ids[k] <= last), None)


def _is_group(ids: list[int], action_tokenizer: ActionTokenizer) -> bool:
    first, last = action_tokenizer.first_id, action_tokenizer.last_id
    return len(ids) == ACTION_DIM and all(first <= i <= last for i in ids)


def _parse_groups(
    ids: list[int], table: tuple[str, ...], action_tokenizer: ActionTokenizer
) -> tuple[list[list[int]], list[str]]:
    """`;`-separated groups of exactly 7 action ids, up to the first newline; others are dropped."""
    problems: list[str] = []
    start = next((k for k, i in enumerate(ids) if table[i].strip()), len(ids))
    section: list[int] = []
    for k, i in enumerate(ids[start:], start):
        if "\n" in table[i]:
            if any(table[j].strip() for j in ids[k:]):
                problems.append("text after the action groups ignored")
            break
        section.append(i)
    chunks: list[list[int]] = [[]]
    for i in section:
        if table[i].strip() == ";":
            chunks.append([])
        elif table[i].strip():
            chunks[-1].append(i)
    groups = []
    for chunk in chunks if section else []:
        if _is_group(chunk, action_tokenizer):
            groups.append(ids_to_bins(chunk, action_tokenizer))
        else:
            problems.append(f"dropped a malformed action group of {len(chunk)} ids")
    if not groups:
        problems.append("no action group")
    return groups, problems


def parse_generated(
    ids: Sequence[int],
    tokenizer: Any,
    action_tokenizer: ActionTokenizer,
    cot_format: str,
    ablations: Ablations = Ablations(),
) -> ParsedReasoning:
    """Read generated ids (untrusted; stops at EOS): reasoning via `parse_text`, actions from the ids
    after the marker. Never raises on `ids`.

    `complete`: the text is complete, every group after the marker is 7 action ids (at least one), and
    the output ended with EOS (not required for OpenVLA, which decodes exactly 7 ids).
    """
    _check_format(cot_format)
    clean, ended, problems = _clean_ids(ids, tokenizer)
    table = piece_table(tokenizer)
    marker = _marker_index(clean, table, cot_format)
    text_ids = clean if marker is None else clean[:marker]
    text = tokenizer.decode(text_ids, skip_special_tokens=True, clean_up_tokenization_spaces=False)
    parsed = parse_text(text, cot_format, ablations)
    if marker is None:
        groups, group_problems = [], [f"no {_ACTION_MARKER[cot_format]}: marker"]
    else:
        groups, group_problems = _parse_groups(clean[marker:], table, action_tokenizer)
    if not ended and cot_format != "openvla":
        group_problems.append("no EOS: generation was cut")
    complete = parsed.complete and bool(groups) and not group_problems
    return _replace(
        parsed, actions=groups, complete=complete, problems=problems + parsed.problems + group_problems
    )
