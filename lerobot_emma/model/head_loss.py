"""The LM head's token cross-entropy in one pass over the [N, V] logits, keeping only their softmax.

Training evaluates the head (hidden x 32064 ids) at every supervised position: ~1,000 per Emma-X batch.
As plain autograd ops (`F.cross_entropy(h @ W.T)`) that is a chain of freshly allocated [N, V] tensors:
logits, log-softmax, the zero-filled gradient of the picked entries, the log-softmax's gradient, each
passed over several times; on CPU the log-softmax and its backward alone cost about as much as the head's
matmuls. Here the forward pass walks the rows in chunks of about `CHUNK_BYTES` (each chunk's passes stay
in cache): a chunk's float32 logits, the statistics, then the softmax in place. The softmax chunks are all
the backward pass keeps and needs: the one-hot is subtracted in place and two matmuls give the gradients,
with the incoming gradient's row scaling applied on the [N, H] side:

    loss_i = logsumexp(z_i) - z_i[t_i]  with z_i = W h_i;   d loss_i / d z_i = softmax(z_i) - onehot(t_i)
    dh_i = g_i (softmax(z_i) - onehot(t_i)) @ W,   dW = (softmax(Z) - onehot(T))^T (g h)

Equal to `F.cross_entropy(h @ W.T, t, reduction="none")` and its gradients up to float rounding
(tests/model/test_head_loss.py, tests/policy/test_sparse_logits.py).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

# Bytes of one chunk of float32 logits: small enough that its passes (max, exp, sum, scaling) stay in a
# CPU's last-level cache. 16 MiB is 130 rows at Llama-2's 32,064 ids.
CHUNK_BYTES = 16 * 2**20
# Floor of the exponents: below about -87.3, float32 exp's results are subnormal or zero and the CPU's exp
# runs several times slower. exp(-87) = 1.6e-38 stands in for those: far below the rounding of any sum
# or gradient it enters (each row's softmax sums to 1).
EXP_FLOOR = -87.0


class HeadLoss(NamedTuple):
    """Per-token results for the N rows: `loss` [N] (differentiable), `correct` [N] (the target has the
    highest logit: greedy decoding's pick but for exact ties), `predicted` [M] (argmax ids of the rows asked
    for, in order)."""

    loss: Tensor
    correct: Tensor
    predicted: Tensor


def linear_cross_entropy(hidden: Tensor, weight: Tensor, targets: Tensor, argmax_rows: Tensor) -> HeadLoss:
    """Token losses of the bias-free head `hidden [N, H] @ weight [V, H].T` against `targets [N]`, and the
    statistics training logs; `argmax_rows` [N] bool marks the rows whose argmax is wanted (few: an argmax
    is several times dearer than a max on CPU)."""
    if hidden.dim() != 2 or targets.shape != hidden.shape[:1] or argmax_rows.shape != targets.shape:
        raise ValueError(
            f"expected hidden [N, H], targets [N] and argmax_rows [N], got {tuple(hidden.shape)}, "
            f"{tuple(targets.shape)} and {tuple(argmax_rows.shape)}"
        )
    if bool(((targets < 0) | (targets >= weight.shape[0])).any()):
        raise ValueError(f"targets must be ids in [0, {weight.shape[0]}): pass the supervised rows only")
    return HeadLoss(*_LinearCrossEntropy.apply(hidden, weight, targets, argmax_rows))


def _chunk_rows(vocab_size: int) -> int:
    return max(1, CHUNK_BYTES // (4 * vocab_size))


class _LinearCrossEntropy(torch.autograd.Function):
    @staticmethod
    def forward(ctx, hidden, weight, targets, argmax_rows):
        n, rows = hidden.shape[0], _chunk_rows(weight.shape[0])
        loss = hidden.new_empty(n, dtype=torch.float32)
        correct = torch.empty(n, dtype=torch.bool, device=hidden.device)
        predicted, chunks = [targets[:0]], []
        for start in range(0, n, rows):
            stop = min(start + rows, n)
            # a half-precision head computes the logits in its dtype, as `head(h).float()` does
            z = (hidden[start:stop] @ weight.T).float()  # [n, V]
            target, top = z.gather(1, targets[start:stop, None])[:, 0], z.amax(1)
            correct[start:stop] = target == top
            predicted.append(z[argmax_rows[start:stop]].argmax(1))
            # the softmax in place: z - top <= 0, so exp cannot overflow
            total = z.sub_(top[:, None]).clamp_(min=EXP_FLOOR).exp_().sum(1)
            chunks.append(z.div_(total[:, None]))
            loss[start:stop] = top + total.log() - target
        ctx.save_for_backward(hidden, weight, targets, *chunks)
        predicted = torch.cat(predicted)
        ctx.mark_non_differentiable(correct, predicted)
        return loss, correct, predicted

    @staticmethod
    def backward(ctx, grad_loss, _correct, _predicted):
        hidden, weight, targets, *chunks = ctx.saved_tensors
        need_hidden, need_weight = ctx.needs_input_grad[:2]
        grad_hidden = torch.empty_like(hidden) if need_hidden else None
        grad_weight = torch.zeros_like(weight, dtype=torch.float32) if need_weight else None
        if need_weight:
            scaled = hidden.float() * grad_loss[:, None]  # g h [N, H], float32 as the softmax
        start = 0
        for softmax in chunks:
            stop = start + len(softmax)
            # d loss / d z = softmax - onehot, the one-hot subtracted before the matmuls (subtracting W[t]
            # after them cancels where p_t is near 1) and in place: a second backward through the graph
            # fails with autograd's in-place error
            at_targets = (torch.arange(stop - start, device=softmax.device), targets[start:stop])
            softmax[at_targets] -= 1
            if need_hidden:  # in the head's dtype (`.to` is a no-op for a float32 head)
                grad_hidden[start:stop] = softmax.to(weight.dtype) @ weight
            if need_weight:  # float32, accumulated over the chunks
                grad_weight.addmm_(softmax.T, scaled[start:stop])
            start = stop
        if need_hidden:  # the row scaling g, on [N, H]
            grad_hidden *= grad_loss[:, None].to(hidden.dtype)
        return grad_hidden, grad_weight.to(weight.dtype) if need_weight else None, None, None
