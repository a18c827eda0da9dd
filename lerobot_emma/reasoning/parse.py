"""Generated text and ids read back into `ParsedReasoning`, defensively: model output is untrusted, so
nothing here raises on it; what cannot be read is listed in `problems`."""

from __future__ import annotations

import bisect
import functools
import operator
import re
from collections.abc import Sequence
from typing import Any

from lerobot_emma.labels.motion import MotionPlan, parse_motion_plan
from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer
from lerobot_emma.reasoning.cot import (
    ACTION_DIM,
    ACTION_MARKER,
    ECOT_TAGS,
    TAG_RE,
    Ablations,
    ParsedReasoning,
    check_format,
    ecot_dropped_tags,
    ids_to_bins,
)

_POINT_RE = re.compile(r"^\[\s*(-?\d{1,6})\s*,\s*(-?\d{1,6})\s*\]$")
_POINTS_RE = re.compile(r"^\[\s*(-?\d{1,6}(?:\s*,\s*-?\d{1,6})*)?\s*\]$")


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
        return [tag for tag in ECOT_TAGS if tag not in ecot_dropped_tags(ablations)]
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
    check_format(cot_format)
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
        (m for m in TAG_RE[cot_format].finditer(text) if m.group(1) == ACTION_MARKER[cot_format]), None
    )
    if match is None:
        return None
    return next((k for k, start in enumerate(starts) if start >= match.end()), len(ids))


def tag_start(ids: Sequence[int], tokenizer: Any, cot_format: str, tags: Sequence[str]) -> int | None:
    """Index of the id holding the first character of the first of `tags` in generated ids (so an ECoT
    `▁MO` piece counts as the tag's), None when none of them occurs."""
    check_format(cot_format)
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
    check_format(cot_format)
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
    check_format(cot_format)
    clean, ended, problems = _clean_ids(ids, tokenizer)
    table = piece_table(tokenizer)
    marker = _marker_index(clean, table, cot_format)
    text_ids = clean if marker is None else clean[:marker]
    text = tokenizer.decode(text_ids, skip_special_tokens=True, clean_up_tokenization_spaces=False)
    parsed = parse_text(text, cot_format, ablations)
    if marker is None:
        groups, group_problems = [], [f"no {ACTION_MARKER[cot_format]}: marker"]
    else:
        groups, group_problems = _parse_groups(clean[marker:], table, action_tokenizer)
    if not ended and cot_format != "openvla":
        group_problems.append("no EOS: generation was cut")
    complete = parsed.complete and bool(groups) and not group_problems
    return _replace(
        parsed, actions=groups, complete=complete, problems=problems + parsed.problems + group_problems
    )
