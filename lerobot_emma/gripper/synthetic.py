"""Synthetic cameras with known projections looking at a WidowX workspace, and corrupted detections: the
ground truth that the gripper tracks are tested and benchmarked against (Bridge has no calibration).

A Bridge camera stands across the table from the robot (the robot base at the origin, reaching along +x),
0.7-0.9 m from the workspace, 25-60 degrees above it, with a 256 x 256 image and a 180-230 px focal
length (about 60-70 degrees field of view). `perspective_camera` is that pinhole camera; `affine_camera` is
its weak-perspective version (every point imaged as if at the depth of the workspace centre), for which an
affine map is exact, so the affine fit can be held to the same 2 px bound as the DLT.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lerobot_emma.labels.synthetic import synthetic_trajectories

IMAGE_SIZE = 256
WORKSPACE_CENTRE = np.array([0.30, 0.03, 0.06])
_MARGIN = 4


def _pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World->camera rotation R (rows: camera x right, y down, z forward), translation t, intrinsics K."""
    azimuth, elevation = np.radians(rng.uniform(-50, 50)), np.radians(rng.uniform(25, 60))
    distance = rng.uniform(0.7, 0.9)
    direction = np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    target = WORKSPACE_CENTRE + rng.normal(0, 0.02, 3)
    position = target + distance * direction
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    roll = np.radians(rng.normal(0, 3))  # a slightly tilted mount
    spin = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
    rotation = spin @ rotation
    focal = rng.uniform(180, 230)
    centre = IMAGE_SIZE / 2 + rng.normal(0, 4, 2)
    intrinsics = np.array([[focal, 0, centre[0]], [0, focal, centre[1]], [0, 0, 1]])
    return rotation, -rotation @ position, intrinsics


def perspective_camera(rng: np.random.Generator) -> np.ndarray:
    """(3, 4) pinhole camera K [R | t]."""
    rotation, translation, intrinsics = _pose(rng)
    return intrinsics @ np.column_stack([rotation, translation])


def affine_camera(rng: np.random.Generator) -> np.ndarray:
    """(3, 4) weak-perspective camera: the pinhole's image scale frozen at the workspace-centre depth."""
    rotation, translation, intrinsics = _pose(rng)
    depth = rotation[2] @ WORKSPACE_CENTRE + translation[2]
    focal, centre = intrinsics[0, 0], intrinsics[:2, 2]
    top = focal / depth * np.column_stack([rotation[:2], translation[:2]])
    top[:, 3] += centre
    return np.vstack([top, [0, 0, 0, 1]])


def project(camera: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    image = np.column_stack([xyz, np.ones(len(xyz))]) @ camera.T
    return image[:, :2] / image[:, 2:]


def visible_scene(
    seed: int, camera: Callable[[np.random.Generator], np.ndarray], episodes: int = 1, length: int = 38
) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """(camera, xyz per episode, true pixels per episode) for Bridge-like pick-and-place trajectories.

    Cameras are redrawn until every frame of every episode images at least `_MARGIN` px inside the frame,
    so the truth is defined for all frames.
    """
    rng = np.random.default_rng(seed)
    xyzs = [t.states[:, :3].astype(np.float64) for t in synthetic_trajectories(episodes, length, seed)]
    matrix, truths = visible_camera(rng, camera, xyzs)
    return matrix, xyzs, truths


def visible_camera(
    rng: np.random.Generator, camera: Callable[[np.random.Generator], np.ndarray], xyzs: list[np.ndarray]
) -> tuple[np.ndarray, list[np.ndarray]]:
    """A camera drawn until every point of `xyzs` images at least `_MARGIN` px inside the frame, and the
    true pixels of each."""
    while True:
        matrix = camera(rng)
        truths = [project(matrix, xyz) for xyz in xyzs]
        if all(((p > _MARGIN) & (p < IMAGE_SIZE - _MARGIN)).all() for p in truths):
            return matrix, truths


def corrupt(
    rng: np.random.Generator,
    truth: np.ndarray,
    noise_px: float = 0.5,
    outliers: float = 0.3,
    missing: float = 0.2,
) -> np.ndarray:
    """Detections from true pixels: Gaussian noise, a share of random-pixel outliers, a share of NaN rows."""
    detections = truth + rng.normal(0, noise_px, truth.shape)
    order = rng.permutation(len(truth))
    bad, absent = order[: round(outliers * len(truth))], order[len(order) - round(missing * len(truth)) :]
    detections[bad] = rng.uniform(0, IMAGE_SIZE, (len(bad), 2))
    detections[absent] = np.nan
    return detections
