"""Training on reasoning written for an earlier frame (`policy/stale_reasoning.py`): the history of a
dataset's frames, stale samples' ids and label masks built by hand on a short episode, and the option off
(K = 0) bit for bit as without it."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
import torch
from lerobot.processor import TransitionKey, create_transition
from policy_fixtures import raw_batch

from lerobot_emma import schema
from lerobot_emma.model.modeling import IGNORE_INDEX
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.processor_emma import (
    ACTION_MASK,
    ATTENTION_MASK,
    INPUT_IDS,
    LABELS,
    PROMPT_LENGTH,
    REUSED_LENGTH,
    EmmaPackInputsStep,
)
from lerobot_emma.policy.stale_reasoning import NO_REASONING, ReasoningHistory, StaleReasoning, age_ids
from lerobot_emma.reasoning.prompts import emma_x_prompt

TASK = "put the carrot on the plate"
# One short episode (absolute frame indices 10, 11, 12) behind another (frames 7, 8, 9).
FRAMES = {
    10: ("reach the carrot", "the carrot is ahead", "move forward 30 steps;", (0.5, 0.25)),
    11: ("reach the carrot", "the carrot is ahead", "move forward 15 steps;", (0.5, 0.25)),
    12: ("grasp the carrot", "the gripper is above it", "move downward 9 steps;", (0.75, 0.5)),
}
COLUMNS = (schema.SUBTASK, schema.REASON, schema.MOTION_PLAN, schema.LOOKAHEAD_GRIPPER_PX)


def _history() -> ReasoningHistory:
    index = [12, 7, 10, 8, 11, 9]  # out of order, as parquet files may hold them
    episode = [1, 0, 1, 0, 1, 0]
    values = {i: FRAMES.get(i, (f"earlier {i}", "other episode", f"plan {i}", (0.0, 0.0))) for i in index}
    return ReasoningHistory(index, episode, {c: [values[i][n] for i in index] for n, c in enumerate(COLUMNS)})


def test_the_history_gives_the_frame_k_steps_back_in_the_same_episode():
    history = _history()
    assert history.earlier(12, 1, clamp=False)[schema.MOTION_PLAN] == "move forward 15 steps;"
    assert history.earlier(12, 2, clamp=False)[schema.SUBTASK] == "reach the carrot"
    assert history.earlier(12, 3, clamp=False) is NO_REASONING  # frame 9 is another episode's
    assert history.earlier(12, 3, clamp=True)[schema.MOTION_PLAN] == "move forward 30 steps;"
    assert history.earlier(9, 2, clamp=False)[schema.MOTION_PLAN] == "plan 7"
    with pytest.raises(KeyError, match="frame index 13"):
        history.earlier(13, 1, clamp=False)


def _pack(tokenizer: Path, draws: list[tuple[int, str]] | None, age_cap: int = 0) -> EmmaPackInputsStep:
    step = EmmaPackInputsStep(tokenizer_path=str(tokenizer))
    if draws is not None:
        step.stale = StaleReasoning(1.0, 3, ("high_level", "all_reasoning"), _history(), age_cap)
        step.stale.draw = iter(draws).__next__  # the draws the test works by hand
    return step


def _packed(step: EmmaPackInputsStep, frames: list[int]) -> dict:
    """The step's output for frames of `FRAMES` (their own columns, a zero action: bin 127 or 128)."""
    values = [FRAMES[i] for i in frames]
    observation = {
        "observation.images.image_0": torch.rand(len(frames), 3, 32, 32),
        schema.GRIPPER_PX: torch.tensor([[0.25, 0.5]] * len(frames)),
        **{c: [v[n] for v in values] for n, c in enumerate(COLUMNS[:3])},
        schema.LOOKAHEAD_GRIPPER_PX: torch.tensor([v[3] for v in values]),
    }
    data = {"task": [TASK] * len(frames), "index": torch.tensor(frames)}
    transition = create_transition(
        observation=observation, action=torch.zeros(len(frames), 7), complementary_data=data
    )
    return step(transition)[TransitionKey.OBSERVATION]


def _row(out: dict, b: int) -> tuple[list[int], list[int], int, int]:
    """Row b: its ids and labels (without padding), prompt length and input-only target ids."""
    length = int(out[ATTENTION_MASK][b].sum())
    ids, labels = out[INPUT_IDS][b, :length].tolist(), out[LABELS][b, :length].tolist()
    return ids, labels, int(out[PROMPT_LENGTH][b]), int(out[REUSED_LENGTH][b])


def test_stale_samples_are_the_reuses_ids_with_the_kept_part_masked(llama2_tokenizer_model: Path):
    """Frame 12 acting on frame 11's high level (its MOVEMENT and actions its own), on all of frame 10's
    reasoning (only its actions its own), on the high level of its episode's first frame when k reaches
    before it, and frame 10 before any answer (the action marker alone)."""
    draws = [(1, "high_level"), (2, "all_reasoning"), (5, "high_level"), (1, "all_reasoning")]
    out = _packed(_pack(llama2_tokenizer_model, draws), [12, 12, 12, 10])
    tok = _pack(llama2_tokenizer_model, None).tokenizer
    prompt = emma_x_prompt(TASK, [56, 112])  # CURRENT GRIPPER (0.25, 0.5) on the 224 grid
    # the first segment's (frames 10 and 11), NEXT GRIPPER (0.5, 0.25) on the grid
    first_segment = "REASONING: the carrot is ahead\nSUBTASK: reach the carrot\n\nNEXT GRIPPER: [112, 56]\n\n"
    own_movement = "MOVEMENT:\nmove downward 9 steps;\n\nPOLICIES:\n"  # frame 12's
    kept_and_trained = [
        (first_segment, own_movement),
        (first_segment + "MOVEMENT:\nmove forward 30 steps;\n\nPOLICIES:\n", ""),
        (first_segment, own_movement),
        ("POLICIES:\n", ""),
    ]
    for b, (kept, trained) in enumerate(kept_and_trained):
        ids, labels, n, reused = _row(out, b)
        actions = "".join(tok.convert_ids_to_tokens(ids[-8:-1]))  # the zero action's 7 ids, then EOS
        assert ids == tok(f"{prompt} {kept}{trained}{actions}</s>")["input_ids"], b
        assert n + reused == len(tok(f"{prompt} {kept}")["input_ids"]), b  # the kept ids: input only
        assert labels[: n + reused] == [IGNORE_INDEX] * (n + reused), b
        assert labels[n + reused :] == ids[n + reused :], b
        assert out[ACTION_MASK][b].nonzero().flatten().tolist() == list(range(len(ids) - 8, len(ids) - 1))


@pytest.mark.parametrize(("age_cap", "ages"), [(2, (1, 2, 2)), (1, (1, 1, 1))])
def test_with_the_age_input_the_kept_part_follows_its_age(llama2_tokenizer_model: Path, age_cap, ages):
    """` AGE: k;` before the kept part, k the frames between the two (a clamped draw reaches back to the
    episode's first frame only) capped at `age_cap`; nothing before the action marker alone."""
    draws = [(1, "high_level"), (5, "high_level"), (2, "all_reasoning"), (1, "all_reasoning")]
    out = _packed(_pack(llama2_tokenizer_model, draws, age_cap), [11, 12, 12, 10])
    tok = _pack(llama2_tokenizer_model, None).tokenizer
    prompt = emma_x_prompt(TASK, [56, 112])
    first_segment = "REASONING: the carrot is ahead\nSUBTASK: reach the carrot\n\nNEXT GRIPPER: [112, 56]\n\n"
    first_frame = first_segment + "MOVEMENT:\nmove forward 30 steps;\n\nPOLICIES:\n"  # frame 10's, all of it
    kept_and_trained = [
        (f"AGE: {ages[0]}; {first_segment}", "MOVEMENT:\nmove forward 15 steps;\n\nPOLICIES:\n"),
        (f"AGE: {ages[1]}; {first_segment}", "MOVEMENT:\nmove downward 9 steps;\n\nPOLICIES:\n"),
        (f"AGE: {ages[2]}; {first_frame}", ""),
        ("POLICIES:\n", ""),
    ]
    for b, (kept, trained) in enumerate(kept_and_trained):
        ids, labels, n, reused = _row(out, b)
        actions = "".join(tok.convert_ids_to_tokens(ids[-8:-1]))
        assert ids == tok(f"{prompt} {kept}{trained}{actions}</s>")["input_ids"], b
        assert n + reused == len(tok(f"{prompt} {kept}")["input_ids"]), b
        assert labels[: n + reused] == [IGNORE_INDEX] * (n + reused), b
        assert labels[n + reused :] == ids[n + reused :], b
    assert age_ids(tok, 0, 2) == [] and age_ids(tok, None, 2) == [] and age_ids(tok, 5, 0) == []


def test_without_stale_reasoning_training_is_bit_for_bit_as_before(make_tiny, emma_dataset):
    """K = 0 (or p = 0) attaches nothing: the same batch, and no random number drawn."""
    raw = raw_batch(emma_dataset, [0, 3, 7, 12])
    _, plain, _ = make_tiny()
    for off in (
        {"stale_reasoning_max_steps": 0, "stale_reasoning_prob": 1.0},
        {"stale_reasoning_max_steps": 5},
    ):
        _, pre, _ = make_tiny(**off)
        state = random.getstate()
        a, b = plain(dict(raw)), pre(dict(raw))
        assert random.getstate() == state and REUSED_LENGTH not in b
        assert a.keys() == b.keys()
        for key in (k for k in a if isinstance(a[k], torch.Tensor)):  # NaN gripper pixels equal too
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True)
    assert StaleReasoning(1.0, 0, ("high_level",), _history()).draw() == (0, "")


def test_lerobot_trains_on_stale_samples_of_its_own_dataset(make_tiny, emma_dataset):
    """The history comes from the dataset `make_policy` was built for, as in `lerobot-train`."""
    policy, pre, _ = make_tiny(stale_reasoning_prob=1.0, stale_reasoning_max_steps=4)
    pack = next(s for s in pre.steps if isinstance(s, EmmaPackInputsStep))
    assert len(pack.stale.history) == emma_dataset.meta.total_frames
    random.seed(0)
    batch = pre(raw_batch(emma_dataset, [0, 3, 7, 12]))
    assert (batch[REUSED_LENGTH] > 0).all()  # p = 1: every sample acts on kept reasoning
    loss, _ = policy.train().forward(batch)
    assert torch.isfinite(loss)
    _, fresh_pre, _ = make_tiny()
    with pytest.raises(ValueError, match="loaded from a checkpoint"):
        policy.forward(fresh_pre(raw_batch(emma_dataset, [0])))


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"stale_reasoning_prob": 1.5}, "0 <= stale_reasoning_prob <= 1"),
        ({"stale_reasoning_max_steps": -1}, "stale_reasoning_max_steps >= 0"),
        ({"stale_reasoning_scopes": ["movement"]}, "one or more of"),
        ({"stale_reasoning_scopes": []}, "one or more of"),
        (
            {"cot_format": "openvla", "stale_reasoning_prob": 0.5, "stale_reasoning_max_steps": 3},
            "openvla' has none",
        ),
        ({"stale_reasoning_age_input": True}, "needs stale_reasoning_max_steps > 0"),
    ],
)
def test_bad_stale_reasoning_settings_are_refused(fields, match):
    with pytest.raises(ValueError, match=match):
        EmmaConfig(**fields)
