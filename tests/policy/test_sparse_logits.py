"""The chunked loss at the supervised positions equals the full-logits loss: values, stats, gradients."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy
from policy_fixtures import raw_batch, tiny_config, training_dataset

from lerobot_emma.model.modeling import IGNORE_INDEX
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.processor_emma import (
    ACTION_MASK,
    ATTENTION_MASK,
    INPUT_IDS,
    LABELS,
    PIXEL_VALUES,
    make_emma_pre_post_processors,
)

TOLERANCE = 1e-6
VARIANTS = {
    "emma_x": {},
    "openvla": {"cot_format": "openvla"},
    "chunked": {"chunk_size": 3},
    "ablations": {"without_motion_plan": True, "without_grounded_reasoning": True},
    "lora": {"lora_rank": 4, "lora_targets": "all_linear"},
    "focal": {"focal_gamma": 2.0},
}


def full_logits_loss(policy, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
    """The former training path: logits at every position, then the loss on the targets (reference)."""
    out = policy.model(
        input_ids=batch[INPUT_IDS], pixel_values=batch[PIXEL_VALUES], attention_mask=batch[ATTENTION_MASK]
    )
    logits = out.logits[:, policy.model.num_patches : -1].float()
    targets, is_action = batch[LABELS][:, 1:], batch[ACTION_MASK][:, 1:]
    token_loss = F.cross_entropy(logits.transpose(1, 2), targets, ignore_index=IGNORE_INDEX, reduction="none")
    trained = targets != IGNORE_INDEX
    weight = (1 - torch.exp(-token_loss.detach())) ** policy.config.focal_gamma  # 1 without focal_gamma
    loss = ((token_loss * weight * trained).sum(1) / trained.sum(1)).mean()
    token_loss, logits = token_loss.detach(), logits.detach()
    predicted = logits.argmax(-1)
    decode = policy.action_tokenizer.decode
    l1 = (decode(predicted[is_action], strict=False) - decode(targets[is_action], strict=False)).abs()
    cot = trained & ~is_action
    correct = (predicted == targets).float()
    stats = {
        "action_loss": float(token_loss[is_action].mean()),
        "cot_loss": float(token_loss[cot].mean()) if cot.any() else float("nan"),
        "action_l1": float(l1.mean()),
        "action_accuracy": float(correct[is_action].mean()),
        "cot_accuracy": float(correct[cot].mean()) if cot.any() else float("nan"),
        "n_target_tokens": float(trained.sum()),
    }
    return loss, stats


def relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp(min=1e-30))


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_sparse_logits_match_the_full_logits_path(variant, emma_dataset_root: Path, llama2_tokenizer_model):
    config = tiny_config(llama2_tokenizer_model, **VARIANTS[variant])
    dataset = training_dataset(config, emma_dataset_root)
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=dataset.meta)
    # train a few steps first so the predictions are not all one id (accuracy and L1 then say something)
    pre, _ = make_emma_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    batch = pre(raw_batch(dataset, [0, 5, 9, 30]))
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    for _ in range(3):
        optimizer.zero_grad()
        policy.forward(batch)[0].backward()
        optimizer.step()
    params = [p for p in policy.parameters() if p.requires_grad]

    loss, stats = policy.forward(batch)
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    reference_loss, reference_stats = full_logits_loss(policy, batch)
    reference_grads = torch.autograd.grad(reference_loss, params, allow_unused=True)

    assert relative(loss.detach(), reference_loss.detach()) <= TOLERANCE
    if config.focal_gamma:  # every weight is below 1 (here within 1e-3 of it: nothing is fitted yet)
        token_loss, _ = policy.forward(batch, reduction="token")
        trained = batch[LABELS][:, 1:] != IGNORE_INDEX
        assert loss < (token_loss.sum(1) / trained.sum(1)).mean()
    assert stats.keys() == reference_stats.keys()
    for name, value in reference_stats.items():
        assert stats[name] == pytest.approx(value, rel=TOLERANCE, abs=1e-9, nan_ok=True), name
    compared = 0
    for grad, reference in zip(grads, reference_grads, strict=True):
        assert (grad is None) == (reference is None)
        if reference is not None and reference.abs().sum() > 0:
            assert relative(grad, reference) <= TOLERANCE
            compared += 1
    assert compared > 0


def test_per_sample_and_per_token_losses_match(emma_dataset: LeRobotDataset, llama2_tokenizer_model):
    config = tiny_config(llama2_tokenizer_model)
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=emma_dataset.meta)
    pre, _ = make_emma_pre_post_processors(config, dataset_stats=emma_dataset.meta.stats)
    batch = pre(raw_batch(emma_dataset, [0, 1, 2]))
    per_sample, _ = policy.forward(batch, reduction="none")
    out = policy.model(
        input_ids=batch[INPUT_IDS], pixel_values=batch[PIXEL_VALUES], attention_mask=batch[ATTENTION_MASK]
    )
    logits = out.logits[:, policy.model.num_patches : -1].float()
    targets = batch[LABELS][:, 1:]
    token_loss = F.cross_entropy(logits.transpose(1, 2), targets, ignore_index=IGNORE_INDEX, reduction="none")
    trained = targets != IGNORE_INDEX
    expected = (token_loss * trained).sum(1) / trained.sum(1)
    torch.testing.assert_close(per_sample, expected, rtol=TOLERANCE, atol=0)
    per_token, _ = policy.forward(batch, reduction="token")  # [B, L - 1], aligned with labels[:, 1:]
    torch.testing.assert_close(per_token, token_loss * trained, rtol=TOLERANCE, atol=1e-7)
    assert bool((per_token[~trained] == 0).all()) and bool((per_token[trained] > 0).all())
    with pytest.raises(ValueError, match="reduction must be one of"):
        policy.forward(batch, reduction="sum")


def test_an_adapted_lm_head_is_refused(emma_dataset: LeRobotDataset, llama2_tokenizer_model):
    """The chunked loss reads the head's weight itself: a head that is not a bias-free nn.Linear (an
    adapter on it, say) would be silently bypassed, so the forward says so instead."""
    config = tiny_config(llama2_tokenizer_model)
    policy = make_policy(config, ds_meta=emma_dataset.meta)
    pre, _ = make_emma_pre_post_processors(config, dataset_stats=emma_dataset.meta.stats)
    head = policy.model.language_model.lm_head
    policy.model.language_model.lm_head = torch.nn.Sequential(head)
    with pytest.raises(TypeError, match=r"bias-free nn\.Linear, got Sequential"):
        policy.forward(pre(raw_batch(emma_dataset, [0])))


@pytest.mark.parametrize("gamma", [-1.0, float("nan")])
def test_bad_focal_gamma_is_refused(gamma):
    with pytest.raises(ValueError, match="focal_gamma must be >= 0"):
        EmmaConfig(device="cpu", focal_gamma=gamma)
