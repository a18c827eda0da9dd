"""Text-side pieces of the policy: OpenVLA's action tokenizer, BOUNDS_Q99 normalisation, prompt builders.

numpy only at import (torch tensors are accepted where noted); the tokenizer itself lives in
`lerobot_emma.model.tokenization`.
"""

from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer
from lerobot_emma.reasoning.cot import (
    COT_FORMATS,
    Ablations,
    CotFields,
    ParsedReasoning,
    TargetIds,
    bins_to_ids,
    ids_to_bins,
)
from lerobot_emma.reasoning.normalization import BoundsQ99
from lerobot_emma.reasoning.parse import parse_generated, parse_text
from lerobot_emma.reasoning.prompts import (
    SPACE_PIECE,
    ecot_prompt,
    emma_x_prompt,
    emma_x_prompt_ids,
    encode_prompt,
    openvla_prompt,
    openvla_prompt_ids,
    pure_prompt,
)
from lerobot_emma.reasoning.targets import action_prefix_ids, build_target, target_text

__all__ = [
    "COT_FORMATS",
    "SPACE_PIECE",
    "Ablations",
    "ActionTokenizer",
    "BoundsQ99",
    "CotFields",
    "ParsedReasoning",
    "TargetIds",
    "action_prefix_ids",
    "bins_to_ids",
    "build_target",
    "ecot_prompt",
    "emma_x_prompt",
    "emma_x_prompt_ids",
    "encode_prompt",
    "ids_to_bins",
    "openvla_prompt",
    "openvla_prompt_ids",
    "parse_generated",
    "parse_text",
    "pure_prompt",
    "target_text",
]
