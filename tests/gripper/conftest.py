"""Tiny random-init OWLv2 (`detector_fixtures`) and SAM with processors built offline, for the detector
plumbing tests. Random weights give arbitrary boxes: the tests check shapes, thresholding and value ranges,
not accuracy. `SamImageProcessor` needs no files.
"""

from __future__ import annotations

import pytest
import torch
from detector_fixtures import SIZE, make_tiny_owl
from transformers import (
    Owlv2ForObjectDetection,
    Owlv2Processor,
    SamConfig,
    SamImageProcessor,
    SamModel,
    SamProcessor,
)


@pytest.fixture(scope="session")
def tiny_owl() -> tuple[Owlv2ForObjectDetection, Owlv2Processor]:
    return make_tiny_owl()


@pytest.fixture(scope="session")
def tiny_sam() -> tuple[SamModel, SamProcessor]:
    config = SamConfig(
        vision_config=dict(
            hidden_size=32,
            num_hidden_layers=2,
            num_attention_heads=2,
            mlp_dim=37,
            image_size=SIZE,
            patch_size=16,
            output_channels=16,
            global_attn_indexes=[1],
            window_size=2,
            num_pos_feats=8,
        ),
        prompt_encoder_config=dict(hidden_size=16, image_size=SIZE, patch_size=16, mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=16, mlp_dim=32, num_attention_heads=2, iou_head_hidden_dim=16),
    )
    torch.manual_seed(0)
    image_processor = SamImageProcessor(size={"longest_edge": SIZE}, pad_size={"height": SIZE, "width": SIZE})
    return SamModel(config).eval(), SamProcessor(image_processor)
