"""Prompt strings and their exact ids, with raw SentencePiece as the oracle (the 29871 subtlety)."""

from __future__ import annotations

from pathlib import Path

import pytest

from lerobot_emma.reasoning import (
    ActionTokenizer,
    ecot_prompt,
    emma_x_prompt,
    emma_x_prompt_ids,
    encode_prompt,
    openvla_prompt,
    openvla_prompt_ids,
)

# reference/openvla.md §9: SentencePiece ids with BOS prepended.
GOLDEN = [
    1,
    512,
    29901,
    1724,
    3158,
    881,
    278,
    19964,
    2125,
    304,
    5839,
    701,
    278,
    18002,
    29973,
    13,
    3744,
    29901,
]
EMMA_X_TEXT = (
    "In: What action should the robot take to achieve the instruction\nINSTRUCTION: \nput carrot on plate\n"
    "CURRENT GRIPPER: [105, 74]\nOut:"
)


@pytest.fixture(scope="module")
def tokenizer(llama2_tokenizer_model: Path):
    from lerobot_emma.model.tokenization import load_llama2_tokenizer

    return load_llama2_tokenizer(llama2_tokenizer_model)


@pytest.fixture(scope="module")
def sentencepiece(llama2_tokenizer_model: Path):
    spm = pytest.importorskip("sentencepiece")
    return spm.SentencePieceProcessor(model_file=str(llama2_tokenizer_model))


def test_openvla_prompt_string():
    assert (
        openvla_prompt("Pick up the Cup") == "In: What action should the robot take to pick up the cup?\nOut:"
    )
    assert openvla_prompt("  put the spoon in the pot ") == (
        "In: What action should the robot take to   put the spoon in the pot ?\nOut:"
    )  # as the reference: only the whole message is stripped


def test_emma_x_prompt_string_keeps_the_space_after_instruction_and_the_case():
    assert emma_x_prompt("put carrot on plate", [105, 74]) == EMMA_X_TEXT
    assert emma_x_prompt("Put Carrot", (-9, -3)).endswith("\nPut Carrot\nCURRENT GRIPPER: [-9, -3]\nOut:")


def test_emma_x_gripper_must_be_two_ints():
    for bad in ([105], [105.0, 74.0], [True, 3], "ab"):
        with pytest.raises(ValueError, match="two ints"):
            emma_x_prompt("x", bad)


def test_ecot_prompt_string():
    assert ecot_prompt("Put Carrot").endswith(
        "questions. USER: What action should the robot take to put carrot? ASSISTANT: TASK:"
    )


def test_openvla_ids_are_the_golden_ids_plus_29871(tokenizer, sentencepiece):
    ids = openvla_prompt_ids(tokenizer, "pick up the cup")
    assert ids == [*GOLDEN, 29871]
    assert ids[:-1] == [1, *sentencepiece.encode(openvla_prompt("pick up the cup"))]
    # the training text `...Out: ` + actions puts the lone space there, which is why it is appended
    assert sentencepiece.encode(openvla_prompt("pick up the cup") + " ")[-3:] == [3744, 29901, 29871]


def test_29871_is_not_appended_twice(tokenizer):
    ids = encode_prompt(tokenizer, "In: x\nOut: ", append_space_token=True)
    assert ids[-2:] == [29901, 29871] and ids.count(29871) == 1


def test_emma_x_ids_end_at_the_colon(tokenizer, sentencepiece):
    ids = emma_x_prompt_ids(tokenizer, "put carrot on plate", [105, 74])
    assert ids == [1, *sentencepiece.encode(EMMA_X_TEXT)]
    assert ids[-2:] == [3744, 29901] and 29871 not in ids[-3:]
    # in training the space after `Out:` merges into the answer's first piece
    prompt_length = len(sentencepiece.encode(EMMA_X_TEXT))
    answer = sentencepiece.encode(EMMA_X_TEXT + " REASONING: x", out_type=str)
    assert answer[prompt_length - 1 : prompt_length + 1] == [":", "▁RE"]


def test_emma_x_gripper_digits_are_single_pieces(sentencepiece):
    pieces = sentencepiece.encode("CURRENT GRIPPER: [105, 74]", out_type=str)
    assert pieces == [
        "▁C",
        "UR",
        "RENT",
        "▁G",
        "RI",
        "P",
        "PER",
        ":",
        "▁[",
        "1",
        "0",
        "5",
        ",",
        "▁",
        "7",
        "4",
        "]",
    ]


def test_prompts_for_many_instructions_match_sentencepiece(tokenizer, sentencepiece):
    instructions = [
        "put the spoon in the pot",
        "Move the yellow cloth to the left side of the table.",
        "open the drawer, then close it!",
        "place the 2 blocks on top of each other",
        "stack the cups\nfrom left to right",
    ]
    for instruction in instructions:
        for text in (openvla_prompt(instruction), emma_x_prompt(instruction, [12, 200])):
            assert encode_prompt(tokenizer, text, append_space_token=False) == [
                1,
                *sentencepiece.encode(text),
            ]


def test_action_ids_are_the_last_256_sentencepiece_pieces(tokenizer, sentencepiece):
    action = ActionTokenizer(vocab_size=tokenizer.vocab_size)
    assert tokenizer.vocab_size == sentencepiece.get_piece_size() == 32000
    assert action.token_ids().tolist() == list(range(31744, 32000))
    assert tokenizer.convert_ids_to_tokens([31743, 31744, 31999]) == ["ʎ", "忠", "给"]
    assert [sentencepiece.id_to_piece(i) for i in (31744, 31999)] == ["忠", "给"]
