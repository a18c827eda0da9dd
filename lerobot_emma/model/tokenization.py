"""The Llama-2 tokenizer as OpenVLA uses it, built offline from the SentencePiece `tokenizer.model`.

transformers 5 loads a folder holding `tokenizer.model` as a `LlamaTokenizer` (a tokenizers-backed class;
`LlamaTokenizerFast` is the same class now) that reproduces SentencePiece's ids for OpenVLA's and
Emma-X's prompts, but without BOS by default; `AutoTokenizer` on the same folder drops SentencePiece's
dummy prefix (`In` 797 instead of `▁In` 512). So: `LlamaTokenizer.from_pretrained` with `add_bos_token`,
`<PAD>` added as id 32000 as the reference does, and a self-check on OpenVLA's golden prompt ids.

transformers 5 also departs from SentencePiece on whitespace: it ranks the BPE merges by piece id, so the
whitespace-run pieces (ids 259.., SentencePiece score -1e9, merged last) merge first, and a run of two
spaces becomes `▁▁` + `the` where SentencePiece gives `▁` + `▁the`; and its pre-tokenizer skips the
dummy prefix before a leading space. The model was trained on SentencePiece's pieces (BridgeV2 has
instructions with double spaces), so `load_llama2_tokenizer` re-ranks the merges by SentencePiece's scores
and normalises as SentencePiece does (dummy prefix, spaces to `▁`), matching it on every string tested.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from tokenizers import models, normalizers
from transformers import LlamaTokenizer, PreTrainedTokenizerBase

PAD_TOKEN = "<PAD>"
GOLDEN_PROMPT = "In: What action should the robot take to pick up the cup?\nOut:"
GOLDEN_IDS = [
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
# SentencePiece's ids for a leading space and a run of two spaces (no BOS): where transformers 5 differs.
WHITESPACE_TEXT = " pick up  the cup"
WHITESPACE_IDS = [29871, 5839, 701, 29871, 278, 18002]


def load_llama2_tokenizer(path: str | Path) -> PreTrainedTokenizerBase:
    """From a folder holding `tokenizer.model` (a checkpoint folder, say) or from that file itself."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    if path.is_file() and path.name != "tokenizer.model":
        raise ValueError(f"expected a SentencePiece file named tokenizer.model, got {path}")
    if not (folder / "tokenizer.model").is_file() and not (folder / "tokenizer.json").is_file():
        raise ValueError(f"no tokenizer.model or tokenizer.json in {folder}")
    if (folder / "tokenizer.model").is_file() and importlib.util.find_spec("sentencepiece") is None:
        raise ImportError(
            "reading tokenizer.model needs the sentencepiece package: pip install 'sentencepiece>=0.2'"
        )
    tokenizer = LlamaTokenizer.from_pretrained(str(folder), add_bos_token=True, padding_side="right")
    if (folder / "tokenizer.model").is_file():
        match_sentencepiece(tokenizer, folder / "tokenizer.model")
    if tokenizer.pad_token is None:
        tokenizer.add_special_tokens({"pad_token": PAD_TOKEN})
    check_llama2_tokenizer(tokenizer)
    return tokenizer


def match_sentencepiece(tokenizer: PreTrainedTokenizerBase, model_file: Path) -> None:
    """Make the tokenizers backend encode as SentencePiece's BPE does: merges ranked by the merged piece's
    score (ties keep their order), the dummy prefix always, every space as `▁`, no pre-splitting."""
    import sentencepiece

    processor = sentencepiece.SentencePieceProcessor(model_file=str(model_file))
    backend = tokenizer.backend_tokenizer
    state = json.loads(backend.to_str())["model"]
    if state["type"] != "BPE":
        raise ValueError(f"expected a BPE tokenizer built from {model_file}, got {state['type']}")
    vocab = state["vocab"]
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in state["merges"]]
    merges.sort(key=lambda pair: -processor.get_score(vocab[pair[0] + pair[1]]))
    backend.model = models.BPE(
        vocab=vocab,
        merges=merges,
        unk_token=state["unk_token"],
        fuse_unk=state["fuse_unk"],
        byte_fallback=state["byte_fallback"],
    )
    backend.normalizer = normalizers.Sequence([normalizers.Prepend("▁"), normalizers.Replace(" ", "▁")])
    backend.pre_tokenizer = None


def check_llama2_tokenizer(tokenizer: PreTrainedTokenizerBase) -> None:
    """Raise unless the tokenizer gives OpenVLA's ids: golden prompt, BOS/EOS, `<PAD>` = 32000."""
    ids = tokenizer(GOLDEN_PROMPT)["input_ids"]
    if ids != GOLDEN_IDS:
        raise ValueError(
            f"tokenizer does not reproduce OpenVLA's prompt ids:\n  got      {ids}\n  expected {GOLDEN_IDS}"
        )
    ids = tokenizer(WHITESPACE_TEXT, add_special_tokens=False)["input_ids"]
    if ids != WHITESPACE_IDS:
        raise ValueError(
            f"tokenizer does not split whitespace as SentencePiece does ({WHITESPACE_TEXT!r}):\n"
            f"  got      {ids}\n  expected {WHITESPACE_IDS}"
        )
    if (tokenizer.bos_token_id, tokenizer.eos_token_id, tokenizer.pad_token_id) != (1, 2, 32000):
        raise ValueError(
            f"expected BOS/EOS/PAD = 1/2/32000, got {tokenizer.bos_token_id}/{tokenizer.eos_token_id}/"
            f"{tokenizer.pad_token_id}"
        )
