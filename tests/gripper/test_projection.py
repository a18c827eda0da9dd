"""Projection fits against synthetic cameras with known projections (see `lerobot_emma.gripper.synthetic`).

Detections: 0.5 px noise, 30 % random-pixel outliers, 20 % missing. Pooled over a scene (3 episodes of 38
frames, one camera), every frame comes back within 2 px, for DLT on pinhole cameras and for the affine map on
weak-perspective ones. One episode (about 19 good detections) is weaker: frames far from any inlier are
extrapolated, and DLT's 11 parameters are poorly pinned by one trajectory, so only a share passes there.
"""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_emma.gripper.projection import (
    RansacConfig,
    fit_affine,
    fit_dlt,
    fit_projection,
    fit_scene_projection,
)
from lerobot_emma.gripper.synthetic import affine_camera, corrupt, perspective_camera, project, visible_scene

CASES = [("dlt", perspective_camera), ("affine", affine_camera)]


def _errors(fit, xyz: np.ndarray, truth: np.ndarray) -> np.ndarray:
    error = np.linalg.norm(fit.project(xyz) - truth, axis=1)
    return np.where(np.isfinite(error), error, np.inf)


def _camera(matrix: np.ndarray) -> np.ndarray:
    """A fitted 2x4 affine map as a 3x4 camera, so `project` takes both."""
    return np.vstack([matrix, [0, 0, 0, 1]]) if len(matrix) == 2 else matrix


@pytest.mark.parametrize(("fitter", "camera"), [(fit_dlt, perspective_camera), (fit_affine, affine_camera)])
def test_exact_points_give_the_camera(fitter, camera):
    _, (xyz,), (truth,) = visible_scene(0, camera)
    assert np.abs(project(_camera(fitter(xyz, truth)), xyz) - truth).max() < 1e-6


def test_dlt_is_exact_where_affine_is_not():
    _, xyzs, truths = visible_scene(3, perspective_camera, episodes=3)
    xyz, truth = np.concatenate(xyzs), np.concatenate(truths)
    assert np.abs(project(fit_dlt(xyz, truth), xyz) - truth).max() < 1e-6
    assert (
        np.abs(project(_camera(fit_affine(xyz, truth)), xyz) - truth).max() > 2
    )  # real perspective over the workspace


@pytest.mark.parametrize(("kind", "camera"), CASES)
def test_scene_fit_recovers_every_frame(kind, camera):
    for seed in range(8):
        rng = np.random.default_rng(1000 + seed)
        _, xyzs, truths = visible_scene(seed, camera, episodes=3)
        detections = [corrupt(rng, truth) for truth in truths]
        fit, inliers = fit_scene_projection(xyzs, detections, kind)
        error = _errors(fit, np.concatenate(xyzs), np.concatenate(truths))
        assert fit.ok and error.max() < 2.0, (seed, fit.summary(), error.max())
        assert np.median(error) < 0.5
        assert fit.rmse_px < 1.5
        assert fit.num_points == 3 * 38 - 3 * round(0.2 * 38)
        good = np.concatenate(
            [np.linalg.norm(d - t, axis=1) < 1.5 for d, t in zip(detections, truths, strict=True)]
        )
        assert fit.inliers[good].mean() > 0.95 and fit.num_inliers <= fit.num_points
        assert [len(m) for m in inliers] == [38] * 3
        assert sum(m.sum() for m in inliers) == fit.num_inliers


@pytest.mark.parametrize(
    ("kind", "camera", "passing"), [("dlt", perspective_camera, 10), ("affine", affine_camera, 17)]
)
def test_episode_fit(kind, camera, passing):
    """One episode: median well under a pixel; all frames within 2 px for most episodes (measured 42/60 dlt,
    56/60 affine over seeds 0-59; the rest extrapolate to runs of frames without a good detection)."""
    all_within, medians = 0, []
    for seed in range(20):
        rng = np.random.default_rng(1000 + seed)
        _, (xyz,), (truth,) = visible_scene(seed, camera)
        fit = fit_projection(xyz, corrupt(rng, truth), kind)
        error = _errors(fit, xyz, truth)
        all_within += error.max() < 2.0
        medians.append(np.median(error))
        assert fit.ok and fit.rmse_px < 2.0 and fit.num_inliers >= 15
    assert all_within >= passing
    assert np.median(medians) < 0.5


def test_missing_rows_are_never_inliers_and_fit_is_deterministic():
    rng = np.random.default_rng(5)
    _, (xyz,), (truth,) = visible_scene(5, perspective_camera)
    detections = corrupt(rng, truth)
    first, second = fit_projection(xyz, detections, "affine"), fit_projection(xyz, detections, "affine")
    assert not first.inliers[np.isnan(detections[:, 0])].any()
    np.testing.assert_array_equal(first.matrix, second.matrix)
    assert "inliers" in first.summary() and "px RMSE" in first.summary()


@pytest.mark.parametrize(("fitter", "count"), [(fit_affine, 3), (fit_dlt, 5)])
def test_too_few_points_raise(fitter, count):
    with pytest.raises(ValueError, match="needs >="):
        fitter(np.random.default_rng(0).normal(size=(count, 3)), np.zeros((count, 2)))


@pytest.mark.parametrize("fitter", [fit_affine, fit_dlt])
@pytest.mark.parametrize("shape", ["collinear", "coplanar"])
def test_degenerate_geometry_raises(fitter, shape):
    rng = np.random.default_rng(0)
    t = rng.uniform(-1, 1, (20, 2))
    xyz = np.column_stack([t[:, 0], 2 * t[:, 0], 3 * t[:, 0]] if shape == "collinear" else [t, t.sum(1)])
    with pytest.raises(ValueError, match="coplanar or collinear"):
        fitter(xyz, rng.uniform(0, 256, (20, 2)))


def test_fit_projection_reports_failures_instead_of_raising():
    rng = np.random.default_rng(0)
    xyz, pixels = rng.normal(size=(20, 3)), rng.uniform(0, 256, (20, 2))
    pixels[5:] = np.nan
    few = fit_projection(xyz, pixels, "dlt")
    assert not few.ok and "only 5 usable detections" in few.failure and few.num_inliers == 0
    with pytest.raises(ValueError, match="failed dlt fit"):
        few.project(xyz)
    flat = fit_projection(np.column_stack([xyz[:, :2], np.zeros(20)]), rng.uniform(0, 256, (20, 2)), "affine")
    assert not flat.ok and "degenerate" in flat.failure
    noise = fit_projection(
        xyz, rng.uniform(0, 256, (20, 2)), "dlt", RansacConfig(threshold_px=0.5, min_inliers=12)
    )
    assert not noise.ok and "min_inliers=12" in noise.failure
    with pytest.raises(ValueError, match="kind"):
        fit_projection(xyz, pixels, "homography")
    with pytest.raises(ValueError, match="expected xyz"):
        fit_projection(xyz[:, :2], pixels)
