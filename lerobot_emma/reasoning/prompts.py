"""Prompt strings of OpenVLA, Emma-X and ECoT, and their exact token ids.

Both OpenVLA-style prompts come from Prismatic's `PurePromptBuilder`: the user message is stripped and
wrapped as `In: {message}\\nOut: `, and the inference prompt drops the trailing space (`...\\nOut:`).

The trailing space is where the two models differ (the "29871 subtlety"):

- OpenVLA trains on `Out: ` + action characters, which tokenises as `:` 29901, `▁` 29871, actions. Its
  inference appends 29871 to a prompt that does not already end with it, so the first action is
  predicted from the context it was trained on.
- Emma-X trains on `Out: REASONING...`, where the space merges into the first answer piece (`▁RE`); its
  inference appends nothing, the prompt ends at `:`.

Ids are `[BOS] + tokenizer(text, add_special_tokens=False)`, BOS added here rather than trusted to the
tokenizer's `add_bos_token` setting (transformers 5 loads the Llama-2 model file with it off).
"""

from __future__ import annotations

from collections.abc import Sequence
from numbers import Integral
from typing import Protocol

SPACE_PIECE = "▁"  # SentencePiece's lone space; id 29871 in Llama-2

VICUNA_SYSTEM_PROMPT = (
    "A chat between a curious user and an artificial intelligence assistant. "
    "The assistant gives helpful, detailed, and polite answers to the user's questions."
)
EMMA_X_USER_TEMPLATE = (
    "What action should the robot take to achieve the instruction\nINSTRUCTION: \n{instruction}\n"
    "CURRENT GRIPPER: {gripper}\n"
)


class Tokenizer(Protocol):
    """What the id builders need of a (transformers) tokenizer."""

    bos_token_id: int

    def __call__(self, text: str, add_special_tokens: bool = ...) -> object: ...

    def convert_tokens_to_ids(self, token: str) -> int: ...


def pure_prompt(user_message: str) -> str:
    """Prismatic's `PurePromptBuilder` inference prompt for one user turn: `In: {message}\\nOut:`."""
    return f"In: {user_message.replace('<image>', '').strip()}\nOut: ".rstrip()


def openvla_prompt(instruction: str) -> str:
    """`In: What action should the robot take to {instruction}?\\nOut:`, lower-cased as in training."""
    return pure_prompt(f"What action should the robot take to {instruction.lower()}?")


def emma_x_prompt(instruction: str, gripper_2d: Sequence[int]) -> str:
    """Emma-X's CURRENT GRIPPER prompt; `gripper_2d` is the gripper pixel `[x, y]` on the 224 x 224 grid.

    The instruction goes in as given (Emma-X does not lower-case it). Any ints are written as given: the
    release writes off-frame points unclamped (`[-9, -3]`) and an unknown gripper as `[0, 0]` (its
    detector's `(-1, -1)` converted to the grid, `processor_emma.UNKNOWN_ON_GRID`).
    """
    if len(gripper_2d) != 2 or not all(
        isinstance(v, Integral) and not isinstance(v, bool) for v in gripper_2d
    ):
        raise ValueError(f"gripper_2d must be two ints [x, y] on the 224 grid, got {gripper_2d!r}")
    gripper = (
        f"[{int(gripper_2d[0])}, {int(gripper_2d[1])}]"  # Python list formatting, as the release writes it
    )
    return pure_prompt(EMMA_X_USER_TEMPLATE.format(instruction=instruction, gripper=gripper))


def ecot_prompt(instruction: str) -> str:
    """ECoT's Vicuna prompt, ending with the first reasoning tag that the model continues (`TASK:`)."""
    return (
        f"{VICUNA_SYSTEM_PROMPT} USER: What action should the robot take to {instruction.lower()}? "
        "ASSISTANT: TASK:"
    )


def encode_prompt(tokenizer: Tokenizer, prompt: str, append_space_token: bool) -> list[int]:
    """`[BOS] + ids(prompt)`, plus the lone-space id when `append_space_token` and it is not already last."""
    ids = [tokenizer.bos_token_id, *tokenizer(prompt, add_special_tokens=False)["input_ids"]]
    space_id = tokenizer.convert_tokens_to_ids(SPACE_PIECE)
    if append_space_token and ids[-1] != space_id:
        ids.append(space_id)
    return ids


def openvla_prompt_ids(tokenizer: Tokenizer, instruction: str) -> list[int]:
    """OpenVLA inference ids: BOS, the prompt, then 29871 (as `predict_action` appends it)."""
    return encode_prompt(tokenizer, openvla_prompt(instruction), append_space_token=True)


def emma_x_prompt_ids(tokenizer: Tokenizer, instruction: str, gripper_2d: Sequence[int]) -> list[int]:
    """Emma-X inference ids: BOS and the prompt ending at `Out:` (29901), nothing appended."""
    return encode_prompt(tokenizer, emma_x_prompt(instruction, gripper_2d), append_space_token=False)
