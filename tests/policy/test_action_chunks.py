"""`chunk_size`: Emma-X training targets whose POLICIES block holds the next actions, trained and executed."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from lerobot.policies.factory import make_policy
from policy_fixtures import raw_batch, tiny_config, training_dataset
from test_lerobot_train import LOSS, lerobot_train

from lerobot_emma.model.head_loss import HeadLoss
from lerobot_emma.model.modeling import IGNORE_INDEX
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.processor_emma import ACTION_MASK, LABELS, make_emma_pre_post_processors
from lerobot_emma.reasoning.parse import parse_generated

CHUNK = 3


@pytest.fixture(scope="module")
def chunked(emma_dataset_root: Path, llama2_tokenizer_model: Path):
    """(config, dataset loading CHUNK actions per frame as lerobot-train does, policy, preprocessor)."""
    config = tiny_config(llama2_tokenizer_model, chunk_size=CHUNK)
    dataset = training_dataset(config, emma_dataset_root)
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=dataset.meta)
    pre, _ = make_emma_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    return config, dataset, policy, pre


def test_config_asks_lerobot_for_the_next_actions():
    assert EmmaConfig(device="cpu").action_delta_indices is None
    assert EmmaConfig(device="cpu", chunk_size=4).action_delta_indices == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="chunk_size"):
        EmmaConfig(device="cpu", chunk_size=0)
    with pytest.raises(ValueError, match="emma_x"):
        EmmaConfig(device="cpu", chunk_size=2, cot_format="openvla")


def test_targets_hold_one_group_per_real_next_action(chunked):
    _, dataset, policy, pre = chunked
    last = dataset.meta.episodes["dataset_to_index"][0] - 1  # the first episode's last frame
    indices = [0, last - 1, last]
    raw = raw_batch(dataset, indices)
    assert raw["action"].shape == (3, CHUNK, 7)
    batch = pre(raw)
    groups = batch[ACTION_MASK].sum(1) // 7
    assert groups.tolist() == [CHUNK, 2, 1]  # frames near the end have fewer next actions
    tokenizer, actions = policy.tokenizer, policy.action_tokenizer
    for row, labels in enumerate(batch[LABELS]):
        parsed = parse_generated(labels[labels != IGNORE_INDEX].tolist(), tokenizer, actions, "emma_x")
        # (a frame with an unknown look-ahead pixel is trained without its NEXT GRIPPER block)
        assert all(p == "NEXT GRIPPER missing" for p in parsed.problems), parsed.problems
        expected = actions.decode(actions.encode(batch["action"][row, : groups[row]].clamp(-1, 1)))
        got = torch.stack(
            [actions.decode(torch.tensor([actions.last_id - b for b in g])) for g in parsed.actions]
        )
        torch.testing.assert_close(got, expected)


def test_forward_trains_on_chunked_targets_and_logs_the_action_l1(chunked):
    _, dataset, policy, pre = chunked
    batch = pre(raw_batch(dataset, [0, 5]))
    policy.train()
    loss, stats = policy.forward(batch)
    assert math.isfinite(loss.item()) and 0 <= stats["action_l1"] <= 2
    loss.backward()


def test_action_l1_is_zero_for_perfect_predictions(chunked):
    """A prediction equal to the labels: L1 0 and accuracy 1; any other prediction: L1 > 0."""
    _, dataset, policy, pre = chunked
    batch = pre(raw_batch(dataset, [0, 5]))
    targets, is_action = batch[LABELS][:, 1:], batch[ACTION_MASK][:, 1:]
    trained = targets != IGNORE_INDEX
    targets, is_action = targets[trained], is_action[trained]  # the N supervised tokens
    in_prompt = torch.zeros_like(is_action)
    stats = policy._split_stats(scores_of(targets, targets, is_action), targets, is_action, in_prompt)
    assert stats["action_l1"] == 0 and stats["action_accuracy"] == 1
    shifted = torch.where(is_action, (targets + 40).clamp(max=policy.action_tokenizer.last_id), targets)
    stats = policy._split_stats(scores_of(shifted, targets, is_action), targets, is_action, in_prompt)
    assert stats["action_l1"] > 0.1 and stats["action_accuracy"] < 1


def scores_of(predicted: torch.Tensor, targets: torch.Tensor, is_action: torch.Tensor) -> HeadLoss:
    """What the head's loss reports for a model that predicts the ids `predicted` (zero losses)."""
    return HeadLoss(torch.zeros(targets.shape), predicted == targets, predicted[is_action])


def test_lerobot_train_with_chunk_size(emma_dataset_root: Path, shared_dir: Path, tmp_path: Path):
    output = tmp_path / "train"
    flags = [f"--policy.chunk_size={CHUNK}", "--steps=2", "--batch_size=2", "--log_freq=1", "--save_freq=2"]
    log = lerobot_train(emma_dataset_root, shared_dir, output, *flags)
    assert [int(step) for step, _ in LOSS.findall(log)] == [1, 2], log[-3000:]
