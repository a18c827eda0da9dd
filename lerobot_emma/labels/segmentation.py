"""Dual trajectory segmentation (Emma-X §3.1): HDBSCAN on a spatio-temporal pose distance, plus
breakpoints where the binarised gripper changes.

Two named presets:

* `paper` - the paper's distance d(i,j) = ||p_i - p_j|| + λ ||r_i - r_j|| + β |t_i - t_j| (λ = 1, β = 0.03,
  t in frames) with gripper breakpoints from the binarised gripper state, Euler angles unwrapped.
* `emma_x_release` - what the released `GCOT/utils.py` does: Euclidean distance over the raw 6-D pose
  [x, y, z, roll, pitch, yaw] plus 1 x |t/30 difference|, scikit-learn's HDBSCAN(min_cluster_size=3),
  noise inheriting the previous label (0 before any cluster), no unwrapping, HDBSCAN only (gripper
  breakpoints from the binarised gripper *action* are an option: `gripper_breaks="action"`).

A segment ends wherever the (noise-filled) cluster label or the binarised gripper changes. (The release
combines them as `label * 100 + first frame of the gripper run`, which differs from this only when both
change at once across a gripper run of 100+ frames.)

With `source="phases"` the trajectory's own phase per frame (a scripted expert's approach, descend, grasp,
...) replaces the clusters: a scripted demo has 1-6 frames a phase once its waits are dropped, too few for
HDBSCAN to cut near-identical demos the same way (it merges the reach into the grasp on some, not others).

HDBSCAN runs on a precomputed distance matrix with the `hdbscan` package's compiled tree stages on a
spanning tree built as scikit-learn builds it, and `min_samples` counts the point itself as in
scikit-learn, which the release used.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from hdbscan._hdbscan_linkage import label, mst_linkage_core
from hdbscan._hdbscan_tree import compute_stability, condense_tree, get_clusters

from lerobot_emma.labels.gripper import binarize_gripper

NOISE = -1
SEGMENT_SOURCES = ("hdbscan", "phases")  # `SegmentationConfig.source`


@dataclass(frozen=True)
class SegmentationConfig:
    """How a trajectory is cut into segments. Field defaults are the `paper` preset."""

    # What cuts the trajectory besides the gripper: `hdbscan` clusters of the pose (the fields below), or
    # `phases`, the trajectory's own phase per frame (`Episode.phases`, from a scripted expert).
    source: Literal["hdbscan", "phases"] = "hdbscan"
    # Pose distance: `split` = ||Δxyz|| + rotation_weight * ||Δrpy|| (paper), `joint` = Euclidean norm of
    # the 6-D pose difference (release; rotation_weight is then unused).
    pose_metric: Literal["split", "joint"] = "split"
    # λ: weight of the orientation term in the `split` metric.
    rotation_weight: float = 1.0
    # β: weight of |τ_i - τ_j| where τ = frame / time_unit_frames.
    time_weight: float = 0.03
    # Frames per unit of τ: 1 for the paper (t in frames); 30 in the release (it appends i / 30).
    time_unit_frames: float = 1.0
    # HDBSCAN's smallest cluster. Trajectories shorter than this are one segment.
    min_cluster_size: int = 3
    # HDBSCAN core-distance neighbourhood, counting the point itself (scikit-learn's convention);
    # None = min_cluster_size, as scikit-learn defaults.
    min_samples: int | None = None
    # Unwrap roll/pitch/yaw along time before distances (Bridge yaw wraps at ±π).
    unwrap_angles: bool = True
    # Noise frames before the first cluster: `first_cluster` joins them to it (no noise-only segment),
    # `zero` gives them label 0 as the release does.
    leading_noise: Literal["first_cluster", "zero"] = "first_cluster"
    # Extra breakpoints where the binarised gripper changes: from the state, the action, or none.
    gripper_breaks: Literal["state", "action", "none"] = "state"
    # Binarisation of the gripper signal (1 = open): >= open_above is open, <= closed_below closed, in between
    # takes the next definite value. The state default is a plain threshold at 0.8: an open WidowX gripper
    # reads about 1.0, one closed on an object 0.3-0.6, so any clear closing counts.
    gripper_closed_below: float = 0.8
    gripper_open_above: float = 0.8
    # A trajectory whose pose moves less than this (max per-dimension range, metres/radians) is one segment.
    still_tolerance: float = 1e-9

    def __post_init__(self) -> None:
        if self.source not in SEGMENT_SOURCES:
            raise ValueError(f"segmentation source must be 'hdbscan' or 'phases', got {self.source!r}")
        if self.min_cluster_size < 2:
            raise ValueError(f"min_cluster_size must be >= 2, got {self.min_cluster_size}")
        if self.min_samples is not None and self.min_samples < 1:
            raise ValueError(f"min_samples must be >= 1, got {self.min_samples}")
        if self.time_unit_frames <= 0:
            raise ValueError(f"time_unit_frames must be > 0, got {self.time_unit_frames}")
        if self.gripper_closed_below > self.gripper_open_above:
            raise ValueError("gripper_closed_below must not exceed gripper_open_above")


PRESETS: dict[str, SegmentationConfig] = {
    "paper": SegmentationConfig(),
    "emma_x_release": SegmentationConfig(
        pose_metric="joint",
        time_weight=1.0,
        time_unit_frames=30.0,
        unwrap_angles=False,
        leading_noise="zero",
        gripper_breaks="none",
        gripper_closed_below=0.05,
        gripper_open_above=0.95,
    ),
}


def segmentation_preset(name: str, **overrides: object) -> SegmentationConfig:
    """A named preset (`paper`, `emma_x_release`), optionally with some fields replaced."""
    if name not in PRESETS:
        raise ValueError(f"unknown segmentation preset {name!r}; choose one of {sorted(PRESETS)}")
    return replace(PRESETS[name], **overrides)


def pose_distance_matrix(states: np.ndarray, frames: np.ndarray, config: SegmentationConfig) -> np.ndarray:
    """(T, T) spatio-temporal distances between the poses of one trajectory (float64)."""
    pose = states[:, :6].astype(np.float64)
    if config.unwrap_angles and (np.abs(np.diff(pose[:, 3:6], axis=0)) > np.pi).any():
        pose[:, 3:6] = np.unwrap(pose[:, 3:6], axis=0)
    diff = pose[:, None, :] - pose[None, :, :]  # (T, T, 6)
    if config.pose_metric == "joint":
        distance = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    else:
        translation = np.sqrt(np.einsum("ijk,ijk->ij", diff[..., :3], diff[..., :3]))
        rotation = np.sqrt(np.einsum("ijk,ijk->ij", diff[..., 3:], diff[..., 3:]))
        distance = translation + config.rotation_weight * rotation
    tau = frames / config.time_unit_frames
    return distance + config.time_weight * np.abs(tau[:, None] - tau[None, :])


def cluster_labels(distance: np.ndarray, config: SegmentationConfig) -> np.ndarray:
    """HDBSCAN labels (noise = -1) with scikit-learn's semantics, for a precomputed distance matrix.

    Runs the stages directly (mutual reachability -> Prim tree, `prim_chain` -> the `hdbscan` package's
    single linkage -> condensed tree -> excess-of-mass selection): for ~40 points a front-end's input
    checks cost more than the clustering itself. Labels equal `sklearn.cluster.HDBSCAN(metric="precomputed")`,
    distance ties included (tested).
    """
    min_samples = min(config.min_samples or config.min_cluster_size, len(distance))
    # core distance = distance to the min_samples-th nearest point, counting the point itself
    core = np.partition(distance, min_samples - 1, axis=1)[:, min_samples - 1]
    reachability = np.maximum(distance, np.maximum(core[:, None], core[None, :]))
    tree = prim_chain(reachability)
    tree = tree[np.argsort(tree.T[2])]
    condensed = condense_tree(label(tree), config.min_cluster_size)
    labels, _, _ = get_clusters(condensed, compute_stability(condensed), "eom", False)
    return labels


def prim_chain(reachability: np.ndarray) -> np.ndarray:
    """(T-1, 3) Prim's spanning tree as rows (previous node, new node, distance), scikit-learn's way.

    scikit-learn's HDBSCAN, which the release used, records each node Prim adds as joined to the node added
    just before it, with its true distance to the tree. The weights, and so the hierarchy, are Prim's; where
    distances tie, this record decides which ties merge first. The `hdbscan` package's Prim adds the nodes
    in the same order (same scan, same strict tie rule) but records the true edge, so its rows are rewired.
    """
    tree = mst_linkage_core(reachability)  # rows in the order Prim adds the nodes, from node 0
    tree[1:, 0] = tree[:-1, 1]
    return tree


def fill_noise(labels: np.ndarray, leading: Literal["first_cluster", "zero"]) -> np.ndarray:
    """Noise frames take the label of the last clustered frame before them, so noise never opens a segment."""
    clustered = np.flatnonzero(labels != NOISE)
    if clustered.size == 0:
        return np.zeros_like(labels)
    first = labels[clustered[0]] if leading == "first_cluster" else 0
    # index of the last clustered frame at or before each frame (-1 before the first one)
    last = np.maximum.accumulate(np.where(labels != NOISE, np.arange(len(labels)), -1))
    return np.where(last >= 0, labels[np.maximum(last, 0)], first)


def renumber_by_change(*keys: np.ndarray) -> np.ndarray:
    """Segment ids 0..n-1 along time: a new segment wherever any of the per-frame keys changes."""
    change = np.zeros(len(keys[0]), dtype=bool)
    for key in keys:
        change[1:] |= key[1:] != key[:-1]
    return np.cumsum(change)


def segment_trajectory(
    states: np.ndarray,
    actions: np.ndarray,
    config: SegmentationConfig,
    frames: np.ndarray | None = None,
    phases: Sequence[str] | None = None,
) -> np.ndarray:
    """Segment ids (T,) int64, contiguous from 0 and non-decreasing in time, for validated inputs.

    `frames` is the time coordinate in frames (default 0..T-1; fractional when timestamps are irregular);
    `phases` the phase of each frame, which `source="phases"` needs.
    """
    length = len(states)
    if config.source == "phases":
        motion_labels = phase_labels(phases, length)
    elif length < config.min_cluster_size:
        return np.zeros(length, dtype=np.int64)
    else:
        motion_labels = pose_labels(states, config, frames)
    if config.gripper_breaks == "none":
        return renumber_by_change(motion_labels)
    signal = states[:, 6] if config.gripper_breaks == "state" else actions[:, 6]
    gripper = binarize_gripper(signal, config.gripper_closed_below, config.gripper_open_above)
    return renumber_by_change(motion_labels, gripper)


def pose_labels(states: np.ndarray, config: SegmentationConfig, frames: np.ndarray | None) -> np.ndarray:
    """HDBSCAN's clusters of the poses, noise filled; one cluster for a pose that does not move."""
    if np.ptp(states[:, :6], axis=0).max() <= config.still_tolerance:
        return np.zeros(len(states), dtype=np.int64)
    if frames is None:
        frames = np.arange(len(states), dtype=np.float64)
    distance = pose_distance_matrix(states, frames, config)
    return fill_noise(cluster_labels(distance, config), config.leading_noise)


def phase_labels(phases: Sequence[str] | None, length: int) -> np.ndarray:
    """A label per frame that changes where the phase does."""
    if phases is None:
        raise ValueError(
            "segmentation source 'phases' needs the phase of every frame (emma-record-expert's demos carry "
            "them); this trajectory has none: use source 'hdbscan'"
        )
    if len(phases) != length:
        raise ValueError(f"{len(phases)} phases for {length} frames")
    return renumber_by_change(np.asarray(phases, dtype=str))


def lookahead_indices(segment_ids: np.ndarray) -> np.ndarray:
    """Per frame, the first frame of the next segment; frames of the last segment look at the final frame."""
    next_start = np.flatnonzero(segment_ids[1:] != segment_ids[:-1]) + 1  # start of segments 1..n-1
    return np.append(next_start, len(segment_ids) - 1)[segment_ids].astype(np.int64)


_GLYPHS = "0123456789abcdefghijklmnopqrstuvwxyz"


def segment_timeline(segment_ids: np.ndarray) -> str:
    """One character per frame (0-9, then a-z, cycling), so segment boundaries can be seen in a terminal."""
    return "".join(_GLYPHS[int(i) % len(_GLYPHS)] for i in segment_ids)
