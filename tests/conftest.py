"""Shared fixtures. Tests that need `../shared` skip, with the path and variable named, when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot_emma.utils.paths import shared_dir as _shared_dir


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data not found at {path} (set EMMA_SHARED)")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _require(_shared_dir())


@pytest.fixture(scope="session")
def bridge_rlds_sample(shared_dir: Path) -> Path:
    """Folder holding `dataset_info.json`, `features.json` and the train TFRecord shard."""
    return _require(shared_dir / "data" / "bridge_rlds_sample" / "1.0.0")


@pytest.fixture(scope="session")
def llama2_tokenizer_model(shared_dir: Path) -> Path:
    return _require(shared_dir / "data" / "llama2_tokenizer" / "tokenizer.model")


@pytest.fixture(scope="session")
def maniskill_assets(shared_dir: Path) -> Path:
    return _require(shared_dir / "data" / "maniskill_bridge_assets")


@pytest.fixture
def hub_file_downloads(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> list[tuple[str, str, str | None]]:
    """Offline stand-in for single-file Hub downloads: `hf_hub_download` records (repo, file, revision)
    and answers `tmp_path / file`; a snapshot download would fail the test."""
    calls: list[tuple[str, str, str | None]] = []

    def fake_hf_hub_download(repo_id: str, filename: str, revision: str | None = None) -> str:
        calls.append((repo_id, filename, revision))
        return str(tmp_path / filename)

    monkeypatch.setattr("lerobot_emma.model.loading.hf_hub_download", fake_hf_hub_download)
    monkeypatch.setattr("lerobot_emma.model.loading.snapshot_download", None)
    return calls
