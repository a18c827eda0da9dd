"""`reasoning_refresh=background`: acting on the cached reasoning while the next one is generated in the
same forward passes (`refresh.Background`), on the tiny backbone."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_reuse import _batch, _policy, _scripted, _step, _target_rows

from lerobot_emma.labels.motion import describe_motions
from lerobot_emma.model.streams import advance, open_streams
from lerobot_emma.policy import refresh
from lerobot_emma.policy.refresh import reasoning_prefix
from lerobot_emma.reasoning.cot import CotFields
from lerobot_emma.reasoning.targets import build_target, reasoning_age_ids

BACKGROUND = {"reasoning_refresh": "background"}
GENERATE_FIRST = {**BACKGROUND, "background_first_step": "generate"}  # a scripted first reasoning


def _answer(policy, subtask: str) -> list[int]:
    """A well-formed Emma-X answer (no EOS) whose subtask tells it apart."""
    fields = CotFields(
        subtask=subtask,
        reason="the carrot is left of the plate",
        gripper_next=(100, 80),
        movement=describe_motions(np.array([[0.02, -0.01, -0.03, 0.0, 0.0, 0.01, 0.0]]))[0],
        actions=[[120, 121, 122, 123, 124, 125, 0]],
    )
    return build_target(policy.tokenizer, fields, "emma_x", action_tokenizer=policy.action_tokenizer).ids[:-1]


def _scripted_pending(monkeypatch, answer: list[int]) -> list[int]:
    """Real `advance` (real compute), then every pending stream's ids replaced by `answer`'s as far as it
    got; it ends where `answer` ends. Returns the list of per-call pass counts."""
    passes: list[int] = []

    def scripted(model, streams, tokens):
        passes.append(advance(model, streams, tokens))
        for stream in streams:
            if stream.eos_token_id is not None:  # a pending answer (the action rows have none)
                stream.ids = answer[: len(stream.ids)]
                stream.ended = len(stream.ids) >= len(answer)
        return passes[-1]

    monkeypatch.setattr(refresh, "advance", scripted)
    return passes


def test_with_the_same_reasoning_it_acts_as_every_n_steps_all_reasoning(make_tiny, emma_dataset, monkeypatch):
    """Same weights, same scripted first reasoning: the background rows' actions (decoded beside their
    pending rows) equal those of the `all_reasoning` reuse, step by step."""
    reuse, pre, _ = _policy(
        make_tiny, reasoning_refresh="every_n_steps", reasoning_refresh_steps=100, reuse_scope="all_reasoning"
    )
    background, _, _ = _policy(make_tiny, **GENERATE_FIRST, background_tokens_per_step=9)
    batch = _batch(pre, emma_dataset, [0, 3])
    full, _ = _target_rows(batch)
    _scripted(monkeypatch, full)
    for step in range(4):
        expected, actions = _step(reuse, batch), _step(background, batch)
        assert torch.equal(actions, expected), step
        assert [r.subtask for r in background.last_reasoning] == [r.subtask for r in reuse.last_reasoning]
    assert all(row.pending is not None for row in background._rows)  # random weights: still going
    assert background.last_info["staleness"] == [3, 3]


def test_a_complete_answer_replaces_the_reasoning_in_use(make_tiny, emma_dataset, monkeypatch):
    policy, pre, _ = _policy(make_tiny, **GENERATE_FIRST, background_tokens_per_step=40)
    batch = _batch(pre, emma_dataset, [0])
    _, prompts = _target_rows(batch)
    first, second = _answer(policy, "grasp the carrot"), _answer(policy, "lift the carrot")
    fake = _scripted(monkeypatch, [prompts[0] + first])
    passes = _scripted_pending(monkeypatch, second)
    steps_to_answer = -(-len(second) // 40)  # its EOS is the next pick, on the last of these steps
    subtasks, staleness, refreshed = [], [], []
    for _ in range(2 + steps_to_answer):
        _step(policy, batch)
        subtasks.append(policy.last_reasoning[0].subtask)
        info = json.loads(json.dumps(policy.last_info))
        staleness.append(info["staleness"][0])
        refreshed.append(info["refreshed"][0])
    assert len(fake.calls) == 1  # the episode's first step, and never again
    assert subtasks == ["grasp the carrot"] * (1 + steps_to_answer) + ["lift the carrot"]
    # opened on step 2's frame; in use from step 2 + steps_to_answer on
    assert staleness == [*range(1 + steps_to_answer), steps_to_answer]
    assert refreshed == [True] + [False] * (1 + steps_to_answer)
    assert policy._rows[0].prefix == reasoning_prefix(
        second, policy.tokenizer, policy.action_tokenizer, "emma_x", "all_reasoning"
    )
    assert policy._rows[0].pending is not None and policy._rows[0].pending_age == 0  # the next, on this frame
    assert passes[0] == 40 and info["dropped_reasoning"] == [0]


def test_with_the_age_input_the_actions_follow_the_age_the_pending_answer_the_prompt(
    make_tiny, emma_dataset, monkeypatch
):
    """`stale_reasoning_age_input`: the acting rows read prompt + ` AGE: k;` + the reasoning in use, while
    the answer opened beside them continues the prompt alone (it shares the prompt's prefill)."""
    policy, pre, _ = _policy(
        make_tiny, **GENERATE_FIRST, stale_reasoning_max_steps=30, stale_reasoning_age_input=True
    )
    batch = _batch(pre, emma_dataset, [0])
    _, prompts = _target_rows(batch)
    first = _answer(policy, "grasp the carrot")
    _scripted(monkeypatch, [prompts[0] + first])
    opened = []

    def recorded(model, pixel_values, inputs, cuts):
        opened.append(([x.tolist() for x in inputs], [[c.length for c in row] for row in cuts]))
        return open_streams(model, pixel_values, inputs, cuts)

    monkeypatch.setattr(refresh, "open_streams", recorded)
    for _ in range(3):
        _step(policy, batch)
    kept = reasoning_prefix(first, policy.tokenizer, policy.action_tokenizer, "emma_x", "all_reasoning")
    age_1 = prompts[0] + reasoning_age_ids(policy.tokenizer, 1) + kept
    assert opened[0] == ([age_1], [[len(age_1), len(prompts[0])]])  # step 2: act at age 1, open an answer
    age_2 = prompts[0] + reasoning_age_ids(policy.tokenizer, 2) + kept
    assert opened[1] == ([age_2], [[len(age_2)]])  # step 3: the answer is still pending
    assert policy.last_info["staleness"] == [2]


def test_unparsable_answers_are_dropped_and_counted(make_tiny, emma_dataset, monkeypatch):
    """A scripted answer without actions: dropped, the old reasoning stays in use."""
    policy, pre, _ = _policy(make_tiny, **GENERATE_FIRST, background_tokens_per_step=30)
    batch = _batch(pre, emma_dataset, [0])
    _, prompts = _target_rows(batch)
    _scripted(monkeypatch, [prompts[0] + _answer(policy, "grasp the carrot")])
    garbage = policy.tokenizer("REASONING: ?? \n\nMOVEMENT:\nwobble", add_special_tokens=False)["input_ids"]
    _scripted_pending(monkeypatch, garbage)
    for _ in range(6):
        _step(policy, batch)
        assert policy.last_reasoning[0].subtask == "grasp the carrot"
    assert policy.last_info["dropped_reasoning"] == [5] and policy.last_info["staleness"] == [5]


@pytest.mark.parametrize("first_step", ["generate", "act"])
def test_random_weights_never_crash_and_rows_stay_independent(
    make_tiny, emma_dataset, first_step, monkeypatch
):
    """Random weights write no tags: every answer (12 ids, 8 a step) is dropped, the rows act after the
    action marker, each row with its own pending answer."""
    policy, pre, _ = make_tiny(**BACKGROUND, background_first_step=first_step, max_new_tokens=12)
    policy.eval()
    batch = _batch(pre, emma_dataset, [0, 3])
    if first_step == "act":  # no step may run a full generation
        monkeypatch.setattr(refresh, "greedy_generate", _refuse)
    opened = 2 if first_step == "generate" else 1  # the step the first pending answer starts on
    for step in range(1, 7):
        assert torch.isfinite(_step(policy, batch)).all()
        rows = policy._rows
        assert [row.dropped for row in rows] == [(step - opened + 1) // 2] * 2
        if (step - opened) % 2 == 0:  # a fresh pending answer, one per row
            keys = [row.pending.layers[0][0] for row in rows]
            assert rows[0].pending is not rows[1].pending and not torch.equal(*keys)
        assert policy.last_info["staleness"] == (
            [0, 0] if step == 1 and first_step == "generate" else [None] * 2
        )
    assert not any(r.complete for r in policy.last_reasoning)
    policy.reset()
    assert policy._rows == [] and policy.last_info["staleness"] == []


def _refuse(*args, **kwargs):
    raise AssertionError("a full generation ran")


def test_background_does_not_combine_with_action_chunks(make_tiny):
    with pytest.raises(ValueError, match="execute_action_chunk"):
        make_tiny(**BACKGROUND, execute_action_chunk=True)
