"""Building the Llama-2 tokenizer offline from `tokenizer.model`, as OpenVLA uses it."""

from __future__ import annotations

import random
import shutil
from pathlib import Path

import pytest
from transformers import AutoTokenizer

from lerobot_emma.model.tokenization import (
    GOLDEN_IDS,
    GOLDEN_PROMPT,
    check_llama2_tokenizer,
    load_llama2_tokenizer,
)


@pytest.fixture(scope="module")
def tokenizer(llama2_tokenizer_model: Path):
    return load_llama2_tokenizer(llama2_tokenizer_model)


def test_golden_ids_bos_and_pad(tokenizer):
    assert tokenizer(GOLDEN_PROMPT)["input_ids"] == GOLDEN_IDS
    assert (tokenizer.bos_token_id, tokenizer.eos_token_id, tokenizer.pad_token_id) == (1, 2, 32000)
    assert tokenizer.pad_token == "<PAD>" and len(tokenizer) == 32001 and tokenizer.vocab_size == 32000


def test_loads_from_the_file_or_its_folder(llama2_tokenizer_model: Path, tmp_path: Path):
    shutil.copy(llama2_tokenizer_model, tmp_path / "tokenizer.model")
    assert load_llama2_tokenizer(tmp_path)(GOLDEN_PROMPT)["input_ids"] == GOLDEN_IDS


def test_bad_paths_are_refused(tmp_path: Path, llama2_tokenizer_model: Path):
    with pytest.raises(ValueError, match=r"no tokenizer\.model"):
        load_llama2_tokenizer(tmp_path)
    renamed = tmp_path / "llama.model"
    shutil.copy(llama2_tokenizer_model, renamed)
    with pytest.raises(ValueError, match=r"named tokenizer\.model"):
        load_llama2_tokenizer(renamed)


def test_the_self_check_catches_autotokenizers_missing_dummy_prefix(llama2_tokenizer_model: Path):
    auto = AutoTokenizer.from_pretrained(str(llama2_tokenizer_model.parent))
    auto.add_special_tokens({"pad_token": "<PAD>"})
    with pytest.raises(ValueError, match="does not reproduce"):
        check_llama2_tokenizer(auto)


WHITESPACE_CASES = [
    "put  the cup",  # transformers 5 alone: ▁put ▁▁ the ▁cup
    " leading space",  # ... and ▁leading without the dummy prefix
    "  two leading",
    "trailing ",
    "trailing   ",
    "a   b",
    "a    b",
    "   ",
    " ",
    "",
    "line\nbreak",
    "two\n\nbreaks \n  indented",
    "\nleading newline",
    "tab\tand  spaces\t",
    "Put the eggplant  in the pot.",
    "move  the   spoon    to the  towel  ",
]


@pytest.mark.parametrize("text", WHITESPACE_CASES)
def test_whitespace_encodes_as_sentencepiece_does(tokenizer, llama2_tokenizer_model: Path, text: str):
    spm = pytest.importorskip("sentencepiece")
    sp = spm.SentencePieceProcessor(model_file=str(llama2_tokenizer_model))
    assert tokenizer(text, add_special_tokens=False)["input_ids"] == sp.encode(text)
    assert tokenizer.decode(tokenizer(text)["input_ids"], skip_special_tokens=True) == text


def test_random_whitespace_mixes_encode_as_sentencepiece_does(tokenizer, llama2_tokenizer_model: Path):
    spm = pytest.importorskip("sentencepiece")
    sp = spm.SentencePieceProcessor(model_file=str(llama2_tokenizer_model))
    rng = random.Random(0)
    words = ["put", "the", "carrot", "on", "plate", "Move", "é", "☃", "x", "12", "-3", ",", "[", "]", ":"]
    gaps = ["", " ", "  ", "   ", "    ", "\n", "\n\n", " \n", "\t", "  \n "]
    texts = [
        "".join(rng.choice(gaps) + rng.choice(words) for _ in range(rng.randint(1, 8))) for _ in range(500)
    ]
    assert [t for t in texts if tokenizer(t, add_special_tokens=False)["input_ids"] != sp.encode(t)] == []


def test_the_self_check_catches_hf_whitespace_merges(llama2_tokenizer_model: Path):
    """transformers 5's own build of tokenizer.model (merges by piece id) is refused."""
    from transformers import LlamaTokenizer

    hf = LlamaTokenizer.from_pretrained(str(llama2_tokenizer_model.parent), add_bos_token=True)
    hf.add_special_tokens({"pad_token": "<PAD>"})
    with pytest.raises(ValueError, match="whitespace"):
        check_llama2_tokenizer(hf)


def test_a_missing_sentencepiece_is_named(llama2_tokenizer_model: Path, monkeypatch):
    monkeypatch.setattr("importlib.util.find_spec", lambda name: None)
    with pytest.raises(ImportError, match="sentencepiece"):
        load_llama2_tokenizer(llama2_tokenizer_model)
