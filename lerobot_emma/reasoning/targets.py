"""Chain-of-thought targets of Emma-X, ECoT and OpenVLA as token ids (the formats: `cot`).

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
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Sequence
from typing import Any

from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer
from lerobot_emma.reasoning.cot import (
    ACTION_DIM,
    Ablations,
    CotFields,
    TargetIds,
    bins_to_ids,
    check_format,
    ecot_dropped_tags,
)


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
    return [(tag, value) for tag, value in pairs if tag not in ecot_dropped_tags(ablations)]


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
    check_format(cot_format)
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


def reasoning_age_ids(tokenizer: Any, age: int) -> list[int]:
    """Ids of ` AGE: {age};`, our own marker (not in any release), written between the prompt and a reused
    reasoning that was generated `age` steps earlier (`EmmaConfig.stale_reasoning_age_input`)."""
    if age < 1:
        raise ValueError(f"a reused reasoning is at least 1 step old, got age {age}")
    return _encode_after(tokenizer, "\n:", f" AGE: {age};")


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
    check_format(cot_format)
    if cot_format == "openvla":
        return []
    if after_prompt:
        text = " POLICIES:\n" if cot_format == "emma_x" else " ACTION: "
        return _encode_after(tokenizer, "\n:", text)
    return _encode_after(tokenizer, "\n", "\nPOLICIES:\n" if cot_format == "emma_x" else " ACTION: ")
