"""Grounded subtask + reason annotation per segment (Emma-X §3.2): a VLM (OpenAI-compatible server or
Gemini) prompted with the paper's text and key frames, or an offline heuristic from gripper events; and,
with `AnnotatorConfig.move_reasoning`, ECoT's move reason per frame (`move_reasons`)."""

from lerobot_emma.annotate.config import AnnotationRequest, AnnotationResult, AnnotatorConfig
from lerobot_emma.annotate.heuristic import TaskObjects, heuristic_annotation, task_objects
from lerobot_emma.annotate.parse import OUTCOMES, InvalidAnswer, parse_answer
from lerobot_emma.annotate.prompt import PROMPT_TEMPLATE, Prompt, build_prompt
from lerobot_emma.annotate.runner import AnnotationStats, annotate_many

__all__ = [
    "OUTCOMES",
    "PROMPT_TEMPLATE",
    "AnnotationRequest",
    "AnnotationResult",
    "AnnotationStats",
    "AnnotatorConfig",
    "InvalidAnswer",
    "Prompt",
    "TaskObjects",
    "annotate_many",
    "build_prompt",
    "heuristic_annotation",
    "parse_answer",
    "task_objects",
]
