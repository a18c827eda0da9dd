"""The questions the annotation stage asks about an episode, each with its prompt, validation, re-ask
message and offline (heuristic) answer, so the runner treats them alike."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from lerobot_emma.annotate.config import AnnotationRequest, AnnotatorConfig
from lerobot_emma.annotate.heuristic import heuristic_annotation
from lerobot_emma.annotate.move_reasons import (
    build_move_prompt,
    heuristic_move_reasons,
    move_feedback,
    parse_move_answer,
)
from lerobot_emma.annotate.parse import InvalidAnswer, parse_answer
from lerobot_emma.annotate.prompt import Prompt, build_prompt, retry_feedback

Labels = tuple[tuple[str, ...], ...]  # validated answer: e.g. (subtasks, reasons)


@dataclass(frozen=True)
class Question:
    """`prompt` and `heuristic` also get the subtasks already answered (empty for the first question)."""

    name: str
    prompt: Callable[[AnnotationRequest, AnnotatorConfig, tuple[str, ...]], Prompt]
    parse: Callable[[str | None, Prompt], Labels]  # raises InvalidAnswer
    feedback: Callable[[InvalidAnswer, Prompt], str]
    heuristic: Callable[[AnnotationRequest, tuple[str, ...]], Labels]


# Emma-X §3.2: one (subtask, reason) per segment, from the key frames
SEGMENTS = Question(
    name="segments",
    prompt=lambda request, config, _: build_prompt(request, config),
    parse=lambda answer, prompt: parse_answer(answer, prompt.segment_count),
    feedback=lambda error, prompt: retry_feedback(error.outcome, error.detail, prompt.segment_count),
    heuristic=lambda request, _: heuristic_annotation(request),
)
# ECoT's MOVE REASONING: one reason per frame (`move_reasons`)
MOVE_REASONS = Question(
    name="move reasons",
    prompt=build_move_prompt,
    parse=parse_move_answer,
    feedback=move_feedback,
    heuristic=heuristic_move_reasons,
)
