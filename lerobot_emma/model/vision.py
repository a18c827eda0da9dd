"""Prismatic vision backbone (timm DINOv2 and/or SigLIP) and the projector into the LLM's embedding space.

The timm models are built with `pretrained=False` and sit directly at `vision_backbone.featurizer` and
`vision_backbone.fused_featurizer`, so their parameter names are the HF checkpoints' names. Two changes:

- LayerScale keeps its value in `scale_factor`, not timm's `gamma` (transformers renames parameters
  containing `gamma` on load, so the HF checkpoints store `blocks.N.ls1.scale_factor`).
- Features come from our own loop over the blocks: the output of the second-to-last block, patch tokens only,
  no final norm. This is what the reference gets from timm 0.9's `get_intermediate_layers`, whose return
  type changed in timm 1.0. The last block, the final norm and SigLIP's attention-pool head are in the
  checkpoints but never used; they are frozen (`requires_grad=False`) so that DDP and LoRA ignore them.
"""

from __future__ import annotations

import timm
import torch
from timm.layers import LayerScale as TimmLayerScale
from timm.models.vision_transformer import VisionTransformer
from torch import nn
from torch.utils.checkpoint import checkpoint

from lerobot_emma.model.configuration import FeaturizerSpec


class LayerScale(nn.Module):
    """Per-channel scale after attention/MLP (DINOv2), with the parameter named as in the HF checkpoints."""

    def __init__(self, dim: int, init_values: float = 1e-5, inplace: bool = False) -> None:
        super().__init__()
        self.inplace = inplace
        self.scale_factor = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mul_(self.scale_factor) if self.inplace else x * self.scale_factor


def create_featurizer(spec: FeaturizerSpec) -> VisionTransformer:
    """A randomly initialised timm ViT shaped like `spec`, with HF-named LayerScale parameters."""
    vit = timm.create_model(
        spec.timm_model_id,
        pretrained=False,
        num_classes=0,
        img_size=spec.image_size,
        act_layer=spec.act_layer,
        **dict(spec.timm_kwargs),
    )
    for block in vit.blocks:
        for name in ("ls1", "ls2"):
            timm_ls = getattr(block, name)
            if isinstance(timm_ls, TimmLayerScale):
                layer_scale = LayerScale(timm_ls.gamma.shape[0], timm_ls.init_values, timm_ls.inplace)
                setattr(block, name, layer_scale.to(device=timm_ls.gamma.device, dtype=timm_ls.gamma.dtype))
    return vit


def used_parameter_prefixes(vit: VisionTransformer) -> tuple[str, ...]:
    """Parameter-name prefixes that `penultimate_patch_features` reads; everything else is unused."""
    blocks = tuple(f"blocks.{i}." for i in range(len(vit.blocks) - 1))
    return ("patch_embed.", "cls_token", "reg_token", "pos_embed", "norm_pre.", *blocks)


def penultimate_patch_features(vit: VisionTransformer, images: torch.Tensor) -> torch.Tensor:
    """[B, 3, S, S] -> [B, (S / patch)^2, D]: second-to-last block's output, no prefix tokens, no norm."""
    x = vit.patch_embed(images)  # [B, N, D]
    prefix = [t.expand(x.shape[0], -1, -1) for t in (vit.cls_token, vit.reg_token) if t is not None]
    if vit.no_embed_class:  # DINOv2 (registers): position embeddings cover patches only
        x = torch.cat([*prefix, x + vit.pos_embed], dim=1)
    else:  # SigLIP (no prefix tokens), CLIP-style ViTs
        x = torch.cat([*prefix, x], dim=1) + vit.pos_embed
    x = vit.norm_pre(vit.pos_drop(x))  # [B, prefix + N, D]
    recompute = vit.grad_checkpointing and torch.is_grad_enabled()  # timm's `set_grad_checkpointing`
    for block in vit.blocks[:-1]:
        x = checkpoint(block, x, use_reentrant=False) if recompute else block(x)
    return x[:, vit.num_prefix_tokens :]


class PrismaticVisionBackbone(nn.Module):
    """One or two (fused) featurizers; the fused input is channel-stacked, 3 channels per featurizer."""

    def __init__(self, specs: tuple[FeaturizerSpec, ...]) -> None:
        super().__init__()
        if len(specs) not in (1, 2) or len({s.image_size for s in specs}) != 1:
            raise ValueError(f"need one or two featurizers of one image size, got {specs}")
        self.specs = specs
        self.image_size = specs[0].image_size
        self.featurizer = create_featurizer(specs[0])
        self.fused_featurizer = create_featurizer(specs[1]) if len(specs) == 2 else None
        self.embed_dim = sum(f.embed_dim for f in self.featurizers())
        self.num_patches = self.featurizer.patch_embed.num_patches  # 256 at 224 px, patch 14

    def featurizers(self) -> list[VisionTransformer]:
        return (
            [self.featurizer] if self.fused_featurizer is None else [self.featurizer, self.fused_featurizer]
        )

    def unused_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """Checkpoint parameters the forward never reads (last block, final norm, pooling head)."""
        unused = []
        for prefix, vit in zip(("featurizer", "fused_featurizer"), self.featurizers(), strict=False):
            keep = used_parameter_prefixes(vit)
            unused += [(f"{prefix}.{n}", p) for n, p in vit.named_parameters() if not n.startswith(keep)]
        return unused

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """[B, 3 * n_featurizers, S, S] -> [B, 256, embed_dim] (DINOv2 features first, then SigLIP's)."""
        channels = 3 * len(self.specs)
        expected = (channels, self.image_size, self.image_size)
        if pixel_values.ndim != 4 or tuple(pixel_values.shape[1:]) != expected:
            raise ValueError(
                f"pixel_values must be [B, {', '.join(map(str, expected))}], got {list(pixel_values.shape)}"
            )
        images = torch.split(pixel_values, 3, dim=1)
        return torch.cat(
            [penultimate_patch_features(v, x) for v, x in zip(self.featurizers(), images, strict=True)], dim=2
        )


class PrismaticProjector(nn.Module):
    """Patch features -> LLM embeddings. Fused: fc1 (D -> 4D), GELU, fc2 (-> H), GELU, fc3 (H -> H);
    single backbone: fc1 (D -> H), GELU, fc2 (H -> H)."""

    def __init__(self, fused: bool, vision_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.fused = fused
        if fused:
            self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)  # 2176 -> 8704
            self.fc2 = nn.Linear(4 * vision_dim, llm_dim)  # 8704 -> 4096
            self.fc3 = nn.Linear(llm_dim, llm_dim)  # 4096 -> 4096
        else:
            self.fc1 = nn.Linear(vision_dim, llm_dim)  # 1152 -> 4096
            self.fc2 = nn.Linear(llm_dim, llm_dim)
        self.act_fn1 = nn.GELU()
        self.act_fn2 = nn.GELU() if fused else None

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        """[B, N, D] -> [B, N, H]."""
        x = self.fc2(self.act_fn1(self.fc1(patches)))
        return self.fc3(self.act_fn2(x)) if self.fused else x
