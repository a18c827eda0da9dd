"""Greedy decoding for `OpenVLAModel`: batched, left-padded, with a KV cache, and optionally constrained.

Our own loop rather than `transformers.generate`: the first step runs the image through the vision tower
and the prompt through the LLM as `inputs_embeds`, later steps feed one token per row with the cache
(the reference's `generate` path silently skipped the image on transformers >= 4.50).

Prompts of different lengths are left-padded; the image goes after each row's BOS and position ids skip
the pads, so every row decodes as it would alone. With `allowed_token_ids` the logits of all other ids are
set to -inf before the argmax: action decoding restricted to the 256 action ids can emit nothing else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from transformers import DynamicCache

from lerobot_emma.model.modeling import MultimodalInputs, OpenVLAModel
from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer

Prompt = Sequence[int] | torch.Tensor


@dataclass
class GenerationOutput:
    """Per row: the new ids (EOS not included) and whether the row stopped at EOS."""

    sequences: list[torch.Tensor]  # B tensors of shape [n_b], int64, on the model's device
    finished: torch.Tensor  # [B] bool


def left_pad(prompts: Sequence[Prompt], pad_token_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """B prompts -> (input_ids [B, L], attention_mask [B, L]) with pads on the left."""
    rows = [torch.as_tensor(p, dtype=torch.long).reshape(-1) for p in prompts]
    if not rows or min(len(r) for r in rows) == 0:
        raise ValueError("need at least one prompt, and no empty prompt")
    length = max(len(r) for r in rows)
    input_ids = torch.full((len(rows), length), pad_token_id, dtype=torch.long)
    attention_mask = torch.zeros((len(rows), length), dtype=torch.long)
    for i, row in enumerate(rows):
        input_ids[i, length - len(row) :] = row
        attention_mask[i, length - len(row) :] = 1
    return input_ids, attention_mask


def logit_bias(
    allowed_token_ids: Sequence[int] | torch.Tensor, vocab: int, device: torch.device
) -> torch.Tensor:
    """[V] float: 0 for allowed ids, -inf for every other id."""
    allowed = torch.as_tensor(allowed_token_ids, dtype=torch.long, device=device).reshape(-1)
    if allowed.numel() == 0 or allowed.min() < 0 or allowed.max() >= vocab:
        raise ValueError(f"allowed_token_ids must be a non-empty set of ids in [0, {vocab})")
    bias = torch.full((vocab,), float("-inf"), device=device)
    bias[allowed] = 0.0
    return bias


def prefill(
    model: OpenVLAModel,
    input_ids: torch.Tensor,
    pixel_values: torch.Tensor,
    attention_mask: torch.Tensor,
    logits_to_keep: int | torch.Tensor,
) -> tuple[MultimodalInputs, DynamicCache, Any]:
    """The first, multimodal forward of a generation: image + prompt embeddings into a fresh KV cache;
    logits only at `logits_to_keep` (the last n positions, or these columns)."""
    cache = DynamicCache()
    inputs = model.embed_inputs(input_ids, pixel_values, attention_mask)
    out = model.language_model(
        inputs_embeds=inputs.inputs_embeds,
        attention_mask=inputs.attention_mask,
        position_ids=inputs.position_ids,
        past_key_values=cache,
        use_cache=True,
        logits_to_keep=logits_to_keep,
    )
    return inputs, cache, out


@torch.inference_mode()
def greedy_generate(
    model: OpenVLAModel,
    pixel_values: torch.Tensor,
    prompts: Sequence[Prompt],
    max_new_tokens: int,
    stop_at_eos: bool = True,
    eos_token_id: int | None = None,
    allowed_token_ids: Sequence[int] | torch.Tensor | None = None,
) -> GenerationOutput:
    """Greedy continuation of B prompts (token ids, each starting with BOS), one image per prompt.

    With `stop_at_eos`, a row stops at `eos_token_id` (default: the model's EOS) and is fed pads until
    every row has stopped or `max_new_tokens` is reached.
    """
    if max_new_tokens < 1:
        raise ValueError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
    if pixel_values.shape[0] != len(prompts):
        raise ValueError(f"{len(prompts)} prompts but {pixel_values.shape[0]} images")
    eos = (model.eos_token_id if eos_token_id is None else eos_token_id) if stop_at_eos else None
    device = model.device
    input_ids, attention_mask = (t.to(device) for t in left_pad(prompts, model.pad_token_id))
    total = input_ids.shape[1] + model.num_patches + max_new_tokens
    if total > model.config.llm_max_length:
        raise ValueError(
            f"prompt + image + new tokens = {total} exceeds llm_max_length {model.config.llm_max_length}"
        )

    inputs, cache, out = prefill(model, input_ids, pixel_values, attention_mask, logits_to_keep=1)
    logits = out.logits[:, -1].float()  # [B, V]
    bias = None if allowed_token_ids is None else logit_bias(allowed_token_ids, logits.shape[-1], device)
    mask, positions = inputs.attention_mask, inputs.position_ids[:, -1:]
    finished = torch.zeros(len(prompts), dtype=torch.bool, device=device)
    steps: list[torch.Tensor] = []
    for step in range(max_new_tokens):
        next_ids = (logits if bias is None else logits + bias).argmax(dim=-1)  # [B]
        next_ids = torch.where(finished, model.pad_token_id, next_ids)
        steps.append(next_ids)
        if eos is not None:
            finished |= next_ids == eos
        if finished.all() or step == max_new_tokens - 1:
            break
        mask = torch.cat([mask, torch.ones_like(mask[:, :1])], dim=1)
        positions = positions + 1
        out = model.language_model(
            input_ids=next_ids[:, None],
            attention_mask=mask,
            position_ids=positions,
            past_key_values=cache,
            use_cache=True,
        )
        logits = out.logits[:, -1].float()

    generated = torch.stack(steps, dim=1)  # [B, T]
    sequences = []
    for row, done in zip(generated, finished, strict=True):
        stop = int((row == eos).nonzero()[0]) if done else len(row)
        sequences.append(row[:stop])
    return GenerationOutput(sequences, finished)


def generate_action_ids(
    model: OpenVLAModel,
    pixel_values: torch.Tensor,
    prompts: Sequence[Prompt],
    action_tokenizer: ActionTokenizer,
    action_dim: int = 7,
) -> torch.Tensor:
    """[B, action_dim] action ids, decoding restricted to the action ids (31744..31999 for Llama-2).

    For OpenVLA the prompts end with 29871 (`reasoning.prompts.openvla_prompt_ids`).
    """
    if action_tokenizer.vocab_size != model.vocab_size:
        raise ValueError(
            f"action tokenizer vocab_size {action_tokenizer.vocab_size} != model's {model.vocab_size}"
        )
    out = greedy_generate(
        model,
        pixel_values,
        prompts,
        action_dim,
        stop_at_eos=False,
        allowed_token_ids=action_tokenizer.token_ids(),
    )
    return torch.stack(out.sequences)
