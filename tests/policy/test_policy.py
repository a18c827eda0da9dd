"""`EmmaPolicy` with the tiny random backbone: training loss, robust inference, save/load round trip."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from lerobot.policies.factory import get_policy_class
from lerobot.processor import PolicyProcessorPipeline
from policy_fixtures import raw_batch

from lerobot_emma import schema
from lerobot_emma.model.generation import GenerationOutput
from lerobot_emma.policy import refresh
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.processor_emma import ATTENTION_MASK, INPUT_IDS, PROMPT_LENGTH
from lerobot_emma.reasoning.cot import ParsedReasoning

INDICES = [0, 3, 7, 12]


def test_policy_class_resolves():
    assert get_policy_class("emma") is EmmaPolicy


def test_forward_gives_split_losses_and_training_reduces_them(make_tiny, emma_dataset):
    policy, pre, _ = make_tiny()
    batch = pre(raw_batch(emma_dataset, INDICES))
    policy.train()
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=policy.config.optimizer_lr)
    losses = []
    for _ in range(6):
        loss, stats = policy.forward(batch)
        assert math.isfinite(loss.item())
        assert {"cot_loss", "action_loss", "action_accuracy"} <= set(stats)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert all(b < a for a, b in itertools.pairwise(losses)) and losses[-1] < losses[0] - 0.3, losses
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (len(INDICES),)


def _check_actions(policy: EmmaPolicy, actions: torch.Tensor, batch_size: int) -> None:
    assert actions.shape == (batch_size, 7) and actions.dtype == torch.float32
    assert actions.abs().max() <= 1.0
    assert len(policy.last_reasoning) == batch_size
    assert all(isinstance(r, ParsedReasoning) for r in policy.last_reasoning)


@pytest.mark.parametrize("cot_format", ["emma_x", "openvla"])
def test_select_action_with_random_weights_falls_back_to_constrained_actions(
    make_tiny, emma_dataset, cot_format
):
    policy, pre, post = make_tiny(cot_format=cot_format)
    policy.eval()
    batch = pre(raw_batch(emma_dataset, INDICES))
    with torch.inference_mode():
        actions = policy.select_action(batch)
    _check_actions(policy, actions, len(INDICES))
    if cot_format == "emma_x":  # random weights write no POLICIES: block
        assert not any(r.complete for r in policy.last_reasoning)
    assert post(actions).shape == (len(INDICES), 7)


def test_select_action_at_eval_has_no_action_or_emma_columns(make_tiny, emma_dataset):
    """An env observation: image, state and task only (no targets), one env."""
    policy, pre, post = make_tiny()
    policy.eval()
    raw = raw_batch(emma_dataset, [5])
    observation = {k: raw[k] for k in ("observation.images.image_0", "observation.state")}
    with torch.inference_mode():
        actions = post(policy.select_action(pre({**observation, "task": raw["task"]})))
    assert actions.shape == (1, 7) and torch.isfinite(actions).all()


def test_gripper_transform_changes_only_the_gripper_after_postprocessing(make_tiny, emma_dataset):
    """`bridge_to_libero`: the postprocessed gripper g becomes clip(1 - 2g); the arm dims stay."""
    policy, pre, post = make_tiny(cot_format="openvla")
    policy.eval()
    batch = pre(raw_batch(emma_dataset, INDICES))
    with torch.inference_mode():
        bridge = post(policy.select_action(batch))
        policy.config.gripper_transform = "bridge_to_libero"
        libero = post(policy.select_action(batch))
    torch.testing.assert_close(libero[:, :6], bridge[:, :6])
    torch.testing.assert_close(libero[:, 6], (1 - 2 * bridge[:, 6]).clamp(-1, 1))


def test_save_and_reload_give_identical_actions(make_tiny, emma_dataset, tmp_path):
    policy, pre, post = make_tiny()
    policy.eval()
    raw = raw_batch(emma_dataset, INDICES)
    with torch.inference_mode():
        expected = post(policy.select_action(pre(dict(raw))))
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)

    loaded = EmmaPolicy.from_pretrained(tmp_path)
    loaded_pre = PolicyProcessorPipeline.from_pretrained(tmp_path, "policy_preprocessor.json")
    loaded_post = PolicyProcessorPipeline.from_pretrained(
        tmp_path, "policy_postprocessor.json", to_transition=post.to_transition, to_output=post.to_output
    )
    with torch.inference_mode():
        actions = loaded_post(loaded.select_action(loaded_pre(dict(raw))))
    torch.testing.assert_close(actions, expected)
    assert [r.problems for r in loaded.last_reasoning] == [r.problems for r in policy.last_reasoning]
    stats = loaded_pre.state_dict()
    assert any("normalizer_processor" in k for k in stats)


def test_a_well_formed_generation_is_parsed_and_its_actions_executed(make_tiny, emma_dataset, monkeypatch):
    """Feed the training target back as the 'generated' ids: the policy must return the frame's action."""
    policy, pre, post = make_tiny()
    policy.eval()
    raw = raw_batch(emma_dataset, INDICES)
    raw[schema.GRIPPER_PX] = torch.full((len(INDICES), 2), 0.5)
    raw[schema.LOOKAHEAD_GRIPPER_PX] = torch.full((len(INDICES), 2), 0.25)
    batch = pre(dict(raw))
    targets = [
        row[n:length][:-1]  # without EOS: greedy_generate reports it as `finished`
        for row, n, length in zip(
            batch[INPUT_IDS],
            batch[PROMPT_LENGTH].tolist(),
            batch[ATTENTION_MASK].sum(1).tolist(),
            strict=True,
        )
    ]
    fake = GenerationOutput(targets, torch.ones(len(INDICES), dtype=torch.bool))
    monkeypatch.setattr(refresh, "greedy_generate", lambda *args, **kwargs: fake)
    with torch.inference_mode():
        normalised = policy.select_action(batch)
    assert all(r.complete for r in policy.last_reasoning), [r.problems for r in policy.last_reasoning]
    assert [r.subtask for r in policy.last_reasoning] == raw[schema.SUBTASK]
    assert policy.last_reasoning[0].gripper_next == (56, 56)
    bin_width = 2 / 255
    assert (normalised - batch["action"]).abs().max() <= bin_width
    actions = post(normalised)
    torch.testing.assert_close(actions[:, 6], raw["action"][:, 6], atol=bin_width, rtol=0)


def test_the_scheduler_preset_is_constant_by_default_and_cosine_on_request():
    from lerobot.optim import CosineDecayWithWarmupSchedulerConfig

    from lerobot_emma.policy.configuration_emma import EmmaConfig

    assert EmmaConfig(device="cpu").get_scheduler_preset() is None  # OpenVLA's constant rate
    preset = EmmaConfig(device="cpu", optimizer_lr=1e-3, scheduler_decay_steps=500, scheduler_warmup_steps=50)
    scheduler = preset.get_scheduler_preset()
    assert isinstance(scheduler, CosineDecayWithWarmupSchedulerConfig)
    assert (scheduler.peak_lr, scheduler.num_decay_steps, scheduler.num_warmup_steps) == (1e-3, 500, 50)
    with pytest.raises(ValueError, match="scheduler_warmup_steps"):
        EmmaConfig(device="cpu", scheduler_decay_steps=10, scheduler_warmup_steps=20)
