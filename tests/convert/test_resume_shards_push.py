"""Builder robustness: resume after `kill -9`, independent shards merged back, the Hub push boundary."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from huggingface_hub import DatasetCard, HfApi
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_emma import schema
from lerobot_emma.bridge import read_rlds
from lerobot_emma.convert import BuildConfig, build, merge, read_report
from lerobot_emma.convert.cli import main

REPO = "local/bridge_emma"


def _states_by_key(root: Path) -> dict[str, np.ndarray]:
    dataset = LeRobotDataset(REPO, root=root)
    table = dataset.hf_dataset.with_format("numpy")
    keys = [
        f"{f}|{e}" for f, e in zip(table[schema.SOURCE_FILE], table[schema.SOURCE_EPISODE_ID], strict=True)
    ]
    states = np.stack(table[schema.STATE])
    return {key: states[[i for i, k in enumerate(keys) if k == key]] for key in dict.fromkeys(keys)}


@pytest.fixture(scope="module")
def expected(bridge_rlds_sample: Path) -> dict[str, np.ndarray]:
    return {episode.key: episode.states for episode in read_rlds(bridge_rlds_sample, decode_images=False)}


def _assert_same_episodes(root: Path, expected: dict[str, np.ndarray]) -> None:
    found = _states_by_key(root)
    assert list(found) == list(expected) or sorted(found) == sorted(expected)
    assert len(found) == len(expected) == LeRobotDataset(REPO, root=root).meta.total_episodes
    for key, states in expected.items():
        np.testing.assert_array_equal(found[key], states)


def test_resume_after_kill_9_neither_loses_nor_duplicates(bridge_rlds_sample: Path, tmp_path: Path, expected):
    root = tmp_path / "ds"
    args = [
        f"--data_dir={bridge_rlds_sample}",
        f"--root={root}",
        "--use_videos=false",
        "--episodes_per_part=1",
    ]
    process = subprocess.Popen(
        [sys.executable, "-m", "lerobot_emma.convert.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    parts = root.with_name("ds.parts")
    deadline = time.monotonic() + 120
    while len(list(parts.glob("part-*[0-9]"))) < 3:
        assert process.poll() is None, "the build ended before it could be killed"
        assert time.monotonic() < deadline, "no part committed within 2 minutes"
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (root / "emma_build_report.json").exists()  # killed before the end
    assert main([*args, "--resume=true"]) == 0
    _assert_same_episodes(root, expected)
    assert read_report(root)["converted"] == 25
    assert not parts.exists() and not list(tmp_path.glob("*.partial"))


class _Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs."""


def test_a_run_killed_while_deleting_its_parts_is_finished_by_rerunning(
    bridge_rlds_sample: Path, tmp_path: Path, monkeypatch
):
    """The parts are deleted file by file once merged: a kill midway must not leave a part that lost
    its manifest where a rerun reads the finished parts."""
    root = tmp_path / "ds"
    config = BuildConfig(
        data_dir=bridge_rlds_sample, root=root, limit=2, use_videos=False, episodes_per_part=1
    )
    delete = shutil.rmtree

    def killed_midway(path, *args, **kwargs):
        if Path(path).name.startswith("ds.parts") and Path(path).exists():
            next(Path(path).glob("part-*/emma_part.json")).unlink()  # the first file gone, then the kill
            raise _Killed
        delete(path, *args, **kwargs)

    monkeypatch.setattr(shutil, "rmtree", killed_midway)
    with pytest.raises(_Killed):
        build(config)
    monkeypatch.setattr(shutil, "rmtree", delete)
    assert build(replace(config, resume=True)).converted == 2
    assert read_report(root)["converted"] == 2 and LeRobotDataset(REPO, root=root).meta.total_episodes == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no parts, nothing left half deleted


def test_shards_are_independent_and_merge_back(bridge_rlds_sample: Path, tmp_path: Path, expected):
    root = tmp_path / "shards"
    for index in range(2):
        config = BuildConfig(
            data_dir=bridge_rlds_sample, root=root, use_videos=False, num_shards=2, shard_index=index
        )
        summary = build(config)
        assert summary.root == root / f"shard-{index:05d}-of-00002"
        assert summary.converted in (12, 13)
    merged = merge(sorted(root.glob("shard-*")), tmp_path / "merged", REPO)
    assert merged.converted == 25
    _assert_same_episodes(tmp_path / "merged", expected)
    row = LeRobotDataset(REPO, root=tmp_path / "merged")[0]
    assert np.isnan(row[schema.GRIPPER_PX].numpy()).all()  # NaN survives LeRobot's aggregation twice
    assert {r["style"] for r in row["language_persistent"]} == {"motion", "subtask", "plan"}


def test_push_goes_through_lerobot_with_our_card(bridge_rlds_sample: Path, tmp_path: Path, monkeypatch):
    calls: dict[str, dict] = {}

    def record(name):
        def fake(self, *args, **kwargs):
            calls[name] = kwargs

        return fake

    for method in ("create_repo", "upload_folder", "create_tag", "delete_tag", "create_branch"):
        monkeypatch.setattr(HfApi, method, record(method))
    monkeypatch.setattr(
        DatasetCard, "push_to_hub", lambda self, **kwargs: calls.setdefault("card", {"text": str(self)})
    )
    root = tmp_path / "ds"
    build(
        BuildConfig(
            data_dir=bridge_rlds_sample, root=root, repo_id="me/bridge_emma", limit=1, push_to_hub=True
        )
    )
    assert (
        calls["create_repo"]["repo_id"] == "me/bridge_emma" and calls["create_repo"]["repo_type"] == "dataset"
    )
    assert Path(calls["upload_folder"]["folder_path"]) == root
    assert "observation.emma.motion_plan" in calls["card"]["text"] and "cc-by-4.0" in calls["card"]["text"]
