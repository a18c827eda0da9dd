"""Checkpoint files in the HF layout: find them (local folder or Hub repo), read and write safetensors shards.

A checkpoint folder holds `config.json` and either `model.safetensors` or `model-0000k-of-0000n.safetensors`
shards listed in `model.safetensors.index.json` (the reference saves bf16 shards of at most 7 GB).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch
from huggingface_hub import hf_hub_download, snapshot_download, split_torch_state_dict_into_shards
from safetensors import safe_open
from safetensors.torch import save_file

INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
HUB_FILES = ["*.json", "*.safetensors", "tokenizer.model"]
# Keys some older exports carry that are caches, not weights (recomputed from the config).
STALE_KEY = re.compile(r"rotary_emb\.inv_freq$")
REPO_ID = re.compile(r"^[\w.-]+/[\w.-]+$")


def _is_hub_id(name_or_path: str | Path) -> bool:
    """False for a local folder, True for an `owner/name` repo id; anything else is refused."""
    path = Path(name_or_path).expanduser()
    if path.is_dir():
        return False
    if path.exists() or not REPO_ID.match(str(name_or_path)):
        raise ValueError(f"{name_or_path!s} is neither a checkpoint folder nor a Hub repo id (owner/name)")
    return True


def resolve_checkpoint(name_or_path: str | Path, revision: str | None = None) -> Path:
    """A local checkpoint folder, or the local snapshot of a Hub repo id (downloaded if needed)."""
    if _is_hub_id(name_or_path):
        return Path(snapshot_download(str(name_or_path), revision=revision, allow_patterns=HUB_FILES))
    return checkpoint_file(name_or_path, "config.json").parent


def checkpoint_file(name_or_path: str | Path, filename: str, revision: str | None = None) -> Path:
    """One file of a checkpoint folder or Hub repo id; from the Hub only that file is downloaded, since
    a snapshot would fetch every weight (14 GB for openvla-7b) to read a config or the tokenizer."""
    if _is_hub_id(name_or_path):
        return Path(hf_hub_download(str(name_or_path), filename, revision=revision))
    file = Path(name_or_path).expanduser() / filename
    if not file.is_file():
        raise ValueError(f"missing {filename} in checkpoint folder {file.parent}")
    return file


def shard_files(folder: Path) -> list[Path]:
    """The safetensors files of a checkpoint folder, in index order."""
    if (folder / INDEX_FILE).is_file():
        weight_map = json.loads((folder / INDEX_FILE).read_text())["weight_map"]
        files = [folder / name for name in dict.fromkeys(weight_map.values())]
    elif (folder / SINGLE_FILE).is_file():
        files = [folder / SINGLE_FILE]
    else:
        present = sorted(p.name for p in folder.iterdir() if p.suffix in (".bin", ".pt", ".safetensors"))
        raise ValueError(f"no {SINGLE_FILE} or {INDEX_FILE} in {folder} (weights found: {present or 'none'})")
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"checkpoint shards missing from {folder}: {missing}")
    return files


def load_safetensors(
    folder: Path, expected: dict[str, tuple[int, ...]], device: str | torch.device, dtype: torch.dtype
) -> dict[str, torch.Tensor]:
    """Read every tensor onto `device` in `dtype`, checking names and shapes against `expected` first."""
    shapes: dict[str, tuple[int, ...]] = {}
    files = shard_files(folder)
    for file in files:
        with safe_open(file, framework="pt") as handle:
            names = handle.keys()
            shapes.update({k: tuple(handle.get_slice(k).get_shape()) for k in names})
    shapes = {k: v for k, v in shapes.items() if not STALE_KEY.search(k)}
    missing, unexpected = sorted(expected.keys() - shapes.keys()), sorted(shapes.keys() - expected.keys())
    wrong = sorted(
        f"{k}: {shapes[k]} != {expected[k]}"
        for k in expected.keys() & shapes.keys()
        if shapes[k] != expected[k]
    )
    if missing or unexpected or wrong:
        raise ValueError(
            f"unknown checkpoint layout in {folder}: {len(missing)} missing keys {missing[:5]}, "
            f"{len(unexpected)} unexpected keys {unexpected[:5]}, {len(wrong)} wrong shapes {wrong[:5]}"
        )
    state_dict: dict[str, torch.Tensor] = {}
    for file in files:
        with safe_open(file, framework="pt", device=str(device)) as handle:
            names = handle.keys()
            state_dict.update({k: handle.get_tensor(k).to(dtype) for k in names if k in expected})
    return state_dict


def save_safetensors(
    state_dict: dict[str, torch.Tensor], folder: Path, max_shard_size: str | int = "7GB"
) -> None:
    """Write shards (plus the index when there is more than one), as `save_pretrained` does."""
    on_meta = [k for k, v in state_dict.items() if v.is_meta]
    if on_meta:
        raise ValueError(f"cannot save tensors on the meta device: {on_meta[:5]}")
    folder.mkdir(parents=True, exist_ok=True)
    for old in [*folder.glob("model*.safetensors"), folder / INDEX_FILE]:  # shards of an earlier save
        old.unlink(missing_ok=True)
    split = split_torch_state_dict_into_shards(state_dict, max_shard_size=max_shard_size)
    for filename, keys in split.filename_to_tensors.items():
        tensors = {k: state_dict[k].detach().contiguous().cpu() for k in keys}
        save_file(tensors, folder / filename, metadata={"format": "pt"})
    if split.is_sharded:
        index = {"metadata": {**split.metadata}, "weight_map": split.tensor_to_filename}
        (folder / INDEX_FILE).write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
