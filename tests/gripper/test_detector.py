"""OWLv2 + SAM plumbing with tiny random models: batching, thresholding to NaN, fractions in [0, 1]."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_emma.gripper.detector import OwlSamDetector


def _frames(count: int, height: int = 48, width: int = 64) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (count, height, width, 3), dtype=np.uint8)


def _in_unit_or_nan(values: np.ndarray) -> bool:
    finite = values[np.isfinite(values)]
    return bool(((finite >= 0) & (finite <= 1)).all())


@pytest.mark.parametrize("use_sam", [False, True])
def test_every_frame_detected_at_threshold_zero(tiny_owl, tiny_sam, use_sam):
    sam = tiny_sam if use_sam else (None, None)
    detector = OwlSamDetector(*tiny_owl, *sam, score_threshold=0.0, batch_size=2, pixel_rule="centroid")
    found = detector.detect(_frames(5))
    assert found.pixels.shape == (5, 2) and found.boxes.shape == (5, 4) and found.scores.shape == (5,)
    assert found.pixels.dtype == np.float32 and found.detected.all()
    assert _in_unit_or_nan(found.pixels) and _in_unit_or_nan(found.boxes)
    assert ((found.scores >= 0) & (found.scores <= 1)).all()
    if not use_sam:
        centres = (found.boxes[:, :2] + found.boxes[:, 2:]) / 2
        np.testing.assert_allclose(found.pixels, centres, atol=1e-6)


def test_batching_does_not_change_results(tiny_owl):
    frames = _frames(5)
    one = OwlSamDetector(*tiny_owl, score_threshold=0.0, batch_size=1).detect(frames)
    many = OwlSamDetector(*tiny_owl, score_threshold=0.0, batch_size=8).detect(frames)
    np.testing.assert_allclose(one.pixels, many.pixels, atol=1e-5)


def test_frames_under_the_threshold_are_nan(tiny_owl, tiny_sam):
    frames = _frames(6)
    scores = OwlSamDetector(*tiny_owl, score_threshold=0.0).detect(frames).scores
    threshold = float(np.median(scores))
    found = OwlSamDetector(*tiny_owl, *tiny_sam, score_threshold=threshold).detect(frames)
    np.testing.assert_array_equal(found.detected, scores >= threshold)
    assert (
        np.isnan(found.pixels[scores < threshold]).all() and np.isnan(found.boxes[scores < threshold]).all()
    )
    assert _in_unit_or_nan(found.pixels)
    none = OwlSamDetector(*tiny_owl, *tiny_sam, score_threshold=1.01).detect(frames)
    assert not none.detected.any() and np.isnan(none.pixels).all()


def test_bad_arguments(tiny_owl, tiny_sam):
    with pytest.raises(ValueError, match="both"):
        OwlSamDetector(*tiny_owl, sam_model=tiny_sam[0])
    with pytest.raises(ValueError, match="frames"):
        OwlSamDetector(*tiny_owl).detect(np.zeros((4, 4, 3), np.uint8))
    assert OwlSamDetector(*tiny_owl).detect(np.zeros((0, 8, 8, 3), np.uint8)).pixels.shape == (0, 2)


def test_loading_unavailable_weights_raises_oserror(tmp_path):
    with pytest.raises(OSError):
        OwlSamDetector.from_pretrained(str(tmp_path / "no-such-model"), None)
