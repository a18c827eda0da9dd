"""LeRobot's own dataset tools on a dataset we build: the viewer (through `emma-viz lerobot`) and the info
operation of `lerobot-edit-dataset`."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_emma.convert import BuildConfig, build

REPO_ID = "local/viewer_sample"
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def video_dataset(bridge_rlds_sample: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two real episodes, with videos (so the viewer decodes them with LeRobot's default decoder)."""
    root = tmp_path_factory.mktemp("viewer") / "ds"
    build(BuildConfig(data_dir=bridge_rlds_sample, root=root, repo_id=REPO_ID, limit=2))
    return root


def run_tool(*command: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    return subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)


def test_lerobot_viewer_records_every_frame_of_an_episode(video_dataset: Path, tmp_path: Path):
    rerun = pytest.importorskip("rerun", reason="the viewer needs the `viz` extra: pip install -e .[viz]")
    result = run_tool(
        str(BIN / "emma-viz"), "lerobot", f"--repo-id={REPO_ID}", f"--root={video_dataset}",
        "--episode-index=1", "--save=1", f"--output-dir={tmp_path}", "--num-workers=0",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    recording = tmp_path / "local_viewer_sample_episode_1.rrd"
    store = rerun.experimental.RrdReader(str(recording)).store()
    entities = {column.entity_path for column in store.schema().component_columns()}
    assert {"/observation.images.image_0", "/action", "/state"} <= entities
    # One summary line per chunk; how rerun's batcher splits the rows into chunks varies from run to run.
    rows = re.findall(r"^/observation\.images\.image_0 rows=(\d+)", store.summary(), flags=re.MULTILINE)
    assert sum(map(int, rows)) == 10  # the episode's 10 frames


def test_lerobot_dataset_info_reads_our_dataset(video_dataset: Path):
    result = run_tool(
        str(BIN / "lerobot-edit-dataset"), f"--repo_id={REPO_ID}", f"--root={video_dataset}",
        "--operation.type=info",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Total episode: 2" in result.stdout and "Total frame(Actual Count): 20(20)" in result.stdout


def test_lerobot_default_video_decoder_reads_our_videos(video_dataset: Path):
    """torchcodec (LeRobot's default, once `make install` brought FFmpeg's libraries) decodes the frames
    pyav decodes."""
    import torch
    from lerobot.datasets import LeRobotDataset

    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401
    except (ImportError, OSError, RuntimeError):
        pytest.skip("torchcodec cannot load FFmpeg's libraries here: `make install` as root installs them")
    key = "observation.images.image_0"
    frames = {}
    for backend in ("torchcodec", "pyav"):
        dataset = LeRobotDataset(REPO_ID, root=video_dataset, video_backend=backend)
        frames[backend] = torch.stack([dataset[i][key] for i in (0, 7, 13)])
    assert frames["torchcodec"].shape == frames["pyav"].shape
    difference = (frames["torchcodec"] - frames["pyav"]).abs().max()
    assert difference < 2 / 255  # the same decoded pixels, up to rounding
