"""A tiny random-init OWLv2 with its processor, built offline (transformers' `Owlv2ImageProcessor` needs no
files; the CLIP tokenizer gets a letter-level vocabulary, special tokens last: OWLv2 treats a query whose
first id is 0 as padding). Random weights give arbitrary boxes: for plumbing tests, not accuracy."""

from __future__ import annotations

import string

import torch
from transformers import (
    CLIPTokenizer,
    Owlv2Config,
    Owlv2ForObjectDetection,
    Owlv2ImageProcessor,
    Owlv2Processor,
)

SIZE = 64  # model input side


def _tokenizer() -> CLIPTokenizer:
    letters = string.ascii_lowercase
    vocab = {token: i for i, token in enumerate([*letters, *(c + "</w>" for c in letters)])}
    vocab |= {"<|startoftext|>": len(vocab), "<|endoftext|>": len(vocab) + 1}
    return CLIPTokenizer(vocab=vocab, merges=[], model_max_length=32)


def make_tiny_owl() -> tuple[Owlv2ForObjectDetection, Owlv2Processor]:
    layers = dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4)
    config = Owlv2Config(
        text_config=dict(vocab_size=54, max_position_embeddings=32, **layers),
        vision_config=dict(image_size=SIZE, patch_size=16, **layers),
        projection_dim=32,
    )
    torch.manual_seed(0)
    processor = Owlv2Processor(Owlv2ImageProcessor(size={"height": SIZE, "width": SIZE}), _tokenizer())
    return Owlv2ForObjectDetection(config).eval(), processor
