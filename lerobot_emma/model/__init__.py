"""Native OpenVLA / Prismatic backbone (torch, transformers, timm): the HF checkpoints without remote code.

The names below load their module on first use, so that importing the package (which registers the policy
config, and with it `model.configuration`) does not import timm and the network until a model is built.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GenerationOutput": "generation",
    "OpenVLAConfig": "configuration",
    "OpenVLAModel": "modeling",
    "generate_action_ids": "generation",
    "greedy_generate": "generation",
    "left_pad": "generation",
    "load_llama2_tokenizer": "tokenization",
    "openvla_7b_config": "configuration",
    "preprocess_image": "image_processing",
    "preprocess_images": "image_processing",
    "tiny_config": "configuration",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
