"""Reasoning reuse (`reasoning_refresh`) and the action-chunk queue of `EmmaPolicy`, on the tiny backbone.

A scripted `greedy_generate` replays well-formed targets (random weights write no tags, so nothing would be
reused), continuing whatever prompt (+ reused prefix) it is given and recording every call's inputs.
"""

from __future__ import annotations

import json

import pytest
import torch
from policy_fixtures import raw_batch

from lerobot_emma import schema
from lerobot_emma.model.generation import GenerationOutput
from lerobot_emma.policy import refresh
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.processor_emma import ATTENTION_MASK, INPUT_IDS, PROMPT_LENGTH
from lerobot_emma.policy.refresh import reasoning_prefix
from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer
from lerobot_emma.reasoning.cot import CotFields, bins_to_ids
from lerobot_emma.reasoning.targets import build_target, reasoning_age_ids

INDICES = [0, 3, 7, 12]
ALL_MODES = ["every_step", "every_n_steps", "until_segment_end"]


class ScriptedGeneration:
    """Stands in for `greedy_generate`: each input must start a scripted row; the rest of it is returned."""

    def __init__(self, rows: list[list[int]]) -> None:
        self.rows = rows
        self.calls: list[list[list[int]]] = []

    def __call__(self, model, pixel_values, prompts, max_new_tokens, **kwargs) -> GenerationOutput:
        inputs = [torch.as_tensor(p).tolist() for p in prompts]
        self.calls.append(inputs)
        out = []
        for ids in inputs:
            row = next(r for r in self.rows if r[: len(ids)] == ids)
            out.append(torch.tensor(row[len(ids) :][:max_new_tokens], dtype=torch.long))
        return GenerationOutput(out, torch.ones(len(out), dtype=torch.bool))

    def actions(self, model, pixel_values, prompts, action_tokenizer, action_dim=7) -> torch.Tensor:
        """Stands in for `generate_action_ids`: the next `action_dim` scripted ids."""
        out = self(model, pixel_values, prompts, action_dim)
        return torch.stack(out.sequences)


def _policy(make_tiny, **overrides) -> tuple[EmmaPolicy, object, object]:
    """The tiny policy in eval mode, with room for a whole scripted target (the fixture caps it at 48)."""
    policy, pre, post = make_tiny(**overrides)
    policy.config.max_new_tokens = 400
    return policy.eval(), pre, post


def _batch(pre, emma_dataset, indices=INDICES) -> dict:
    raw = raw_batch(emma_dataset, indices)
    # Far from the look-ahead, and one pixel apart per row so every row's prompt is distinct.
    raw[schema.GRIPPER_PX] = 0.75 - torch.arange(len(indices))[:, None].expand(-1, 2) / 224
    raw[schema.LOOKAHEAD_GRIPPER_PX] = torch.full((len(indices), 2), 0.25)  # NEXT GRIPPER [56, 56]
    return pre(dict(raw))


def _target_rows(batch: dict) -> tuple[list[list[int]], list[list[int]]]:
    """Per row: prompt + training target without EOS, and the prompt alone."""
    full, prompts = [], []
    for row, n, length in zip(
        batch[INPUT_IDS], batch[PROMPT_LENGTH].tolist(), batch[ATTENTION_MASK].sum(1).tolist(), strict=True
    ):
        full.append(row[: length - 1].tolist())
        prompts.append(row[:n].tolist())
    return full, prompts


def _scripted(monkeypatch, rows: list[list[int]], actions: bool = False) -> ScriptedGeneration:
    """Script `greedy_generate` (and with `actions` the constrained `generate_action_ids` too)."""
    fake = ScriptedGeneration(rows)
    monkeypatch.setattr(refresh, "greedy_generate", fake)
    if actions:
        monkeypatch.setattr(refresh, "generate_action_ids", fake.actions)
    return fake


def _step(policy: EmmaPolicy, batch: dict) -> torch.Tensor:
    with torch.inference_mode():
        actions = policy.select_action(batch)
    assert actions.shape == (len(batch[PROMPT_LENGTH]), 7) and actions.abs().max() <= 1.0
    return actions


def _is_full(call: list[list[int]], prompts: list[list[int]]) -> bool:
    return call == prompts


def test_every_n_steps_refreshes_every_n_and_reuses_the_prefix_in_between(
    make_tiny, emma_dataset, monkeypatch
):
    policy, pre, _ = _policy(make_tiny, reasoning_refresh="every_n_steps", reasoning_refresh_steps=3)
    policy.eval()
    batch = _batch(pre, emma_dataset)
    full, prompts = _target_rows(batch)
    fake = _scripted(monkeypatch, full)
    refreshed = []
    for _ in range(7):
        actions = _step(policy, batch)
        assert (actions - batch["action"]).abs().max() <= 2 / 255
        assert all(r.complete for r in policy.last_reasoning), [r.problems for r in policy.last_reasoning]
        info = json.loads(json.dumps(policy.last_info))  # plain values only
        assert info["reasoning"][0]["subtask"] == policy.last_reasoning[0].subtask
        refreshed.append(info["refreshed"])
    assert [_is_full(call, prompts) for call in fake.calls] == [True, False, False, True, False, False, True]
    assert refreshed == [[full] * len(INDICES) for full in (True, False, False, True, False, False, True)]
    tokenizer = policy.tokenizer
    for b, (row, prompt) in enumerate(zip(full, prompts, strict=True)):
        reused = fake.calls[1][b][len(prompt) :]
        assert reused == reasoning_prefix(row[len(prompt) :], tokenizer, policy.action_tokenizer, "emma_x")
        assert reused
        text = tokenizer.decode(reused)
        assert "SUBTASK:" in text and "NEXT GRIPPER: [56, 56]" in text and "MOVEMENT" not in text
        assert tokenizer.decode(row[len(prompt) + len(reused) :]).startswith("MOVEMENT:")


def test_with_the_age_input_every_reuse_writes_its_age_after_the_prompt(make_tiny, emma_dataset, monkeypatch):
    """`stale_reasoning_age_input`: prompt + ` AGE: k;` + the kept prefix, k the steps since the refresh
    capped at `stale_reasoning_max_steps` (2); a refresh is the prompt alone."""
    policy, pre, _ = _policy(
        make_tiny,
        reasoning_refresh="every_n_steps",
        reasoning_refresh_steps=4,
        stale_reasoning_max_steps=2,
        stale_reasoning_age_input=True,
    )
    batch = _batch(pre, emma_dataset, [0, 3])
    full, prompts = _target_rows(batch)
    tokenizer = policy.tokenizer
    aged = {  # prompt + AGE + the rest of the scripted target, per age written
        age: [
            p + reasoning_age_ids(tokenizer, age) + row[len(p) :]
            for row, p in zip(full, prompts, strict=True)
        ]
        for age in (1, 2)
    }
    fake = _scripted(monkeypatch, full + aged[1] + aged[2])
    for _ in range(5):
        actions = _step(policy, batch)
        assert (actions - batch["action"]).abs().max() <= 2 / 255
        assert all(r.complete for r in policy.last_reasoning), [r.problems for r in policy.last_reasoning]
    ages = [None, 1, 2, 2, None]  # ages 1, 2, 3 (written 2), then the refresh at 4
    for call, age in zip(fake.calls, ages, strict=True):
        for b, (row, prompt) in enumerate(zip(full, prompts, strict=True)):
            if age is None:
                assert call[b] == prompt
                continue
            prefix = reasoning_prefix(row[len(prompt) :], tokenizer, policy.action_tokenizer, "emma_x")
            assert call[b] == prompt + reasoning_age_ids(tokenizer, age) + prefix
    assert tokenizer.decode(reasoning_age_ids(tokenizer, 2)) == "AGE: 2;"


def test_all_reasoning_scope_decodes_only_the_action_ids(make_tiny, emma_dataset, monkeypatch):
    policy, pre, _ = _policy(
        make_tiny, reasoning_refresh="every_n_steps", reasoning_refresh_steps=2, reuse_scope="all_reasoning"
    )
    batch = _batch(pre, emma_dataset, [0, 3])
    full, prompts = _target_rows(batch)
    fake = _scripted(monkeypatch, full, actions=True)
    greedy = []  # the prompts `greedy_generate` saw

    def free(model, pixel_values, inputs, *args, **kwargs):
        greedy.append([torch.as_tensor(p).tolist() for p in inputs])
        return fake(model, pixel_values, inputs, *args, **kwargs)

    monkeypatch.setattr(refresh, "greedy_generate", free)
    for _ in range(3):
        actions = _step(policy, batch)
        assert (actions - batch["action"]).abs().max() <= 2 / 255
        assert all(r.complete for r in policy.last_reasoning), [r.problems for r in policy.last_reasoning]
    assert [_is_full(call, prompts) for call in fake.calls] == [True, False, True]
    assert greedy == [prompts, prompts]  # the reuse (call 1) went through the constrained action decode
    tokenizer, first = policy.tokenizer, policy.action_tokenizer.first_id
    for b, (row, prompt) in enumerate(zip(full, prompts, strict=True)):
        reused = fake.calls[1][b][len(prompt) :]
        assert reused == reasoning_prefix(
            row[len(prompt) :], tokenizer, policy.action_tokenizer, "emma_x", "all_reasoning"
        )
        assert "MOVEMENT:" in tokenizer.decode(reused) and tokenizer.decode(reused).rstrip().endswith(
            "POLICIES:"
        )
        assert all(i >= first for i in row[len(prompt) + len(reused) :][:7])
    assert policy.last_gripper_px == [(168, 168), (167, 167)]  # 0.75 * 224 (- 1 px for row 1)


def test_all_reasoning_with_action_chunks_generates_the_groups_freely(make_tiny, emma_dataset, monkeypatch):
    """A chunk needs `;` between groups, which the action-only decode cannot write."""
    policy, pre, _ = _policy(
        make_tiny,
        reasoning_refresh="every_n_steps",
        reuse_scope="all_reasoning",
        execute_action_chunk=True,
    )
    batch = _batch(pre, emma_dataset, [0])
    _, prompts = _target_rows(batch)
    fake = _scripted(monkeypatch, _chunk_rows(policy, prompts, [2]))
    for _ in range(4):
        _step(policy, batch)
    assert len(fake.calls) == 2 and len(fake.calls[1][0]) > len(prompts[0])  # refresh, then a reuse
    assert len(policy.last_reasoning[0].actions) == 2


def test_until_segment_end_refreshes_when_the_lookahead_is_reached(make_tiny, emma_dataset, monkeypatch):
    policy, pre, _ = _policy(make_tiny, reasoning_refresh="until_segment_end", reasoning_refresh_steps=4)
    policy.eval()
    batch = _batch(pre, emma_dataset, [0, 3])
    full, prompts = _target_rows(batch)
    fake = _scripted(monkeypatch, full)
    far, near = torch.full((2, 2), 0.75), torch.full((2, 2), 0.25 + 5 / 224)  # 5 px from [56, 56] each way
    for current in (far, far, near, far):
        batch[schema.GRIPPER_PX] = current
        _step(policy, batch)
    assert [_is_full(call, prompts) for call in fake.calls] == [True, False, True, False]
    assert policy._rows[0].lookahead_px == (56, 56)

    del batch[schema.GRIPPER_PX]  # no current pixel: the N-step rule (4) alone
    for _ in range(5):
        _step(policy, batch)
    assert [_is_full(call, prompts) for call in fake.calls[4:]] == [False, False, True, False, False]


def test_rows_refresh_independently(make_tiny, emma_dataset, monkeypatch):
    policy, pre, _ = _policy(make_tiny, reasoning_refresh="until_segment_end")
    policy.eval()
    batch = _batch(pre, emma_dataset, [0, 3])
    full, prompts = _target_rows(batch)
    fake = _scripted(monkeypatch, full)
    _step(policy, batch)
    batch[schema.GRIPPER_PX] = torch.tensor([[0.75, 0.75], [0.25, 0.25]])  # only row 1 has arrived
    _step(policy, batch)
    assert fake.calls[1] == [prompts[1]]  # row 1 regenerated in full...
    assert fake.calls[2][0][: len(prompts[0])] == prompts[0] and len(fake.calls[2][0]) > len(prompts[0])


def test_reset_clears_the_cache(make_tiny, emma_dataset, monkeypatch):
    policy, pre, _ = _policy(make_tiny, reasoning_refresh="every_n_steps")
    policy.eval()
    batch = _batch(pre, emma_dataset)
    full, prompts = _target_rows(batch)
    fake = _scripted(monkeypatch, full)
    _step(policy, batch)
    _step(policy, batch)
    policy.reset()
    assert policy.last_reasoning == [] and policy._rows == []
    _step(policy, batch)
    assert [_is_full(call, prompts) for call in fake.calls] == [True, False, True]


@pytest.mark.parametrize("mode", ALL_MODES)
@pytest.mark.parametrize("cot_format", ["emma_x", "ecot", "openvla"])
def test_random_weights_never_crash(make_tiny, emma_dataset, mode, cot_format):
    """Unparsable output: nothing is cached, every step falls back to the constrained action decode."""
    policy, pre, _ = make_tiny(
        cot_format=cot_format, reasoning_refresh=mode, reasoning_refresh_steps=2, execute_action_chunk=True
    )
    policy.eval()
    raw = raw_batch(emma_dataset, [0, 3])
    env_keys = ("observation.images.image_0", "observation.state", "task")  # no targets: ECoT has none
    batch = pre({**{k: raw[k] for k in env_keys}, schema.GRIPPER_PX: torch.full((2, 2), 0.5)})
    for _ in range(3):
        assert torch.isfinite(_step(policy, batch)).all()
    assert len(policy.last_reasoning) == 2


def test_a_reused_prefix_without_actions_falls_back(make_tiny, emma_dataset, monkeypatch):
    """Output with a MOVEMENT tag but no POLICIES block: the prefix is reused, actions are forced."""
    policy, pre, _ = _policy(make_tiny, reasoning_refresh="every_n_steps")
    policy.eval()
    batch = _batch(pre, emma_dataset, [0])
    _, prompts = _target_rows(batch)
    garbage = policy.tokenizer("REASONING: ?? \n\nMOVEMENT:\nwobble", add_special_tokens=False)["input_ids"]
    fake = _scripted(monkeypatch, [prompts[0] + garbage])
    _step(policy, batch)
    _step(policy, batch)
    assert len(fake.calls) == 2 and len(fake.calls[1][0]) > len(prompts[0])
    assert not policy.last_reasoning[0].actions


def _chunk_rows(policy: EmmaPolicy, prompts: list[list[int]], counts: list[int]) -> list[list[int]]:
    rows = []
    for prompt, count in zip(prompts, counts, strict=True):
        fields = CotFields(
            subtask="grasp the cup",
            reason="the cup is on the left",
            gripper_next=(100, 80),
            movement="move left",
            actions=[[10 * g + d for d in range(7)] for g in range(count)],
        )
        target = build_target(policy.tokenizer, fields, "emma_x", action_tokenizer=policy.action_tokenizer)
        rows.append(prompt + target.ids[:-1])
    return rows


def _group(policy: EmmaPolicy, g: int) -> torch.Tensor:
    ids = bins_to_ids([10 * g + d for d in range(7)], policy.action_tokenizer)
    return policy.action_tokenizer.decode(torch.tensor(ids))


def test_action_chunk_queue_executes_every_group_before_generating_again(
    make_tiny, emma_dataset, monkeypatch
):
    policy, pre, _ = _policy(make_tiny, execute_action_chunk=True)
    policy.eval()
    batch = _batch(pre, emma_dataset, [0, 3])
    _, prompts = _target_rows(batch)
    fake = _scripted(monkeypatch, _chunk_rows(policy, prompts, [3, 1]))
    with torch.inference_mode():
        chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (2, 3, 7)
    torch.testing.assert_close(chunk[1, 2], _group(policy, 0))  # padded by repeating the last group
    policy.reset()
    fake.calls.clear()
    for g in range(4):
        actions = _step(policy, batch)
        torch.testing.assert_close(actions[0], _group(policy, g % 3))
        torch.testing.assert_close(actions[1], _group(policy, 0))
    # Row 1 (one group) regenerates every step; row 0 only after its 3 groups ran out.
    assert fake.calls == [prompts, [prompts[1]], [prompts[1]], prompts]


def test_reasoning_prefix_cuts_before_the_low_level_tags(llama2_tokenizer_model):
    from lerobot_emma.policy.processor_emma import cached_tokenizer

    tokenizer = cached_tokenizer(str(llama2_tokenizer_model))
    actions = ActionTokenizer(vocab_size=tokenizer.vocab_size)

    def prefix_of(ids: list[int], cot_format: str, scope: str = "high_level") -> list[int]:
        return reasoning_prefix(ids, tokenizer, actions, cot_format, scope)

    ecot = (
        " pick. PLAN: go. SUBTASK REASONING: a. SUBTASK: b. MOVE REASONING: c. MOVE: d."
        " GRIPPER POSITION: [1, 2]"
    )
    ids = tokenizer(ecot, add_special_tokens=False)["input_ids"]
    prefix = prefix_of(ids, "ecot")
    assert tokenizer.decode(prefix).endswith("SUBTASK: b.") and ids[len(prefix) :][:1]
    assert tokenizer.decode(ids[len(prefix) :]).startswith("MOVE REASONING:")
    no_move = ecot.split(" MOVE REASONING")[0] + " GRIPPER POSITION: [1, 2]"
    ids = tokenizer(no_move, add_special_tokens=False)["input_ids"]
    assert tokenizer.decode(ids[len(prefix_of(ids, "ecot")) :]).startswith("GRIPPER")
    assert prefix_of(ids, "openvla") == []
    marked = ids + tokenizer(" ACTION:", add_special_tokens=False)["input_ids"]
    assert prefix_of(marked, "ecot", "all_reasoning") == []  # no action id yet: nothing to resume from
    action_ids = [actions.last_id - b for b in (1, 2, 3, 4, 5, 6, 7)]
    assert prefix_of(marked + action_ids, "ecot", "all_reasoning") == marked
    assert prefix_of(tokenizer("no tags", add_special_tokens=False)["input_ids"], "emma_x") == []


@pytest.mark.parametrize(
    ("overrides", "error"),
    [
        ({"reasoning_refresh": "every_segment"}, ValueError),
        ({"reasoning_refresh_steps": 0}, ValueError),
        ({"segment_end_threshold_px": -1.0}, ValueError),
        ({"reuse_scope": "movement"}, ValueError),
        ({"gripper_transform": "flip"}, ValueError),
    ],
)
def test_config_checks_the_reuse_fields(overrides, error):
    with pytest.raises(error):
        EmmaConfig(device="cpu", **overrides)
