"""Fixtures for the builder tests: writable copies of the real sample, damaged in chosen ways."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from lerobot_emma.bridge.tfrecord import frame_record, iter_records

SHARD = "bridge_dataset-train.tfrecord-00000-of-00001"


@pytest.fixture
def sample_copy(bridge_rlds_sample: Path, tmp_path: Path) -> Path:
    target = tmp_path / "rlds"
    target.mkdir()
    for item in bridge_rlds_sample.iterdir():
        shutil.copyfile(item, target / item.name)
    return target


@pytest.fixture
def rewrite_sample(sample_copy: Path) -> Callable[[dict[int, Callable]], Path]:
    """Rewrite the sample shard with record i replaced by edits[i](record bytes) -> record bytes."""

    def rewrite(edits: dict[int, Callable[[bytes], bytes]]) -> Path:
        shard = sample_copy / SHARD
        records = list(iter_records(shard))
        shard.write_bytes(b"".join(frame_record(edits.get(i, lambda r: r)(r)) for i, r in enumerate(records)))
        return sample_copy

    return rewrite
