"""`--policy.gradient_checkpointing`: the same loss and gradients, fewer activations kept for backward."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from lerobot.policies.factory import make_policy
from policy_fixtures import raw_batch, tiny_config, training_dataset

from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors

TOLERANCE = 1e-6


def loss_gradients_and_saved_bytes(config, dataset) -> tuple[float, list[torch.Tensor], int]:
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=dataset.meta).train()
    pre, _ = make_emma_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    batch = pre(raw_batch(dataset, [0, 5, 9, 30]))
    saved = 0

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        nonlocal saved
        saved += tensor.numel() * tensor.element_size()
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        loss, _ = policy.forward(batch)
    loss.backward()
    return float(loss), [p.grad.clone() for p in policy.parameters() if p.requires_grad], saved


@pytest.mark.parametrize(
    "overrides", [{}, {"lora_rank": 4, "lora_targets": "all_linear"}], ids=["full", "lora"]
)
def test_checkpointing_keeps_loss_and_gradients_and_saves_activations(
    overrides, emma_dataset_root: Path, llama2_tokenizer_model
):
    plain = tiny_config(llama2_tokenizer_model, **overrides)
    dataset = training_dataset(plain, emma_dataset_root)
    loss, grads, saved = loss_gradients_and_saved_bytes(plain, dataset)
    recomputed = tiny_config(llama2_tokenizer_model, gradient_checkpointing=True, **overrides)
    loss_c, grads_c, saved_c = loss_gradients_and_saved_bytes(recomputed, dataset)
    assert loss_c == pytest.approx(loss, rel=TOLERANCE)
    for g, g_c in zip(grads, grads_c, strict=True):
        assert float((g_c - g).norm() / g.norm().clamp(min=1e-30)) <= TOLERANCE
    # only the blocks' inputs are kept (measured: 77 % of the bytes; the rest is mostly the LM head and loss)
    assert saved_c < 0.85 * saved
