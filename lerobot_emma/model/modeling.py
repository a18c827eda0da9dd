"""OpenVLA / Prismatic vision-language-action model, implemented natively (no Hub remote code).

    pixel_values [B, 6, 224, 224] --vision_backbone--> [B, 256, 2176] --projector--> [B, 256, 4096]
    input_ids    [B, L]           --embed_tokens---->  [B, L, 4096]
    LLM input = [emb(BOS), 256 patch embeddings, emb(rest of the prompt)]  -> logits [B, L + 256, 32064]

Parameter names and shapes are the HF checkpoints' (`vision_backbone.featurizer.*`,
`vision_backbone.fused_featurizer.*`, `projector.fc1/fc2/fc3.*`, `language_model.*`), so `openvla/openvla-7b`,
`declare-lab/Emma-X` and fine-tunes in that layout load with `OpenVLAModel.from_pretrained`.

The patches go right after each row's BOS, which is the first attended position: 0 with right padding
(training), later with left padding (batched generation). Position ids count attended positions only, so
a left-padded row is computed exactly as it would be alone.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from transformers import LlamaForCausalLM
from transformers.modeling_outputs import CausalLMOutputWithPast
from transformers.models.llama.modeling_llama import LlamaRotaryEmbedding

from lerobot_emma.model import loading
from lerobot_emma.model.configuration import OpenVLAConfig
from lerobot_emma.model.vision import PrismaticProjector, PrismaticVisionBackbone

IGNORE_INDEX = -100


@dataclass
class MultimodalInputs:
    """The LLM's view of a batch: prompt embeddings with the image patches spliced in after BOS."""

    inputs_embeds: torch.Tensor  # [B, L + P, H]
    attention_mask: torch.Tensor  # [B, L + P] long, 1 = attended
    position_ids: torch.Tensor  # [B, L + P], attended positions counted from 0
    labels: torch.Tensor | None  # [B, L + P], IGNORE_INDEX on the patches


def position_ids_from_mask(attention_mask: torch.Tensor) -> torch.Tensor:
    """[B, L] 0/1 mask -> [B, L] positions 0, 1, ... over attended tokens (pads get 0)."""
    return (attention_mask.long().cumsum(-1) - 1).clamp(min=0)


def insert_after(sequence: torch.Tensor, inserted: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """Splice `inserted` [B, P, ...] into `sequence` [B, L, ...] right after index `first` [B] of each row."""
    batch, length = sequence.shape[:2]
    count = inserted.shape[1]
    pos = torch.arange(length + count, device=sequence.device).expand(batch, -1)  # [B, L + P]
    start = (first + 1)[:, None]
    in_block = (pos >= start) & (pos < start + count)
    text_index = torch.where(pos < start, pos, pos - count).clamp(0, length - 1)
    block_index = (pos - start).clamp(0, count - 1)
    trailing = sequence.shape[2:]

    def gather(source: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return source.gather(1, index.view(batch, -1, *[1] * len(trailing)).expand(-1, -1, *trailing))

    mask = in_block.view(batch, -1, *[1] * len(trailing))
    return torch.where(mask, gather(inserted, block_index), gather(sequence, text_index))


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype) -> Iterator[None]:
    """Create parameters directly in `dtype` (no float32 copy of a 7B model on the way)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


class OpenVLAModel(nn.Module):
    """Vision backbone + projector + `LlamaForCausalLM`, weight-compatible with the HF OpenVLA checkpoints."""

    def __init__(self, config: OpenVLAConfig, attn_implementation: str | None = None) -> None:
        super().__init__()
        self.config = config
        llama_config = config.llama_config()
        if attn_implementation is not None:
            llama_config._attn_implementation = attn_implementation
        self.vision_backbone = PrismaticVisionBackbone(config.featurizers)
        self.projector = PrismaticProjector(
            config.use_fused_vision_backbone, self.vision_backbone.embed_dim, llama_config.hidden_size
        )
        self.language_model = LlamaForCausalLM(llama_config)
        self.freeze_unused()

    # --- properties -------------------------------------------------------------------------------------

    @property
    def num_patches(self) -> int:
        return self.vision_backbone.num_patches

    @property
    def vocab_size(self) -> int:
        """Tokenizer vocabulary without the padding rows (32000 for Llama-2); action ids end below it."""
        return self.config.vocab_size

    @property
    def pad_token_id(self) -> int:
        return self.config.pad_token_id

    @property
    def bos_token_id(self) -> int:
        return self.language_model.config.bos_token_id

    @property
    def eos_token_id(self) -> int:
        return self.language_model.config.eos_token_id

    @property
    def device(self) -> torch.device:
        return self.projector.fc1.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.projector.fc1.weight.dtype

    def freeze_unused(self) -> None:
        """Stop gradients to checkpoint weights the forward never reads (see `vision.py`)."""
        for _, parameter in self.vision_backbone.unused_parameters():
            parameter.requires_grad_(False)

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        """Recompute the ViT blocks' and the Llama layers' activations in the backward pass instead of
        keeping them: less activation memory for about one more forward pass of compute."""
        for vit in self.vision_backbone.featurizers():
            vit.set_grad_checkpointing(enabled)
        if enabled:
            self.language_model.gradient_checkpointing_enable({"use_reentrant": False})
        else:
            self.language_model.gradient_checkpointing_disable()

    # --- forward ----------------------------------------------------------------------------------------

    def embed_image(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """[B, 6, 224, 224] -> [B, 256, H] projected patch embeddings."""
        vision_dtype = self.vision_backbone.featurizer.patch_embed.proj.weight.dtype
        patches = self.vision_backbone(pixel_values.to(device=self.device, dtype=vision_dtype))
        return self.projector(patches.to(self.dtype))

    def embed_inputs(
        self,
        input_ids: torch.Tensor,
        pixel_values: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        labels: torch.Tensor | None = None,
    ) -> MultimodalInputs:
        """Token embeddings [B, L, H] with the image's patch embeddings inserted after each row's BOS."""
        if input_ids.ndim != 2 or pixel_values.shape[0] != input_ids.shape[0]:
            raise ValueError(
                f"need input_ids [B, L] and pixel_values [B, ...] of one batch size, got "
                f"{list(input_ids.shape)} and {list(pixel_values.shape)}"
            )
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        if not attention_mask.any(dim=1).all():
            raise ValueError("a row of attention_mask attends to nothing")
        first = attention_mask.long().argmax(dim=1)  # [B] position of BOS
        bos = input_ids.gather(1, first[:, None]).squeeze(1)
        if (bos != self.bos_token_id).any():
            raise ValueError(
                f"every prompt must start with BOS (id {self.bos_token_id}); got first ids {bos.tolist()} "
                "(transformers 5 loads the Llama-2 tokenizer without add_bos_token: see reasoning.prompts)"
            )
        patches = self.embed_image(pixel_values)  # [B, P, H]
        embeds = self.language_model.get_input_embeddings()(input_ids)  # [B, L, H]
        batch, count = patches.shape[:2]
        mask = insert_after(
            attention_mask.long(), torch.ones(batch, count, dtype=torch.long, device=patches.device), first
        )
        if labels is not None:
            ignored = torch.full((batch, count), IGNORE_INDEX, dtype=labels.dtype, device=labels.device)
            labels = insert_after(labels, ignored, first)
        return MultimodalInputs(
            insert_after(embeds, patches, first), mask, position_ids_from_mask(mask), labels
        )

    def forward(
        self,
        input_ids: torch.Tensor,
        pixel_values: torch.Tensor | None = None,
        attention_mask: torch.Tensor | None = None,
        labels: torch.Tensor | None = None,
        position_ids: torch.Tensor | None = None,
        past_key_values: object | None = None,
        use_cache: bool = False,
        logits_to_keep: int = 0,
    ) -> CausalLMOutputWithPast:
        """Multimodal forward when `pixel_values` is given (logits [B, L + 256, V]), text-only otherwise
        (a cached generation step, or a language-only batch)."""
        if pixel_values is None:
            if attention_mask is not None and position_ids is None:  # the mask covers cached tokens too
                position_ids = position_ids_from_mask(attention_mask)[:, -input_ids.shape[1] :]
            return self.language_model(
                input_ids=input_ids,
                attention_mask=attention_mask,
                position_ids=position_ids,
                past_key_values=past_key_values,
                labels=labels,
                use_cache=use_cache,
                logits_to_keep=logits_to_keep,
            )
        if past_key_values is not None and past_key_values.get_seq_length() > 0:
            raise ValueError("pixel_values go with the first (prefill) step only, not with a filled cache")
        inputs = self.embed_inputs(input_ids, pixel_values, attention_mask, labels)
        return self.language_model(
            inputs_embeds=inputs.inputs_embeds,
            attention_mask=inputs.attention_mask,
            position_ids=inputs.position_ids,
            past_key_values=past_key_values,
            labels=inputs.labels,
            use_cache=use_cache,
            logits_to_keep=logits_to_keep,
        )

    def hidden_states(
        self, input_ids: torch.Tensor, pixel_values: torch.Tensor, attention_mask: torch.Tensor
    ) -> torch.Tensor:
        """Multimodal decoder output before the LM head: [B, L + 256, H]."""
        inputs = self.embed_inputs(input_ids, pixel_values, attention_mask)
        return self.language_model.model(
            inputs_embeds=inputs.inputs_embeds,
            attention_mask=inputs.attention_mask,
            position_ids=inputs.position_ids,
            use_cache=False,
        ).last_hidden_state

    # --- construction, loading, saving ------------------------------------------------------------------

    @classmethod
    def from_config(
        cls,
        config: OpenVLAConfig,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        attn_implementation: str | None = None,
    ) -> OpenVLAModel:
        """Randomly initialised model; `device="meta"` builds the structure without allocating weights."""
        dtype = dtype or getattr(torch, config.torch_dtype)
        with torch.device(device), default_dtype(dtype):
            model = cls(config, attn_implementation).to(dtype)
        model.reset_rotary_cache(device)  # float32, as transformers keeps it
        return model

    @classmethod
    def from_pretrained(
        cls,
        name_or_path: str | Path,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        revision: str | None = None,
        attn_implementation: str | None = None,
    ) -> OpenVLAModel:
        """Load a local folder or Hub repo in the HF layout (`config.json` + safetensors shards).

        The structure is built on the meta device and the checkpoint tensors are assigned in place, so a
        7B model is held once. Keys and shapes must match exactly, apart from stale rotary caches.
        """
        folder = loading.resolve_checkpoint(name_or_path, revision)
        config = OpenVLAConfig.from_json_file(folder / "config.json")
        model = cls.from_config(config, device="meta", dtype=dtype, attn_implementation=attn_implementation)
        dtype = model.dtype
        expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
        model.assign_weights(loading.load_safetensors(folder, expected, device=device, dtype=dtype), device)
        return model

    def assign_weights(self, state_dict: dict[str, torch.Tensor], device: str | torch.device) -> None:
        """Take the tensors of a complete `state_dict` as the weights of a model built on the meta device
        (no copy), then rebuild what checkpoints do not store."""
        self.load_state_dict(state_dict, strict=True, assign=True)
        self.reset_rotary_cache(device)
        self.freeze_unused()
        on_meta = [n for n, t in [*self.named_parameters(), *self.named_buffers()] if t.is_meta]
        if on_meta:
            raise RuntimeError(f"tensors left unloaded on the meta device: {on_meta[:5]}")

    def reset_rotary_cache(self, device: str | torch.device) -> None:
        """Rebuild RoPE's inverse frequencies, which are computed (not stored in checkpoints)."""
        llama = self.language_model.model
        llama.rotary_emb = LlamaRotaryEmbedding(
            config=self.language_model.config, device=torch.device(device)
        )

    def save_pretrained(self, folder: str | Path, max_shard_size: str | int = "7GB") -> None:
        """Write `config.json` and safetensors shards in the HF checkpoint layout."""
        config = dataclasses.replace(self.config, torch_dtype=str(self.dtype).removeprefix("torch."))
        loading.save_safetensors(self.state_dict(), Path(folder), max_shard_size)
        config.to_json_file(Path(folder) / "config.json")
