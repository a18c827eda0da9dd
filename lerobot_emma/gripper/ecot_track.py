"""ECoT's gripper track of one episode (`process_trajectory` + `get_corrected_positions`,
`../shared/reference/ecot.md` §3.2), which Emma-X's released CURRENT GRIPPER pixels come from.

1. **Fill.** A frame without a detection copies the whole record of the nearest detected frame, its pixel
   *and its 3-D state*; a tie between the previous and the next goes to the next.
2. **Fit.** scikit-learn's `RANSACRegressor(random_state=0)` with its defaults (a linear regression,
   `min_samples` 5, the residual threshold the median absolute deviation of the targets) from float32
   `[x, y, z, 1]` to `[u, v, 1]`: an affine state->pixel map per episode.
3. **Predict** every frame from its (filled) state and truncate toward zero (`astype(int)`): a filled
   frame gets its neighbour's predicted pixel. Nothing is clamped; a pixel may land off the image.

Where ECoT's own code fails, the track is unknown instead, with a note: no detection at all, fewer than 5
frames (its RANSAC raises), or a RANSAC that finds no consensus. One deliberate difference: ECoT also
fails when only the *last* frame is detected (its search for the previous found frame starts from a
sentinel); here that frame fills the episode like any single detection does.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

RANSAC_MIN_FRAMES = 5  # scikit-learn's default min_samples for 4 input columns


@dataclass(frozen=True)
class EcotTrack:
    """ECoT's pixels of an episode, (T, 2) ints in the detections' pixel units, or None, and why."""

    pixels: np.ndarray | None
    note: str


def nearest_detected(detected: np.ndarray) -> np.ndarray:
    """Per frame, the index of the nearest detected frame (itself when detected); on a tie the later one;
    -1 everywhere when nothing was detected."""
    detected = np.asarray(detected, dtype=bool)
    found = np.flatnonzero(detected)
    if not len(found):
        return np.full(len(detected), -1, dtype=np.int64)
    frames = np.arange(len(detected))
    after = np.searchsorted(found, frames)  # first detected frame at or after each frame
    later = found[np.minimum(after, len(found) - 1)]
    earlier = found[np.maximum(after - 1, 0)]
    later_is_behind = later < frames  # no detected frame at or after: only earlier ones
    earlier_is_ahead = earlier > frames  # no detected frame before
    use_later = ~later_is_behind & (earlier_is_ahead | (later - frames <= frames - earlier))
    return np.where(use_later, later, earlier)


def ecot_track(xyz: np.ndarray, pixels: np.ndarray) -> EcotTrack:
    """ECoT's track from (T, 3) end-effector positions and (T, 2) detected pixels (NaN = not detected)."""
    from sklearn.exceptions import UndefinedMetricWarning  # scikit-learn stays out of the package import
    from sklearn.linear_model import RANSACRegressor

    xyz, pixels = np.asarray(xyz), np.asarray(pixels, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or pixels.shape != (len(xyz), 2):
        raise ValueError(f"expected xyz (T, 3) and pixels (T, 2), got {xyz.shape} and {pixels.shape}")
    detected = np.isfinite(pixels).all(axis=1) & np.isfinite(xyz).all(axis=1)
    if not detected.any():
        return EcotTrack(None, "ecot track: no frame detected (ECoT fails here): pixels left NaN")
    if len(xyz) < RANSAC_MIN_FRAMES:
        note = f"ecot track: {len(xyz)} frames, its RANSAC needs {RANSAC_MIN_FRAMES}: pixels left NaN"
        return EcotTrack(None, note)
    source = nearest_detected(detected)
    states = np.column_stack([xyz[source], np.ones(len(xyz))]).astype(np.float32)
    targets = np.column_stack([pixels[source], np.ones(len(xyz))])
    try:
        with (
            warnings.catch_warnings()
        ):  # its R^2 of a sample of identical frames (a filled track) is undefined
            warnings.simplefilter("ignore", UndefinedMetricWarning)
            fit = RANSACRegressor(random_state=0).fit(states, targets)
    except ValueError as error:  # no consensus set within max_trials
        return EcotTrack(None, f"ecot track: RANSAC failed ({error}): pixels left NaN")
    predicted = fit.predict(states)[:, :2].astype(np.int64)
    filled = int((~detected).sum())
    note = (
        f"ecot track: {int(detected.sum())}/{len(xyz)} frames detected, {filled} filled from the nearest, "
        f"{int(fit.inlier_mask_.sum())} RANSAC inliers"
    )
    return EcotTrack(predicted, note)
