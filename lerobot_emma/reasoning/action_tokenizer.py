"""OpenVLA's action tokenizer: 256 uniform bins on [-1, 1], mapped onto the last ids of the Llama vocabulary.

The rule is the reference's, so ids produced here are the ids the checkpoints were trained on:

    encode: d = digitize(clip(a, -1, 1), linspace(-1, 1, 256)) in [1, 256];  id = vocab_size - d
    decode: d = vocab_size - id;  value = bin_centers[clip(d - 1, 0, 254)]

With Llama-2 (vocab_size 32000) the ids are 31744 ... 31999. There are 256 ids but 255 centres, so 31744
and 31745 both decode to the top centre. Ids are built and read directly, never through text (decoded
action characters do not always re-tokenise to the same ids).

Works on numpy arrays and torch tensors alike (a tensor comes back as a tensor on its own device); the
arithmetic is numpy float64, like the reference.
"""

from __future__ import annotations

import numpy as np

from lerobot_emma.reasoning._arrays import ArrayT, like, to_numpy


class ActionTokenizer:
    """Uniform-bin action tokenizer over the last `n_bins` ids of a `vocab_size`-piece vocabulary."""

    def __init__(self, vocab_size: int = 32000, n_bins: int = 256, low: float = -1.0, high: float = 1.0):
        if n_bins < 2 or vocab_size <= n_bins:
            raise ValueError(f"need 2 <= n_bins < vocab_size, got n_bins={n_bins}, vocab_size={vocab_size}")
        if not low < high:
            raise ValueError(f"need low < high, got [{low}, {high}]")
        self.vocab_size, self.n_bins, self.low, self.high = vocab_size, n_bins, low, high
        self.bins = np.linspace(low, high, n_bins)  # (n_bins,) bin edges, float64
        self.bin_centers = (self.bins[:-1] + self.bins[1:]) / 2.0  # (n_bins - 1,)

    @property
    def first_id(self) -> int:
        """Smallest action id (31744 for Llama-2)."""
        return self.vocab_size - self.n_bins

    @property
    def last_id(self) -> int:
        """Largest action id (31999 for Llama-2)."""
        return self.vocab_size - 1

    @property
    def action_token_begin_idx(self) -> int:
        """The reference's threshold (31743): action labels are the ids strictly above it."""
        return self.vocab_size - (self.n_bins + 1)

    def token_ids(self) -> np.ndarray:
        """All action ids, ascending, (n_bins,) int64."""
        return np.arange(self.first_id, self.vocab_size, dtype=np.int64)

    def is_action(self, ids: ArrayT) -> ArrayT:
        """Boolean mask: which ids are action ids."""
        values, device = to_numpy(ids)
        mask = (values >= self.first_id) & (values <= self.last_id)
        return like(mask, device, "bool")  # type: ignore[return-value]

    def encode(self, actions: ArrayT) -> ArrayT:
        """Normalised actions (any shape, values clipped to [low, high]) -> int64 ids of the same shape."""
        values, device = to_numpy(actions)
        if not np.issubdtype(values.dtype, np.number):
            raise ValueError(f"actions must be numeric, got dtype {values.dtype}")
        if np.isnan(values).any():
            raise ValueError("actions contain NaN; a NaN has no bin")
        bins = np.digitize(np.clip(values, self.low, self.high), self.bins)  # (...,) in [1, n_bins]
        return like((self.vocab_size - bins).astype(np.int64), device, "int64")  # type: ignore[return-value]

    def exact_centres(self, values: np.ndarray, tolerance: float = 1e-6) -> np.ndarray:
        """Bin centres handed over in float32 -> the float64 centres they round (`decode`'s numpy output),
        so arithmetic on them matches the reference's; a value that is no centre is an error."""
        step = (self.high - self.low) / (self.n_bins - 1)
        index = np.clip(np.rint((values - self.bin_centers[0]) / step), 0, self.n_bins - 2).astype(np.int64)
        centres = self.bin_centers[index]
        off = np.abs(centres - values) > tolerance
        if off.any():
            raise ValueError(f"values {values[off][:4].tolist()} are not bin centres of the action tokenizer")
        return centres

    def decode(self, ids: ArrayT, strict: bool = True) -> ArrayT:
        """Action ids -> bin centres (numpy float64, or a float32 tensor).

        `strict` raises on ids outside the action range; `strict=False` reproduces the reference, which
        silently maps them to the end centres (a text id to about +1, a pad id to about -1).
        """
        values, device = to_numpy(ids)
        if not np.issubdtype(values.dtype, np.integer):
            raise ValueError(f"action ids must be integers, got dtype {values.dtype}")
        if strict and values.size and not ((values >= self.first_id) & (values <= self.last_id)).all():
            bad = values[(values < self.first_id) | (values > self.last_id)]
            raise ValueError(
                f"ids {bad[:8].tolist()} are not action ids ({self.first_id}..{self.last_id}); "
                "pass strict=False to decode them like the reference"
            )
        index = np.clip(self.vocab_size - values.astype(np.int64) - 1, 0, self.n_bins - 2)
        return like(self.bin_centers[index], device, "float32")  # type: ignore[return-value]
