"""ECoT's move-reasoning question (`annotate.move_reasons`): prompt, parser, heuristic, and the runner asking
it after the segment question, against a real local OpenAI-compatible server."""

import re
import sqlite3
from dataclasses import replace

import numpy as np
import pytest
from vlm_fixtures import Reply, make_request, segment_count, valid_answer

from lerobot_emma.annotate import AnnotationStats, AnnotatorConfig, InvalidAnswer, annotate_many
from lerobot_emma.annotate.cache import AnnotationCache
from lerobot_emma.annotate.move_reasons import (
    build_move_prompt,
    heuristic_move_reasons,
    parse_move_answer,
)
from lerobot_emma.annotate.prompt import Prompt
from lerobot_emma.labels import ecot

KEY = "sk-test-move-secret"


def moving_request(key: str = "ep|0"):
    """12 frames, 3 segments: forward 2 cm a step, then a grasp and a lift (so the primitives differ)."""
    request = make_request(key, segments=3, per_segment=4)
    states = np.zeros((12, 7), np.float32)
    states[:, 0] = np.minimum(np.arange(12), 5) * 0.02
    states[8:, 2] = (np.arange(8, 12) - 7) * 0.02
    states[:, 6] = np.where(np.arange(12) < 6, 1.0, 0.0)
    return replace(request, states=states)


def move_answer(steps: int, skip: tuple[int, ...] = ()) -> str:
    lines = [f"{i}: <move_reason>reason for step {i}</move_reason>" for i in range(steps) if i not in skip]
    return "Overview of the task...\n\n" + "\n".join(lines) + "\nFINISHED"


def steps_asked(body: dict) -> int:
    text = body["messages"][0]["content"][0]["text"]
    return int(re.search(r"every step id from 0 to (\d+)", text).group(1)) + 1


def answer_either(body: dict) -> Reply:
    """The fake VLM answers whichever question it is asked."""
    text = body["messages"][0]["content"][0]["text"]
    if "<move_reason>" in text:
        return Reply(move_answer(steps_asked(body)))
    return Reply(valid_answer(segment_count(body)))


def config(vlm, **overrides):
    fields = {
        "backend": "openai",
        "base_url": f"{vlm.root}/v1",
        "progress": False,
        "backoff_s": 0.01,
        "move_reasoning": True,
    }
    return AnnotatorConfig(**{**fields, **overrides})


def test_prompt_shows_ecots_primitive_dictionary_the_subtasks_and_the_first_frame():
    request = moving_request()
    subtasks = ("reach the carrot", "grasp the carrot", "lift the carrot")
    prompt = build_move_prompt(request, AnnotatorConfig(), subtasks)
    primitives = ecot.move_primitives(request.states)
    assert len(set(primitives)) > 2  # the trajectory is not one move
    for i, move in enumerate(primitives):
        assert f'    {i}: "{move}",\n' in prompt.text
    assert '"put carrot on plate"' in prompt.text
    assert (
        "- steps 0 to 3: reach the carrot\n- steps 4 to 7: grasp the carrot\n- steps 8 to 11: lift the carrot"
        in (prompt.text)
    )
    assert "every step id from 0 to 11" in prompt.text and prompt.text.endswith("FINISHED.")
    assert prompt.segment_count == 12 and prompt.image_count == 1
    other = build_move_prompt(request, AnnotatorConfig(), ("a", "b", "c"))
    assert other.digest() != prompt.digest()  # a changed subtask misses the cache


def test_one_frame_episodes_have_no_move_question():
    request = make_request("ep|1", segments=1, per_segment=1)
    with pytest.raises(ValueError, match="at least 2 frames"):
        build_move_prompt(request, AnnotatorConfig(), ("reach",))


def prompt_for(steps: int) -> Prompt:
    return Prompt(text="", parts=(), segment_count=steps)


def test_parser_reads_every_step_keeps_the_last_repeat_and_strips():
    text = move_answer(3) + "\n1:   <move_reason>  again, later  </move_reason>"
    assert parse_move_answer(text, prompt_for(3)) == (
        ("reason for step 0", "again, later", "reason for step 2"),
    )
    markdown = "**0:** no\n0: <move_reason>a</move_reason>\n1:<move_reason>b</move_reason>"
    assert parse_move_answer(markdown, prompt_for(2)) == (("a", "b"),)


@pytest.mark.parametrize(
    ("text", "outcome", "detail"),
    [
        (None, "no response", "empty"),
        ("   ", "no response", "empty"),
        ("0: reason without tags\n1: another", "no dict", "move_reason"),
        (move_answer(4, skip=(2,)), "wrong segment number", "steps 2 "),
        (
            "0: <move_reason>a</move_reason>\n1: <move_reason>  </move_reason>",
            "wrong segment number",
            "steps 1 ",
        ),
        (
            "0: <move_reason>a < b</move_reason>\n1: <move_reason>b</move_reason>",
            "wrong segment number",
            "steps 0 ",
        ),
        ("0: <move_reason>" + "x" * 100_001 + "</move_reason>", "wrong format", "characters"),
    ],
)
def test_parser_rejects_with_the_reason(text, outcome, detail):
    steps = 2 if "  </move_reason>" in str(text) or "a < b" in str(text) else 4
    with pytest.raises(InvalidAnswer) as error:
        parse_move_answer(text, prompt_for(steps))
    assert error.value.outcome == outcome and detail in error.value.detail


def test_heuristic_joins_each_primitive_to_its_segments_subtask():
    request = moving_request()
    subtasks = ("reach the carrot", "grasp the carrot", "lift the carrot")
    (reasons,) = heuristic_move_reasons(request, subtasks)
    primitives = ecot.move_primitives(request.states)
    assert len(reasons) == 12
    for t, (reason, move) in enumerate(zip(reasons, primitives, strict=True)):
        subtask = subtasks[t // 4]
        expected = (
            f"to {subtask}, the arm holds its pose for now"
            if move == "stop"
            else f"to {subtask}, the arm should {move} now"
        )
        assert reason == expected


def test_heuristic_backend_fills_move_reasons_only_when_asked():
    request = moving_request()
    plain = next(annotate_many([request], AnnotatorConfig(progress=False)))
    assert plain.ok and plain.move_reasons is None and plain.move_error is None
    [asked] = annotate_many([request], AnnotatorConfig(progress=False, move_reasoning=True))
    assert asked.ok and asked.move_reasons == heuristic_move_reasons(request, asked.subtasks)[0]


def test_runner_asks_the_move_question_after_the_segments_and_caches_both(vlm, tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    vlm.default = answer_either
    cache = tmp_path / "cache.sqlite"
    [result] = annotate_many([moving_request()], config(vlm, cache_path=cache))
    assert result.ok and result.subtasks == ("subtask 1", "subtask 2", "subtask 3")
    assert result.move_reasons == tuple(f"reason for step {i}" for i in range(12))
    assert vlm.hits == 2
    move_text = vlm.seen[1].body["messages"][0]["content"][0]["text"]
    assert "- steps 0 to 3: subtask 1" in move_text  # the move question sees the answered subtasks
    [again] = annotate_many([moving_request()], config(vlm, cache_path=cache))
    assert again.move_reasons == result.move_reasons and again.cached and vlm.hits == 2
    with sqlite3.connect(cache) as db:
        assert db.execute("SELECT COUNT(*) FROM answers").fetchone() == (2,)


def test_an_invalid_move_answer_is_asked_again_with_the_reason(vlm, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    vlm.default = answer_either
    vlm.script.extend([Reply(valid_answer(3)), Reply(move_answer(12, skip=(5, 6)))])
    [result] = annotate_many([moving_request()], config(vlm))
    assert result.ok and len(result.move_reasons) == 12 and vlm.hits == 3
    retry = vlm.seen[2].body["messages"]
    assert "no reason for steps 5, 6" in str(retry[-1]["content"])


def test_failed_move_reasons_keep_the_episode_and_say_why(vlm, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    vlm.script.extend([Reply(valid_answer(3)), Reply("no"), Reply("no"), Reply("still no")])
    stats = AnnotationStats()
    [result] = annotate_many([moving_request()], config(vlm), stats=stats)
    assert result.ok and result.subtasks == ("subtask 1", "subtask 2", "subtask 3")
    assert result.move_reasons is None and result.move_error == "no dict" and vlm.hits == 4
    assert (stats.ok, stats.failed, stats.moves_failed) == (1, 0, 1)


def test_caches_from_before_the_answers_table_are_still_read(tmp_path):
    path = tmp_path / "old.sqlite"
    with sqlite3.connect(path) as db:
        db.execute(
            "CREATE TABLE annotations (episode_key TEXT, prompt_hash TEXT, backend TEXT, model TEXT, "
            "subtasks TEXT, reasons TEXT, PRIMARY KEY (episode_key, prompt_hash, backend, model))"
        )
        row = ("ep", "h", "openai", "m", '["s1", "s2"]', '["r1", "r2"]')
        db.execute("INSERT INTO annotations VALUES (?, ?, ?, ?, ?, ?)", row)
    cache = AnnotationCache(path)
    assert cache.get(("ep", "h", "openai", "m")) == (("s1", "s2"), ("r1", "r2"))
    assert cache.get(("ep", "other", "openai", "m")) is None
    cache.close()
