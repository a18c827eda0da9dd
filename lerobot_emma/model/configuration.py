"""Configuration of the OpenVLA/Prismatic backbone, as read from and written to the HF `config.json`.

The fields are those of the reference `OpenVLAConfig` (`model_type: "openvla"`; `"prismatic"` checkpoints have
no `norm_stats`). Derived fields of the reference (`timm_model_ids`, `image_sizes`, ...) are written for
compatibility and, on reading, checked against the registries below: a checkpoint whose layout is not in
them is refused with a ValueError instead of being built wrong.

`tiny_config()` describes a small random model of the same structure for CPU tests and demos.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import transformers

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class FeaturizerSpec:
    """One timm ViT of the vision backbone and the image transform its weights expect."""

    timm_model_id: str
    image_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    act_layer: str | None = None
    # Overrides of the timm architecture, only for the tiny test models (real checkpoints use timm's own).
    timm_kwargs: tuple[tuple[str, Any], ...] = ()


DINOV2_L = FeaturizerSpec("vit_large_patch14_reg4_dinov2.lvd142m", 224, IMAGENET_MEAN, IMAGENET_STD)
SIGLIP_SO400M = FeaturizerSpec("vit_so400m_patch14_siglip_224", 224, SIGLIP_MEAN, SIGLIP_STD)
TINY_DINOV2 = FeaturizerSpec(
    DINOV2_L.timm_model_id, 224, IMAGENET_MEAN, IMAGENET_STD,
    timm_kwargs=(("embed_dim", 32), ("depth", 3), ("num_heads", 2)),
)  # fmt: skip
TINY_SIGLIP = FeaturizerSpec(
    SIGLIP_SO400M.timm_model_id, 224, SIGLIP_MEAN, SIGLIP_STD,
    timm_kwargs=(("embed_dim", 48), ("depth", 3), ("num_heads", 2)),
)  # fmt: skip

# Patch sizes of the tiny ViTs: 14 as the real towers (256 image tokens at 224 px), or 28 (64 tokens), which
# makes every decoder pass over the image 4 times shorter (the CPU sim study's default, docs/simulation.md).
TINY_PATCH_SIZES = (14, 28)


def with_patch_size(spec: FeaturizerSpec, patch_size: int) -> FeaturizerSpec:
    """`spec` with `patch_size` x `patch_size` patches (only for the tiny test towers; 14 is timm's own)."""
    if patch_size == 14:
        return spec
    return dataclasses.replace(spec, timm_kwargs=(*spec.timm_kwargs, ("patch_size", patch_size)))


def tiny_vision_backbone_id(fused: bool = True, patch_size: int = 14) -> str:
    """`tiny-dinosiglip-224px` (fused) or `tiny-siglip-224px`, with a `-patch28` suffix for 28-px patches."""
    if patch_size not in TINY_PATCH_SIZES:
        raise ValueError(f"tiny patch_size must be one of {TINY_PATCH_SIZES}, got {patch_size}")
    base = "tiny-dinosiglip-224px" if fused else "tiny-siglip-224px"
    return base if patch_size == 14 else f"{base}-patch{patch_size}"


def tiny_vision_backbones() -> dict[str, tuple[FeaturizerSpec, ...]]:
    """The tiny entries of `VISION_BACKBONES`: fused and SigLIP-only, at every `TINY_PATCH_SIZES`."""
    backbones = {}
    for patch_size in TINY_PATCH_SIZES:
        dino, siglip = with_patch_size(TINY_DINOV2, patch_size), with_patch_size(TINY_SIGLIP, patch_size)
        backbones[tiny_vision_backbone_id(True, patch_size)] = (dino, siglip)
        backbones[tiny_vision_backbone_id(False, patch_size)] = (siglip,)
    return backbones


# `vision_backbone_id` -> featurizers; two featurizers = the fused (channel-stacked) backbone.
VISION_BACKBONES: dict[str, tuple[FeaturizerSpec, ...]] = {
    "dinosiglip-vit-so-224px": (DINOV2_L, SIGLIP_SO400M),  # openvla-7b, Emma-X
    "siglip-vit-so400m": (SIGLIP_SO400M,),  # ECoT's SigLIP-only checkpoint
    "dinov2-vit-l": (DINOV2_L,),
    **tiny_vision_backbones(),
}
# `llm_backbone_id` -> the HF model it was initialised from (written as `hf_llm_id`). Llama family only.
LLM_BACKBONES: dict[str, str | None] = {
    "llama2-7b-pure": "meta-llama/Llama-2-7b-hf",
    "llama2-13b-pure": "meta-llama/Llama-2-13b-hf",
    "llama2-7b-chat": "meta-llama/Llama-2-7b-chat-hf",
    "llama2-13b-chat": "meta-llama/Llama-2-13b-chat-hf",
    "vicuna-v15-7b": "lmsys/vicuna-7b-v1.5",
    "vicuna-v15-13b": "lmsys/vicuna-13b-v1.5",
    "tiny-llama2-pure": None,
}
UNSUPPORTED_LLMS = ("mistral-v0.1-7b-pure", "mistral-v0.1-7b-instruct", "phi-2-3b")
ARCH_SPECIFIERS = {True: "no-align+fused-gelu-mlp", False: "no-align+gelu-mlp"}  # keyed by "fused"
RESIZE_STRATEGIES = ("resize-naive", "letterbox", "resize-crop")
# Reference fields that follow from the ones we keep, or that describe its remote code, not the weights.
DERIVED_KEYS = {
    "timm_model_ids",
    "timm_override_act_layers",
    "image_sizes",
    "hf_llm_id",
    "use_fused_vision_backbone",
}
DROPPED_KEYS = {"auto_map", "architectures", "transformers_version", "model_type", "output_projector_states"}


@dataclass
class OpenVLAConfig:
    """The backbone's architecture, vocabulary padding and action statistics."""

    vision_backbone_id: str = "dinosiglip-vit-so-224px"
    llm_backbone_id: str = "llama2-7b-pure"
    arch_specifier: str = "no-align+fused-gelu-mlp"
    image_resize_strategy: str = "resize-naive"
    # LlamaConfig overrides; unspecified fields take LlamaConfig's defaults, as the reference does (the
    # defaults are Llama-2-7B's shape: hidden 4096, 32 layers, 32 heads, MLP 11008).
    text_config: dict[str, Any] = field(default_factory=lambda: {"vocab_size": 32064, "pad_token_id": 32000})
    llm_max_length: int = 2048
    pad_token_id: int = 32000
    pad_to_multiple_of: int = 64
    norm_stats: dict[str, Any] | None = None
    n_action_bins: int = 256
    torch_dtype: str = "bfloat16"
    model_type: str = "openvla"
    # Unknown config.json fields, kept so that a loaded checkpoint saves back with them.
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.vision_backbone_id not in VISION_BACKBONES:
            raise ValueError(
                f"unknown checkpoint layout: vision_backbone_id {self.vision_backbone_id!r} is not one of "
                f"{sorted(VISION_BACKBONES)}"
            )
        if self.llm_backbone_id in UNSUPPORTED_LLMS:
            raise NotImplementedError(
                f"LLM backbone {self.llm_backbone_id!r}: only Llama-family LLMs are implemented"
            )
        if self.llm_backbone_id not in LLM_BACKBONES:
            raise ValueError(
                f"unknown llm_backbone_id {self.llm_backbone_id!r}; known: {sorted(LLM_BACKBONES)}"
            )
        if self.arch_specifier != ARCH_SPECIFIERS[self.use_fused_vision_backbone]:
            raise ValueError(
                f"unknown checkpoint layout: arch_specifier {self.arch_specifier!r} with vision backbone "
                f"{self.vision_backbone_id!r} (expected {ARCH_SPECIFIERS[self.use_fused_vision_backbone]!r})"
            )
        if self.image_resize_strategy not in RESIZE_STRATEGIES:
            raise ValueError(
                f"image_resize_strategy must be one of {RESIZE_STRATEGIES}, "
                f"got {self.image_resize_strategy!r}"
            )
        if self.text_config.get("model_type", "llama") != "llama":
            raise NotImplementedError(
                f"text_config model_type {self.text_config['model_type']!r}: only llama"
            )
        if self.model_type not in ("openvla", "prismatic"):
            raise ValueError(f"model_type must be 'openvla' or 'prismatic', got {self.model_type!r}")
        text_vocab = self.llama_config().vocab_size
        if not 0 < self.vocab_size <= self.pad_token_id < text_vocab:
            raise ValueError(
                f"inconsistent vocabulary: text_config.vocab_size {text_vocab}, pad_to_multiple_of "
                f"{self.pad_to_multiple_of}, pad_token_id {self.pad_token_id}"
            )

    @property
    def featurizers(self) -> tuple[FeaturizerSpec, ...]:
        return VISION_BACKBONES[self.vision_backbone_id]

    @property
    def use_fused_vision_backbone(self) -> bool:
        return len(self.featurizers) == 2

    @property
    def vocab_size(self) -> int:
        """Tokenizer vocabulary without padding rows (32000): the reference's rule, used for action ids."""
        return int(self.text_config.get("vocab_size", 32000)) - self.pad_to_multiple_of

    def llama_config(self, **overrides: Any) -> transformers.LlamaConfig:
        return transformers.LlamaConfig(**{**self.text_config, **overrides})

    def to_dict(self) -> dict[str, Any]:
        """The HF checkpoint layout of `config.json`."""
        specs = self.featurizers
        return {
            **self.extra,
            "architectures": [
                "OpenVLAForActionPrediction"
                if self.model_type == "openvla"
                else "PrismaticForConditionalGeneration"
            ],
            "model_type": self.model_type,
            "vision_backbone_id": self.vision_backbone_id,
            "llm_backbone_id": self.llm_backbone_id,
            "arch_specifier": self.arch_specifier,
            "use_fused_vision_backbone": self.use_fused_vision_backbone,
            "image_resize_strategy": self.image_resize_strategy,
            "timm_model_ids": [s.timm_model_id for s in specs],
            "timm_override_act_layers": [s.act_layer for s in specs],
            "image_sizes": [s.image_size for s in specs],
            "hf_llm_id": LLM_BACKBONES[self.llm_backbone_id],
            "llm_max_length": self.llm_max_length,
            "pad_token_id": self.pad_token_id,
            "pad_to_multiple_of": self.pad_to_multiple_of,
            "text_config": {"model_type": "llama", **self.text_config},
            "n_action_bins": self.n_action_bins,
            "norm_stats": self.norm_stats,
            "torch_dtype": self.torch_dtype,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OpenVLAConfig:
        """From a `config.json` dict; derived fields must agree with the registries."""
        known = {f for f in cls.__dataclass_fields__ if f != "extra"}
        missing = {"vision_backbone_id", "llm_backbone_id", "arch_specifier"} - set(data)
        if missing:
            raise ValueError(f"unknown checkpoint layout: config.json lacks {sorted(missing)}")
        kwargs = {k: v for k, v in data.items() if k in known}
        text_config = dict(data.get("text_config") or {})
        if text_config.pop("model_type", "llama") != "llama":
            raise NotImplementedError(
                f"text_config model_type {data['text_config']['model_type']!r}: only llama"
            )
        kwargs["text_config"] = text_config
        extra = {k: v for k, v in data.items() if k not in known | DERIVED_KEYS | DROPPED_KEYS}
        config = cls(**kwargs, extra=extra)
        expected = {k: v for k, v in config.to_dict().items() if k in DERIVED_KEYS - {"hf_llm_id"}}
        for key, value in expected.items():
            if key in data and data[key] != value:
                raise ValueError(
                    f"unknown checkpoint layout: {key} = {data[key]!r}, but {config.vision_backbone_id!r} "
                    f"is built as {value!r}"
                )
        return config

    @classmethod
    def from_json_file(cls, path: str | Path) -> OpenVLAConfig:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"missing config.json: {path} does not exist")
        return cls.from_dict(json.loads(path.read_text()))

    def to_json_file(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")


def openvla_7b_config(**overrides: Any) -> OpenVLAConfig:
    """`openvla/openvla-7b` (and Emma-X): DINOv2 + SigLIP at 224 px, Llama-2-7B, 32064 embedding rows."""
    return OpenVLAConfig(**overrides)


def tiny_config(
    vocab_size: int = 32000, fused: bool = True, patch_size: int = 14, **text_overrides: Any
) -> OpenVLAConfig:
    """A small random model of the same structure: two tiny ViTs (or one), a 2-layer Llama, hidden 64.

    `vocab_size` is the tokenizer's (32000 = the real Llama-2 vocabulary, so the real tokenizer and action
    ids work); the embedding gets one pad row and is padded up to a multiple of 64, as in the reference.
    `patch_size` is the ViTs' (`TINY_PATCH_SIZES`).
    """
    if vocab_size % 64 or vocab_size < 320:
        raise ValueError(
            f"vocab_size must be a multiple of 64 and >= 320 (256 action ids + text), got {vocab_size}"
        )
    text_config = {
        "vocab_size": vocab_size + 64,
        "pad_token_id": vocab_size,
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 4,
        **text_overrides,
    }
    return OpenVLAConfig(
        vision_backbone_id=tiny_vision_backbone_id(fused, patch_size),
        llm_backbone_id="tiny-llama2-pure",
        arch_specifier=ARCH_SPECIFIERS[fused],
        text_config=text_config,
        pad_token_id=vocab_size,
        torch_dtype="float32",
    )
