"""ECoT's gripper track (`../shared/reference/ecot.md` §3.2) on hand-worked tracks: the fill copies the
nearest detected frame's pixel and state (a tie goes to the next), scikit-learn's RANSAC drops outliers,
a single detection fills every frame, and where ECoT's code fails the track is unknown."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_emma.gripper.ecot_track import ecot_track, nearest_detected

NAN = np.nan


def _line(count: int) -> tuple[np.ndarray, np.ndarray]:
    """States on a diagonal through the workspace, 1 cm apart, and their pixels under u = 1000 x + 0.5,
    v = 2000 y + 100.5 (exactly affine; the .5 keeps truncation away from float rounding)."""
    t = np.arange(count, dtype=np.float64)
    xyz = np.column_stack([0.2 + 0.01 * t, 0.01 * t, 0.1 + 0.005 * t]).astype(np.float32)
    pixels = np.column_stack([1000 * xyz[:, 0] + 0.5, 2000 * xyz[:, 1] + 100.5])
    return xyz, pixels


def test_nearest_detected_frame_ties_go_to_the_next():
    found = np.array([False, True, False, False, True, False])
    # frame 0 -> 1; 2 is 1 from frame 1 and 2 from frame 4 -> 1; 3 -> 4; 5 -> 4
    assert nearest_detected(found).tolist() == [1, 1, 1, 4, 4, 4]
    assert nearest_detected(np.array([True, False, True])).tolist() == [0, 2, 2]  # a tie: the next
    assert nearest_detected(np.zeros(3, bool)).tolist() == [-1, -1, -1]


def test_a_missed_frame_gets_its_neighbours_pixel_not_its_own_states():
    xyz, pixels = _line(8)
    pixels[[2, 5]] = NAN  # frame 2 is as near 1 as 3, so it takes 3; frame 5 likewise takes 6
    track = ecot_track(xyz, pixels)
    # pixels on the line: u = 200 + 10 t + 0.5, v = 20 t + 100.5, truncated
    truth = [[200 + 10 * t, 100 + 20 * t] for t in range(8)]
    expected = [truth[t] for t in (0, 1, 3, 3, 4, 6, 6, 7)]
    assert track.pixels.tolist() == expected
    assert "6/8 frames detected, 2 filled" in track.note


def test_ransac_leaves_an_outlier_out_of_the_fit():
    xyz, pixels = _line(10)
    pixels[4] += (80.0, -60.0)  # a detection on the wrong thing
    track = ecot_track(xyz, pixels)
    assert track.pixels[4].tolist() == [240, 180]  # the line's pixel, not the detection's
    assert track.pixels.tolist() == [[200 + 10 * t, 100 + 20 * t] for t in range(10)]


def test_a_single_detection_fills_every_frame_even_the_last_one():
    xyz, _ = _line(6)
    for frame in (2, 5):  # ECoT itself fails when only the last frame is found; here it fills too
        pixels = np.full((6, 2), NAN)
        pixels[frame] = (120.7, 85.2)
        assert ecot_track(xyz, pixels).pixels.tolist() == [[120, 85]] * 6


def test_where_ecot_fails_the_track_is_unknown_and_says_why():
    xyz, pixels = _line(6)
    none = ecot_track(xyz, np.full((6, 2), NAN))
    assert none.pixels is None and "no frame detected" in none.note
    short = ecot_track(xyz[:4], pixels[:4])
    assert short.pixels is None and "needs 5" in short.note
    with pytest.raises(ValueError, match=r"\(T, 3\)"):
        ecot_track(xyz[:, :2], pixels)
