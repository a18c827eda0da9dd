"""emma-viz: markers land on the known pixels, files have the right frames and sizes, real sample renders."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image

from lerobot_emma.convert import BuildConfig, build
from lerobot_emma.viz import EpisodeView, contact_sheet, render_episode, render_frame, segment_colour
from lerobot_emma.viz.cli import main

SIZE = 256


def synthetic_view(length: int = 8) -> EpisodeView:
    """A grey episode with two segments and a gripper moving along a known diagonal."""
    t = np.arange(length)
    segments = (t >= 4).astype(int)
    lookahead = np.where(segments == 0, 4, length)  # the last segment's target is past the end
    gripper_px = np.column_stack([0.2 + t * 0.05, 0.3 + t * 0.05]).astype(np.float32)
    return EpisodeView(
        task="put the carrot on the plate",
        frames=np.full((length, 64, 64, 3), 90, dtype=np.uint8),
        states=np.column_stack([t * 0.01, t * 0.0, 0.1 - t * 0.005, np.zeros((length, 3)), 1 - segments]),
        actions=np.column_stack([np.full((length, 3), 0.01), np.zeros((length, 3)), 1 - segments]),
        segment_ids=segments,
        lookahead=lookahead,
        motion_plans=["move forward 10 steps; ..."] * length,
        subtasks=["reach the carrot"] * 4 + ["grasp the carrot"] * (length - 4),
        reasons=["the gripper is open and moving toward the carrot"] * length,
        gripper_px=gripper_px,
        lookahead_px=np.where(
            (lookahead < length)[:, None], gripper_px[np.minimum(lookahead, length - 1)], 0.9
        ),
    )


def test_current_gripper_dot_is_drawn_at_the_known_pixel_in_the_segment_colour():
    view = synthetic_view()
    for t in (1, 6):
        frame = np.asarray(render_frame(view, t, SIZE))
        x, y = (view.gripper_px[t] * SIZE).round().astype(int)
        assert tuple(frame[y, x]) == segment_colour(int(view.segment_ids[t]))
        far = (view.gripper_px[t] * SIZE + [40, -40]).round().astype(int)  # well away from every marker
        assert tuple(frame[far[1], far[0]]) == (90, 90, 90)


def test_the_look_ahead_ring_is_drawn_at_the_look_ahead_column_even_past_the_last_frame():
    view = synthetic_view()
    assert view.lookahead[6] == len(view)  # the target frame is not in the episode; its pixel is
    frame = np.asarray(render_frame(view, 6, SIZE))
    x, y = (view.lookahead_px[6] * SIZE).round().astype(int)
    ring = frame[y - 1 : y + 2, x + 2 : x + 6]  # the ring's right edge (radius 5), past the arrow
    assert (ring == 255).all(axis=-1).any()


def test_unknown_gripper_pixels_draw_no_marker_but_say_so():
    view = synthetic_view()
    unknown = np.full_like(view.gripper_px, np.nan)
    blank = EpisodeView(**{**view.__dict__, "gripper_px": unknown, "lookahead_px": unknown})
    frame = np.asarray(render_frame(blank, 2, SIZE))
    assert (frame[40:SIZE, :] == 90).all()  # the image below the segment chip is untouched
    assert frame.shape[0] > SIZE  # the caption band


def test_episode_frames_share_one_even_size_and_the_sheet_has_a_cell_per_segment():
    frames = render_episode(synthetic_view(), SIZE)
    assert len(frames) == 8 and len({f.size for f in frames}) == 1
    width, height = frames[0].size
    assert width == SIZE and height % 2 == 0 and height > SIZE
    sheet = contact_sheet(synthetic_view(), thumb=100)
    assert sheet.width == 2 * 100


@pytest.fixture(scope="module")
def sample_dataset(bridge_rlds_sample: Path, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("viz") / "ds"
    build(BuildConfig(data_dir=bridge_rlds_sample, root=root, limit=6, use_videos=False))
    return root


def test_cli_renders_a_real_episode_as_video_and_contact_sheet(sample_dataset: Path, tmp_path: Path):
    out = tmp_path / "episode.mp4"
    assert main(["episode", "--dataset", str(sample_dataset), "--episode", "5", "--out", str(out)]) == 0
    with av.open(str(out)) as container:
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
    assert len(frames) == 10 and frames[0].shape[1] == 384
    assert Image.open(tmp_path / "episode_contact_sheet.png").width > 0


def test_cli_writes_png_frames_and_a_segment_plot(sample_dataset: Path, tmp_path: Path):
    assert (
        main(["episode", "--dataset", str(sample_dataset), "--episode", "0", "--out", str(tmp_path / "f")])
        == 0
    )
    assert len(list((tmp_path / "f").glob("frame_*.png"))) == 10
    plot = tmp_path / "plot.png"
    assert main(["segments", "--dataset", str(sample_dataset), "--episode", "0", "--out", str(plot)]) == 0
    assert Image.open(plot).size == (800, 1000)


def test_cli_names_bad_arguments(sample_dataset: Path, tmp_path: Path, capsys):
    assert main(["episode", "--dataset", str(sample_dataset), "--episode", "99", "--out", str(tmp_path)]) == 2
    assert "episode 99 out of range" in capsys.readouterr().err
    assert main(["segments", "--dataset", str(tmp_path), "--out", str(tmp_path / "p.png")]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err
