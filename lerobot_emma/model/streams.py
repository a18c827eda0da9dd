"""Continuous batching for `OpenVLAModel`: greedy generations that live across calls, each with its own KV
cache, advanced together in shared forward passes.

A `Stream` is one row's generation: its keys and values (no pads), the logits of its next token, the ids
so far and its own limits (a budget, an optional restriction to some ids, EOS). `open_streams` runs one
batched, left-padded prefill and opens streams at any cut of each row's prompt: with causal attention the
keys and values of the first n ids are the prefill's own, so a stream on a shorter prefix of a row costs no
extra prefill. `advance` then emits tokens for any set of streams, old and new, in the same forward passes:
the caches are left-padded to one length for the passes and taken apart again after, so a stream can wait
any number of calls between two tokens.

Why not `greedy_generate`: its rows are born and finish together. The policy's background reasoning
(`refresh.Background`) is a generation that spans many control steps and rides on each step's action
decoding, which `greedy_generate` cannot express.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from transformers import DynamicCache

from lerobot_emma.model.generation import Prompt, left_pad, logit_bias, prefill
from lerobot_emma.model.modeling import OpenVLAModel


@dataclass(eq=False)
class Stream:
    """One greedy generation kept across calls (see the module docstring); compared by identity."""

    layers: list[tuple[torch.Tensor, torch.Tensor]]  # per decoder layer: keys, values [1, heads, T, dim]
    next_logits: torch.Tensor  # [V] float32: the logits of the next token
    budget: int  # the most ids it emits
    bias: torch.Tensor | None = None  # [V]: 0 for allowed ids, -inf for the rest; None = any id
    eos_token_id: int | None = None  # stop there (not put in `ids`); None = never
    ids: list[int] = field(default_factory=list)
    ended: bool = False  # it emitted EOS

    @property
    def length(self) -> int:
        """Tokens in the cache, which is also the next token's position (a stream holds no pads)."""
        return self.layers[0][0].shape[-2]

    @property
    def done(self) -> bool:
        return self.ended or len(self.ids) >= self.budget

    def pick(self) -> int:
        """The greedy next id (within `bias`); records it, or ends the stream at EOS."""
        logits = self.next_logits if self.bias is None else self.next_logits + self.bias
        token = int(logits.argmax())
        if token == self.eos_token_id:
            self.ended = True
        else:
            self.ids.append(token)
        return token


@dataclass(frozen=True)
class Cut:
    """A stream to open at the first `length` ids of a row's prompt (BOS included, the image after it)."""

    length: int
    budget: int
    bias: torch.Tensor | None = None
    eos_token_id: int | None = None


def allowed_ids_bias(model: OpenVLAModel, token_ids: Sequence[int] | torch.Tensor) -> torch.Tensor:
    """A `Cut.bias` that restricts a stream to `token_ids` (e.g. the 256 action ids)."""
    return logit_bias(token_ids, model.language_model.get_output_embeddings().out_features, model.device)


@torch.inference_mode()
def open_streams(
    model: OpenVLAModel, pixel_values: torch.Tensor, prompts: Sequence[Prompt], cuts: Sequence[Sequence[Cut]]
) -> list[list[Stream]]:
    """One batched prefill of B prompts (one image each); per row, a stream at each of its `cuts`."""
    if not len(prompts) == len(cuts) == pixel_values.shape[0]:
        raise ValueError(f"{len(prompts)} prompts, {len(cuts)} cut lists and {pixel_values.shape[0]} images")
    lengths = [len(torch.as_tensor(p).reshape(-1)) for p in prompts]
    for length, row in zip(lengths, cuts, strict=True):
        if any(not 1 <= cut.length <= length for cut in row):
            raise ValueError(f"a cut must keep 1..{length} ids of its prompt, got {[c.length for c in row]}")
    device = model.device
    input_ids, attention_mask = (t.to(device) for t in left_pad(prompts, model.pad_token_id))
    patches, pads = model.num_patches, [input_ids.shape[1] - n for n in lengths]
    if input_ids.shape[1] + patches > model.config.llm_max_length:
        raise ValueError(f"prompt + image exceeds llm_max_length {model.config.llm_max_length}")
    # Layout [pads, BOS, patches, ids 1..n-1]: id j >= 1 of row b sits at column pads_b + P + j.
    ends = [[pad + patches + cut.length - 1 for cut in row] for pad, row in zip(pads, cuts, strict=True)]
    columns = sorted({column for row in ends for column in row})
    _, cache, out = prefill(
        model, input_ids, pixel_values, attention_mask, torch.tensor(columns, device=device)
    )
    logits = out.logits.float()  # [B, len(columns), V]
    streams = []
    for b, (pad, row, row_ends) in enumerate(zip(pads, cuts, ends, strict=True)):
        streams.append(
            [
                Stream(
                    [
                        (layer.keys[b : b + 1, :, pad : end + 1], layer.values[b : b + 1, :, pad : end + 1])
                        for layer in cache.layers
                    ],
                    logits[b, columns.index(end)],
                    cut.budget,
                    cut.bias,
                    cut.eos_token_id,
                )
                for cut, end in zip(row, row_ends, strict=True)
            ]
        )
    return streams


@torch.inference_mode()
def advance(model: OpenVLAModel, streams: Sequence[Stream], tokens: int | Sequence[int]) -> int:
    """Emit up to `tokens` ids (one count for all, or one per stream) for every stream not done, all
    streams in shared forward passes.

    Each emitted id is fed back (its logits ready for the next call) unless the stream is then done.
    Returns the number of forward passes run.
    """
    counts = [tokens] * len(streams) if isinstance(tokens, int) else list(tokens)
    if len(counts) != len(streams):
        raise ValueError(f"{len(counts)} token counts for {len(streams)} streams")
    quota = dict(zip(streams, counts, strict=True))
    batch: _Batch | None = None
    passes = 0
    while True:
        fed = []
        for stream in streams:
            if not stream.done and quota[stream] > 0:
                token = stream.pick()
                quota[stream] -= 1
                if not stream.done:
                    fed.append((stream, token))
        if not fed:
            break
        members = [stream for stream, _ in fed]
        if batch is None or batch.members != members:
            if batch is not None:
                batch.split()
            batch = _Batch(members, model.device)
        batch.step(model, [token for _, token in fed])
        passes += 1
    if batch is not None:
        batch.split()
    return passes


class _Batch:
    """Streams merged for a run of passes: their caches left-padded to one length, then split again."""

    def __init__(self, members: list[Stream], device: torch.device) -> None:
        self.members = members
        length = max(s.length for s in members)
        self.pads = [length - s.length for s in members]
        layers = []
        for i in range(len(members[0].layers)):
            keys = torch.cat([_left_pad(s.layers[i][0], p) for s, p in zip(members, self.pads, strict=True)])
            values = torch.cat(
                [_left_pad(s.layers[i][1], p) for s, p in zip(members, self.pads, strict=True)]
            )
            layers.append((keys, values))
        self.cache = DynamicCache(layers)
        self.mask = torch.tensor([[0] * p + [1] * s.length for s, p in zip(members, self.pads, strict=True)])
        self.mask = self.mask.to(device)
        self.positions = torch.tensor([[s.length] for s in members], device=device)

    def step(self, model: OpenVLAModel, tokens: list[int]) -> None:
        """Feed one id per member; each member's next logits come back."""
        self.mask = torch.cat([self.mask, torch.ones_like(self.mask[:, :1])], dim=1)
        out = model.language_model(
            input_ids=torch.tensor(tokens, device=self.mask.device)[:, None],
            attention_mask=self.mask,
            position_ids=self.positions,
            past_key_values=self.cache,
            use_cache=True,
        )
        self.positions = self.positions + 1
        for stream, logits in zip(self.members, out.logits[:, -1].float(), strict=True):
            stream.next_logits = logits

    def split(self) -> None:
        """Each member takes back its own rows of the cache, without the pads."""
        for i, (stream, pad) in enumerate(zip(self.members, self.pads, strict=True)):
            stream.layers = [  # copies: a view would keep every member's cache alive
                (layer.keys[i : i + 1, :, pad:].clone(), layer.values[i : i + 1, :, pad:].clone())
                for layer in self.cache.layers
            ]


def _left_pad(tensor: torch.Tensor, count: int) -> torch.Tensor:
    """[1, H, T, D] -> [1, H, count + T, D] with zeros in front (masked out)."""
    if not count:
        return tensor
    return torch.cat([tensor.new_zeros(*tensor.shape[:2], count, tensor.shape[3]), tensor], dim=2)
