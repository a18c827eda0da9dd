"""ECoT's MOVE REASONING per frame: the question ECoT asks its LLM, the parser for its tagged answer, and
the offline heuristic.

ECoT (Zawalski et al. 2024, MichalZawalski/embodied-CoT @1813ad7, `full_reasonings.py`; the facts are in
`../shared/reference/ecot.md` §5) asks one LLM call per episode, showing the instruction, a scene
description and a dictionary of each step's primitive move (`{i}: "{primitive}"`), and wants one answer per
step with the reasoning in tags, `<move_reason>` among them, then `FINISHED`. Its parser takes `N:` followed
by the tags, values `[^<]*`, and keeps the last of a repeated step (§5.2).

Here, in our words and with the same contract, only `<move_reason>` is asked for (the other tags come from
our own labels): the prompt shows the instruction, the primitives in ECoT's dictionary form, the subtask of
each step interval from the segment annotation (so the reasons agree with SUBTASK), and the first frame in
place of ECoT's scene caption (which ECoT's captioner wrote from that frame). An answer is valid when every
step has a non-empty reason.
"""

from __future__ import annotations

import re

import numpy as np

from lerobot_emma.annotate.config import AnnotationRequest, AnnotatorConfig
from lerobot_emma.annotate.parse import MAX_ANSWER_CHARS, InvalidAnswer
from lerobot_emma.annotate.prompt import Prompt, encode_jpeg
from lerobot_emma.labels import ecot

MOVE_PROMPT_TEMPLATE = """# Annotate the training trajectory with the reasoning behind each move

The robot successfully completed the task given by the instruction: "{instruction}". One primitive move of \
its arm was executed per step; here they are, as a dictionary from the step id to the move about to be \
executed at that step:

```python
trajectory_features = {{
{moves}
}}
```

The trajectory was split into high-level steps (subtasks), by step interval:
{subtasks}

The image shows the scene at step 0.

For every step, explain why the arm should execute that step's move now, and which features of the scene \
(where the relevant objects are, obstacles, what of the task is done and what remains) call for it. Answer \
with exactly one line per step, for every step id from 0 to {last}, in the form
<step id>: <move_reason>why this move is executed now</move_reason>
Do not group steps, and use no "<" inside a reason. End the answer with the single word FINISHED."""

_STEP = re.compile(r"(\d+):\s*<move_reason>([^<]*)</move_reason>")


def build_move_prompt(
    request: AnnotationRequest, config: AnnotatorConfig, subtasks: tuple[str, ...]
) -> Prompt:
    """The move-reasoning question for one episode; `subtasks`: one per segment (from the segment question).
    `Prompt.segment_count` is the number of steps asked about."""
    primitives = ecot.move_primitives(request.states)  # ValueError for 1 frame, as MOVE has none
    moves = "\n".join(f'    {i}: "{move}",' for i, move in enumerate(primitives))
    text = MOVE_PROMPT_TEMPLATE.format(
        instruction=request.instruction,
        moves=moves,
        subtasks=_subtask_intervals(request.segment_ids, subtasks),
        last=len(primitives) - 1,
    )
    scene = encode_jpeg(request.frames[0], config.image_size)
    return Prompt(text=text, parts=("Step 0:", scene), segment_count=len(primitives))


def _subtask_intervals(segment_ids: np.ndarray, subtasks: tuple[str, ...]) -> str:
    ids = np.asarray(segment_ids)
    lines = []
    for segment, subtask in enumerate(subtasks):
        frames = np.flatnonzero(ids == segment)
        lines.append(f"- steps {frames[0]} to {frames[-1]}: {subtask}")
    return "\n".join(lines)


def parse_move_answer(text: str | None, prompt: Prompt) -> tuple[tuple[str, ...]]:
    """`(reasons,)`, one stripped reason per step 0..n-1, or raise `InvalidAnswer`. The answer is untrusted:
    size-bounded and read with one linear regex; a repeated step keeps its last reason, as ECoT's parser."""
    if text is None or not text.strip():
        raise InvalidAnswer("no response", "the answer is empty")
    if len(text) > MAX_ANSWER_CHARS:
        raise InvalidAnswer("wrong format", f"the answer has {len(text)} characters, over {MAX_ANSWER_CHARS}")
    reasons = {int(step): reason.strip() for step, reason in _STEP.findall(text)}
    if not reasons:
        raise InvalidAnswer("no dict", "no '<step id>: <move_reason>...</move_reason>' line in the answer")
    steps = prompt.segment_count
    missing = [step for step in range(steps) if not reasons.get(step)]
    if missing:
        shown = ", ".join(map(str, missing[:10])) + (", ..." if len(missing) > 10 else "")
        raise InvalidAnswer("wrong segment number", f"no reason for steps {shown} (of 0 to {steps - 1})")
    return (tuple(reasons[step] for step in range(steps)),)


def move_feedback(error: InvalidAnswer, prompt: Prompt) -> str:
    """The user turn after an invalid answer: names the failure and restates the format."""
    return (
        f"Your answer was rejected ({error.outcome}: {error.detail}). Answer again with exactly one line per "
        f"step, for every step id from 0 to {prompt.segment_count - 1}: "
        "<step id>: <move_reason>why this move is executed now</move_reason>, then FINISHED."
    )


def heuristic_move_reasons(request: AnnotationRequest, subtasks: tuple[str, ...]) -> tuple[tuple[str, ...]]:
    """`(reasons,)` offline: a template joining each step's primitive to its segment's subtask, e.g. "to
    reach the carrot, the arm should move forward left now". It restates the labels; it sees nothing."""
    reasons = []
    moves = ecot.move_primitives(request.states)
    for move, segment in zip(moves, np.asarray(request.segment_ids), strict=True):
        subtask = subtasks[int(segment)]
        if move == ecot.STOP:
            reasons.append(f"to {subtask}, the arm holds its pose for now")
        else:
            reasons.append(f"to {subtask}, the arm should {move} now")
    return (tuple(reasons),)
