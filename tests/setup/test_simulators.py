"""`emma-sim-setup`'s ManiSkill assets: where they are taken from, and ManiSkill's downloader where they are
missing (tested up to the download call: nothing can be downloaded here)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from lerobot_emma.setup import simulators
from lerobot_emma.setup.system_packages import SetupError


def _complete(folder: Path) -> Path:
    for check in simulators.ASSET_CHECKS:
        (folder / check).parent.mkdir(parents=True, exist_ok=True)
        (folder / check).touch()
    return folder


def test_a_named_folder_wins_then_the_environment_then_a_complete_shared_folder(tmp_path, monkeypatch):
    shared = _complete(tmp_path / "shared" / "data" / "maniskill_bridge_assets")
    monkeypatch.setenv("EMMA_SHARED", str(tmp_path / "shared"))
    monkeypatch.delenv("MS_ASSET_DIR", raising=False)
    assert simulators.choose_asset_dir(None) == shared
    monkeypatch.setenv("MS_ASSET_DIR", str(tmp_path / "from_env"))
    assert simulators.choose_asset_dir(None) == tmp_path / "from_env"
    assert simulators.choose_asset_dir(tmp_path / "flag") == tmp_path / "flag"


def test_an_incomplete_shared_folder_is_never_downloaded_into(tmp_path, monkeypatch):
    (tmp_path / "shared" / "data" / "maniskill_bridge_assets" / "data" / "robots").mkdir(parents=True)
    monkeypatch.setenv("EMMA_SHARED", str(tmp_path / "shared"))
    monkeypatch.delenv("MS_ASSET_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert simulators.choose_asset_dir(None) == tmp_path / "home" / ".maniskill"  # ManiSkill's default


def test_missing_assets_go_to_maniskills_downloader_with_the_folder(tmp_path, monkeypatch):
    calls = []

    def download(command, **kwargs):
        calls.append((command, kwargs["env"]["MS_ASSET_DIR"]))
        if command[-2] == simulators.ASSET_IDS[-1]:  # the last download completes the folder
            _complete(tmp_path)

    monkeypatch.setattr(simulators, "run", download)
    simulators.ensure_assets(tmp_path)
    module = [sys.executable, "-m", "mani_skill.utils.download_asset"]
    assert calls == [([*module, uid, "-y"], str(tmp_path)) for uid in ("widowx250s", "bridge_v2_real2sim")]
    calls.clear()
    simulators.ensure_assets(tmp_path)  # complete now: nothing to download
    assert calls == []


def test_a_failed_download_names_the_flag_that_avoids_it(tmp_path, monkeypatch):
    def offline(command, **kwargs):
        raise SetupError("`download_asset widowx250s` failed (1): no network")

    monkeypatch.setattr(simulators, "run", offline)
    with pytest.raises(SetupError, match="--asset-dir"):
        simulators.ensure_assets(tmp_path)
