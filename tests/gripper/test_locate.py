"""`locate_gripper(s)` for each method, scene pooling, and the NaN-with-a-note paths a build relies on."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_emma.episode import Episode
from lerobot_emma.gripper import GripperLocatorConfig, locate_gripper, locate_grippers
from lerobot_emma.gripper.detector import Detections, OwlSamDetector
from lerobot_emma.gripper.ecot_track import ecot_track
from lerobot_emma.gripper.synthetic import IMAGE_SIZE, corrupt, perspective_camera, visible_scene


def _episodes(count: int, seed: int, source: str = "scene-a", frames: bool = True):
    """Episodes seen by one pinhole camera, true pixels and corrupted detections (both as fractions)."""
    _, xyzs, truths = visible_scene(seed, perspective_camera, count)
    rng = np.random.default_rng(seed)
    episodes = []
    for i, xyz in enumerate(xyzs):
        states = np.zeros((len(xyz), 7), np.float32)
        states[:, :3] = xyz
        images = {"image_0": np.zeros((len(xyz), IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)} if frames else {}
        episodes.append(Episode("pick", states, np.zeros_like(states), images, source=source, episode_id=i))
    detections = [corrupt(rng, truth) / IMAGE_SIZE for truth in truths]
    return episodes, [truth / IMAGE_SIZE for truth in truths], detections


class ReplayDetector:
    """Gives back prepared detections in call order, as a detector would for each episode's frames."""

    def __init__(self, pixels: list[np.ndarray]) -> None:
        self.pixels = list(pixels)

    def detect(self, frames: np.ndarray) -> Detections:
        pixels = self.pixels.pop(0).astype(np.float32)
        assert len(pixels) == len(frames)
        return Detections(
            pixels, np.full((len(pixels), 4), np.nan, np.float32), np.ones(len(pixels), np.float32)
        )


def test_none_gives_nan():
    episodes, _, _ = _episodes(1, 0)
    track = locate_gripper(episodes[0], config=GripperLocatorConfig(method="none"))
    assert track.pixels.shape == (38, 2) and track.pixels.dtype == np.float32 and np.isnan(track.pixels).all()
    assert not track.detected.any() and track.fit is None and "method=none" in track.note


def test_detector_returns_raw_detections():
    episodes, _, detections = _episodes(1, 1)
    track = locate_gripper(
        episodes[0], config=GripperLocatorConfig(method="detector"), detector=ReplayDetector(detections)
    )
    np.testing.assert_array_equal(track.pixels, detections[0].astype(np.float32))
    np.testing.assert_array_equal(track.detected, np.isfinite(detections[0][:, 0]))
    assert track.fit is None and f"{track.detected.sum()}/38 frames" in track.note


def test_ecot_method_is_ecots_track_in_pixels_of_the_frame_as_fractions():
    """The default method: ECoT's track (`ecot_track`, tested on hand-worked tracks) of the detections in
    pixels of the episode's 256-px frames, back as fractions; every frame known."""
    episodes, truths, detections = _episodes(1, 2)
    track = locate_gripper(episodes[0], detector=ReplayDetector(detections))
    expected = ecot_track(episodes[0].states[:, :3], detections[0] * IMAGE_SIZE).pixels
    np.testing.assert_array_equal(track.pixels * IMAGE_SIZE, expected)
    assert np.isfinite(track.pixels).all() and track.fit is None and track.note.startswith("ecot track:")
    # an affine map under perspective, outliers left out: near the truth, not on it
    assert np.median(np.abs(track.pixels - truths[0]) * IMAGE_SIZE) < 6


@pytest.mark.parametrize("use_detector", [False, True])
def test_projection_scene_fit_gives_every_frame(use_detector):
    episodes, truths, detections = _episodes(3, 2)
    config = GripperLocatorConfig(method="projection", projection="dlt", fit_scope="scene")
    if use_detector:
        tracks = locate_grippers(episodes, config=config, detector=ReplayDetector(detections))
    else:
        tracks = locate_grippers(episodes, config=config, detections=detections)
    assert len({id(track.fit) for track in tracks}) == 1  # one camera, one fit
    for track, truth, found in zip(tracks, truths, detections, strict=True):
        assert track.pixels.dtype == np.float32 and np.isfinite(track.pixels).all()
        assert (track.pixels >= 0).all() and (track.pixels <= 1).all()
        assert np.abs(track.pixels - truth).max() * IMAGE_SIZE < 2.0
        np.testing.assert_array_equal(track.detected, np.isfinite(found[:, 0]))
        assert (
            "dlt projection fit:" in track.note and "px RMSE" in track.note and "on 3 episodes" in track.note
        )


def test_episode_scope_and_sources_split_fits():
    first, _, found_first = _episodes(2, 3, source="scene-a")
    second, _, found_second = _episodes(1, 4, source="scene-b")
    episodes, detections = first + second, found_first + found_second
    scene = locate_grippers(episodes, config=GripperLocatorConfig(method="projection"), detections=detections)
    assert scene[0].fit is scene[1].fit and scene[2].fit is not scene[0].fit
    config = GripperLocatorConfig(method="projection", projection="affine", fit_scope="episode")
    apart = locate_grippers(episodes, config=config, detections=detections)
    assert len({id(track.fit) for track in apart}) == 3 and all("affine" in t.note for t in apart)
    assert all("on 1 episode;" in track.note for track in apart)


def test_given_detections_without_frames_use_the_configured_image_size():
    episodes, truths, detections = _episodes(3, 5, frames=False)
    tracks = locate_grippers(
        episodes, config=GripperLocatorConfig(method="projection"), detections=detections
    )
    assert (
        max(np.abs(t.pixels - truth).max() for t, truth in zip(tracks, truths, strict=True)) * IMAGE_SIZE < 2
    )


def test_failed_fit_leaves_nan_with_the_reason():
    episodes, _, detections = _episodes(1, 6)
    detections[0][8:] = np.nan
    track = locate_gripper(
        episodes[0], config=GripperLocatorConfig(method="projection"), detections=detections[0]
    )
    assert np.isnan(track.pixels).all() and not track.fit.ok
    assert "fit failed: only" in track.note and "usable detections" in track.note
    np.testing.assert_array_equal(track.detected, np.isfinite(detections[0][:, 0]))


def test_offline_without_weights_gives_nan_and_says_why():
    episodes, _, _ = _episodes(1, 7)
    for method in ("detector", "ecot", "projection"):
        track = locate_gripper(episodes[0], config=GripperLocatorConfig(method=method))
        assert np.isnan(track.pixels).all() and not track.detected.any()
        assert track.note.startswith("no detector weights available: pixels left NaN (OSError")
        assert "\n" not in track.note  # the loader's first line, not its paragraph of advice


def test_missing_camera_frames_give_nan_with_a_note():
    episodes, _, detections = _episodes(1, 8, frames=False)
    track = locate_gripper(
        episodes[0], config=GripperLocatorConfig(method="detector"), detector=ReplayDetector(detections)
    )
    assert np.isnan(track.pixels).all() and "no frames of camera 'image_0'" in track.note


def test_tiny_owlv2_sam_through_locate(tiny_owl, tiny_sam):
    episodes, _, _ = _episodes(1, 9)
    episodes[0].images["image_0"] = np.random.default_rng(0).integers(0, 256, (38, 32, 32, 3), dtype=np.uint8)
    for rule, low in (("centroid", 0.0), ("ecot", -1 / 16)):  # ECoT's rule moves the pixel up-left
        detector = OwlSamDetector(*tiny_owl, *tiny_sam, score_threshold=0.0, batch_size=16, pixel_rule=rule)
        track = locate_gripper(episodes[0], config=GripperLocatorConfig(method="detector"), detector=detector)
        assert track.pixels.shape == (38, 2) and track.detected.all()
        assert ((track.pixels >= low) & (track.pixels <= 1)).all()


def test_config_rejects_unknown_choices():
    choices = (("method", "oracle"), ("pixel_rule", "mean"), ("projection", "homography"), ("fit_scope", "x"))
    for field, value in choices:
        with pytest.raises(ValueError, match=field):
            GripperLocatorConfig(**{field: value})
    with pytest.raises(ValueError, match="detection arrays"):
        locate_grippers(_episodes(1, 0)[0], config=GripperLocatorConfig(method="detector"), detections=[])
