"""The chunked LM-head cross-entropy equals the materialised-logits one: losses, statistics, gradients."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from lerobot_emma.model import head_loss
from lerobot_emma.model.head_loss import linear_cross_entropy

N, H, V = 11, 16, 50


@pytest.fixture(autouse=True)
def small_chunks(monkeypatch):
    """4 rows a chunk: 11 rows make two full chunks and a partial one."""
    monkeypatch.setattr(head_loss, "CHUNK_BYTES", 4 * V * 4)


def inputs(dtype=torch.float32, seed=0):
    generator = torch.Generator().manual_seed(seed)
    hidden = torch.randn(N, H, generator=generator).to(dtype)
    weight = (torch.randn(V, H, generator=generator) * 0.5).to(dtype)
    targets = torch.randint(0, V, (N,), generator=generator)
    # one well-fitted row: its target's probability is near 1, where p_t - 1 cancels
    weight[targets[0]] = (hidden[0] * 3).to(dtype)
    grad = torch.randn(N, generator=generator)  # any incoming gradient, signs mixed
    argmax_rows = torch.rand(N, generator=generator) < 0.5
    return hidden, weight, targets, grad, argmax_rows


def reference(hidden, weight, targets, argmax_rows):
    logits = (hidden @ weight.T).float()
    return (
        F.cross_entropy(logits, targets, reduction="none"),
        logits.gather(1, targets[:, None])[:, 0] == logits.amax(1),
        logits[argmax_rows].argmax(1),
    )


def grads(fn, hidden, weight, targets, grad, argmax_rows, *, train_weight=True):
    hidden = hidden.clone().requires_grad_()
    weight = weight.clone().requires_grad_(train_weight)
    loss, correct, predicted = fn(hidden, weight, targets, argmax_rows)
    leaves = [hidden, weight] if train_weight else [hidden]
    return loss.detach(), correct, predicted, torch.autograd.grad(loss, leaves, grad.to(loss.dtype))


def relative(a, b):
    return float((a.double() - b.double()).norm() / b.double().norm())


@pytest.mark.parametrize("train_weight", [True, False], ids=["trained head", "frozen head"])
def test_matches_the_materialised_logits(train_weight):
    args = inputs()
    loss, correct, predicted, got = grads(linear_cross_entropy, *args, train_weight=train_weight)
    ref_loss, ref_correct, ref_predicted, expected = grads(reference, *args, train_weight=train_weight)
    assert relative(loss, ref_loss) <= 1e-6
    assert loss[0] < 1e-3  # the well-fitted row is in the batch
    assert torch.equal(correct, ref_correct) and torch.equal(predicted, ref_predicted)
    assert len(got) == len(expected)
    for mine, theirs in zip(got, expected, strict=True):
        assert mine.dtype == theirs.dtype
        assert relative(mine, theirs) <= 1e-6


def test_against_float64():
    """Both float32 paths are within float32 rounding of the float64 result."""
    args = inputs()
    exact = grads(reference, *(a.double() if a.is_floating_point() else a for a in args[:2]), *args[2:])
    mine = grads(linear_cross_entropy, *args)
    assert relative(mine[0], exact[0]) <= 1e-6
    for got, expected in zip(mine[3], exact[3], strict=True):
        assert relative(got, expected) <= 1e-5


def test_bfloat16_head():
    """A half-precision head computes its logits in its dtype, as `head(h).float()` does; the losses are
    float32 and the gradients come back in the parameters' dtype."""
    args = inputs(torch.bfloat16)
    loss, correct, predicted, got = grads(linear_cross_entropy, *args)
    ref_loss, ref_correct, ref_predicted, expected = grads(reference, *args)
    assert loss.dtype == torch.float32
    assert relative(loss, ref_loss) <= 1e-6  # the same bf16 logits, then float32 arithmetic
    assert torch.equal(correct, ref_correct) and torch.equal(predicted, ref_predicted)
    for mine, theirs in zip(got, expected, strict=True):
        assert mine.dtype == torch.bfloat16
        assert relative(mine, theirs) <= 2e-2


def test_far_logits_and_a_second_backward():
    """Logits hundreds below the row's max (whose exp is 0 in float32, and slow) change nothing beyond
    rounding; a second backward through the graph, whose softmax the first consumed, is refused."""
    hidden, weight, targets, grad, argmax_rows = inputs()
    hidden = hidden * 40  # logits spread over hundreds
    ref_loss, _, _, expected = grads(reference, hidden, weight, targets, grad, argmax_rows)
    h, w = hidden.clone().requires_grad_(), weight.clone().requires_grad_()
    loss = linear_cross_entropy(h, w, targets, argmax_rows).loss
    first = torch.autograd.grad(loss, [h, w], grad, retain_graph=True)
    assert relative(loss.detach(), ref_loss) <= 1e-6
    for mine, theirs in zip(first, expected, strict=True):
        assert relative(mine, theirs) <= 1e-6
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        torch.autograd.grad(loss, [h, w], grad)


def test_no_rows():
    hidden, weight = torch.zeros(0, H, requires_grad=True), torch.randn(V, H, requires_grad=True)
    loss, correct, predicted = linear_cross_entropy(
        hidden, weight, torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.bool)
    )
    assert loss.shape == correct.shape == predicted.shape == (0,)
    loss.sum().backward()
    assert weight.grad is not None and not weight.grad.any()


@pytest.mark.parametrize(
    ("targets", "rows", "message"),
    [
        (torch.full((N,), -100), torch.zeros(N, dtype=torch.bool), "supervised rows only"),
        (torch.full((N,), V), torch.zeros(N, dtype=torch.bool), "supervised rows only"),
        (torch.zeros(N - 1, dtype=torch.long), torch.zeros(N - 1, dtype=torch.bool), "targets \\[N\\]"),
        (torch.zeros(N, dtype=torch.long), torch.zeros(N + 1, dtype=torch.bool), "argmax_rows \\[N\\]"),
    ],
)
def test_bad_inputs_are_refused(targets, rows, message):
    hidden, weight, *_ = inputs()
    with pytest.raises(ValueError, match=message):
        linear_cross_entropy(hidden, weight, targets, rows)
