"""`action_input_noise_bins`: in training, a share of the action ids fed to the model move by 1..k bins,
nothing else changes; at eval, and when off, the forward is the clean one."""

from __future__ import annotations

import pytest
import torch
from policy_fixtures import raw_batch

from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.processor_emma import ACTION_MASK, INPUT_IDS

BINS = 3


def test_only_action_inputs_move_by_at_most_k_bins(make_tiny, emma_dataset):
    policy, pre, _ = make_tiny(action_input_noise_bins=BINS, action_input_noise_prob=0.5)
    batch = pre(raw_batch(emma_dataset, list(range(8))))
    clean, mask = batch[INPUT_IDS], batch[ACTION_MASK]
    torch.manual_seed(0)
    noisy = policy._noisy_action_inputs(clean, mask)
    moved = noisy != clean
    assert not moved[~mask].any()  # prompt, reasoning and pads untouched
    shift = (noisy - clean)[moved].abs()
    assert shift.min() >= 1 and shift.max() <= BINS
    tokenizer = policy.action_tokenizer
    assert ((noisy[mask] >= tokenizer.first_id) & (noisy[mask] <= tokenizer.last_id)).all()
    # about half of the ids inside the range move (an end bin pushed outwards stays where it is)
    inside = mask & (clean > tokenizer.first_id + BINS) & (clean < tokenizer.last_id - BINS)
    assert 0.25 < moved[inside].float().mean() < 0.75


def test_noise_changes_the_training_loss_but_not_the_eval_forward(make_tiny, emma_dataset):
    policy, pre, _ = make_tiny(action_input_noise_bins=BINS, action_input_noise_prob=1.0)
    batch = pre(raw_batch(emma_dataset, [0, 1]))
    policy.eval()
    clean_eval, _ = policy.forward(batch)
    policy.config.action_input_noise_bins = 0
    clean_off, _ = policy.forward(batch)
    policy.train()
    clean_train, _ = policy.forward(batch)
    policy.config.action_input_noise_bins = BINS
    torch.manual_seed(0)
    noisy_train, _ = policy.forward(batch)
    assert torch.equal(clean_eval, clean_off) and torch.equal(clean_off, clean_train)
    assert not torch.equal(noisy_train, clean_train)


@pytest.mark.parametrize("fields", [{"action_input_noise_bins": -1}, {"action_input_noise_prob": 1.5}])
def test_bad_noise_settings_are_refused(fields):
    with pytest.raises(ValueError, match="action_input_noise"):
        EmmaConfig(device="cpu", **fields)
