"""Segmentation: invariants, the release preset against scikit-learn's HDBSCAN, gripper breaks, edge cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import euclidean
from sklearn.cluster import HDBSCAN

from lerobot_emma.labels.gripper import binarize_gripper
from lerobot_emma.labels.segmentation import (
    NOISE,
    SegmentationConfig,
    cluster_labels,
    fill_noise,
    lookahead_indices,
    pose_distance_matrix,
    renumber_by_change,
    segment_trajectory,
    segmentation_preset,
)
from lerobot_emma.labels.synthetic import synthetic_trajectories, synthetic_trajectory

PAPER = segmentation_preset("paper")
RELEASE = segmentation_preset("emma_x_release")


@st.composite
def trajectories(draw):
    """Random-walk or pick-and-place trajectories of 1..60 frames, some with exact repeats (ties)."""
    seed = draw(st.integers(0, 2**32 - 1))
    length = draw(st.integers(1, 60))
    rng = np.random.default_rng(seed)
    if length >= 8 and draw(st.booleans()):
        trajectory = synthetic_trajectory(rng, length)
        return trajectory.states, trajectory.actions
    states = np.cumsum(rng.normal(0, 0.01, (length, 7)), axis=0).astype(np.float32)
    if draw(st.booleans()):
        states = np.round(states, 2)  # grid data: many equal distances
    states[:, 6] = rng.random(length) > 0.3
    actions = np.zeros_like(states)
    actions[:, 6] = rng.random(length) > 0.3
    return states, actions


def _release_reference(states: np.ndarray) -> np.ndarray:
    """The release's algorithm as documented: sklearn HDBSCAN(min_cluster_size=3) with a callable metric on
    [pose, i/30], noise takes the previous label (0 at the start), then ids by value change along time."""

    def spatio_temporal(a, b):
        return euclidean(a[:-1], b[:-1]) + abs(a[-1] - b[-1])

    points = [np.append(pose, i / 30) for i, pose in enumerate(states[:, :6])]
    labels = HDBSCAN(min_cluster_size=3, metric=spatio_temporal).fit_predict(points)
    previous, filled = 0, []
    for value in labels:
        previous = value if value != -1 else previous
        filled.append(previous)
    filled = np.array(filled)
    return np.r_[0, np.cumsum(filled[1:] != filled[:-1])]


@pytest.mark.parametrize("config", [PAPER, RELEASE], ids=["paper", "release"])
@settings(max_examples=60, deadline=None)
@given(trajectory=trajectories())
def test_segment_ids_are_contiguous_non_decreasing_and_start_at_zero(config, trajectory):
    states, actions = trajectory
    ids = segment_trajectory(states, actions, config)
    assert ids.shape == (len(states),) and ids.dtype == np.int64
    assert ids[0] == 0
    assert set(np.diff(ids).tolist()) <= {0, 1}


@settings(max_examples=60, deadline=None)
@given(trajectory=trajectories())
def test_noise_never_opens_a_segment(trajectory):
    states, actions = trajectory
    config = segmentation_preset("paper", gripper_breaks="none")
    ids = segment_trajectory(states, actions, config)
    if len(states) < config.min_cluster_size or ids[-1] == 0:
        return
    raw = cluster_labels(pose_distance_matrix(states, np.arange(len(states), dtype=float), config), config)
    starts = np.flatnonzero(np.diff(ids)) + 1
    assert (raw[starts] != NOISE).all(), (raw, ids)


@settings(max_examples=60, deadline=None)
@given(trajectory=trajectories())
def test_every_gripper_change_is_a_segment_boundary(trajectory):
    states, actions = trajectory
    ids = segment_trajectory(states, actions, PAPER)
    if len(states) < PAPER.min_cluster_size:
        return
    binary = binarize_gripper(states[:, 6], PAPER.gripper_closed_below, PAPER.gripper_open_above)
    for t in np.flatnonzero(np.diff(binary)) + 1:  # frames where the gripper differs from the one before
        assert ids[t] == ids[t - 1] + 1


def test_release_preset_reproduces_the_release_algorithm():
    for trajectory in synthetic_trajectories(25, length=38, seed=3):
        ours = segment_trajectory(trajectory.states, trajectory.actions, RELEASE)
        np.testing.assert_array_equal(ours, _release_reference(trajectory.states))


@settings(max_examples=80, deadline=None)
@given(trajectory=trajectories())
def test_hdbscan_stages_match_scikit_learn(trajectory):
    states, _ = trajectory
    if len(states) < 3:
        return
    for config in (PAPER, RELEASE):
        distance = pose_distance_matrix(states, np.arange(len(states), dtype=float), config)
        expected = HDBSCAN(min_cluster_size=3, metric="precomputed").fit_predict(distance.copy())
        np.testing.assert_array_equal(cluster_labels(distance, config), expected)


def test_hdbscan_breaks_distance_ties_as_scikit_learn():
    # 7 points on a line: the second point at 3 reaches both groups at the same mutual reachability;
    # scikit-learn's Prim record puts it in the right-hand cluster, the true Prim edge leaves it noise.
    points = np.array([0, 0, 3, 3, 6, 6, 7], dtype=float)
    distance = np.abs(points[:, None] - points[None, :])
    expected = HDBSCAN(min_cluster_size=3, metric="precomputed").fit_predict(distance.copy())
    assert expected.tolist() == [0, 0, 0, 1, 1, 1, 1]
    np.testing.assert_array_equal(cluster_labels(distance, PAPER), expected)


def test_short_trajectories_are_one_segment():
    states = np.array([[0, 0, 0, 0, 0, 0, 1], [1, 1, 1, 0, 0, 0, 0]], dtype=np.float32)
    assert segment_trajectory(states, states, PAPER).tolist() == [0, 0]


@pytest.mark.parametrize("config", [PAPER, RELEASE], ids=["paper", "release"])
def test_motionless_trajectory_is_one_segment(config):
    states = np.tile(np.array([0.3, 0.0, 0.1, 0.0, -0.1, 0.2, 1.0], dtype=np.float32), (40, 1))
    assert segment_trajectory(states, np.zeros_like(states), config).tolist() == [0] * 40


def test_paper_preset_is_unaffected_by_the_yaw_wrap():
    trajectory = synthetic_trajectory(np.random.default_rng(5), 38, yaw_offset=0.0)
    yaw = np.unwrap(trajectory.states[:, 5]) + np.linspace(-0.3, 0.3, 38)
    near_wrap, far_from_wrap = trajectory.states.copy(), trajectory.states.copy()
    near_wrap[:, 5] = (yaw + 2 * np.pi) % (2 * np.pi) - np.pi  # the same motion, crossing ±π
    far_from_wrap[:, 5] = yaw
    assert np.abs(np.diff(near_wrap[:, 5])).max() > np.pi
    ids = segment_trajectory(near_wrap, trajectory.actions, PAPER)
    np.testing.assert_array_equal(ids, segment_trajectory(far_from_wrap, trajectory.actions, PAPER))
    assert ids[-1] > 0


def test_fill_noise_inherits_previous_and_joins_leading_noise_to_the_first_cluster():
    labels = np.array([-1, -1, 2, 2, -1, 0, 0, -1])
    assert fill_noise(labels, "first_cluster").tolist() == [2, 2, 2, 2, 2, 0, 0, 0]
    assert fill_noise(labels, "zero").tolist() == [0, 0, 2, 2, 2, 0, 0, 0]
    assert fill_noise(np.full(4, -1), "first_cluster").tolist() == [0, 0, 0, 0]


def test_renumbering_splits_a_label_that_recurs_after_a_change():
    assert renumber_by_change(np.array([3, 3, 1, 1, 3, 3])).tolist() == [0, 0, 1, 1, 2, 2]
    assert renumber_by_change(np.array([0, 0, 0, 0]), np.array([1, 1, 0, 0])).tolist() == [0, 0, 1, 1]


def test_lookahead_is_the_first_frame_of_the_next_segment_and_the_last_frame_at_the_end():
    assert lookahead_indices(np.array([0, 0, 0, 1, 1, 2, 2, 2])).tolist() == [3, 3, 3, 5, 5, 7, 7, 7]
    assert lookahead_indices(np.array([0])).tolist() == [0]


def test_gripper_binarisation_follows_bridge_rule():
    # in-between values take the next definite value; trailing in-between values count as closed
    values = np.array([1.0, 0.97, 0.6, 0.3, 0.01, 0.0, 0.5, 0.99, 0.4])
    assert binarize_gripper(values).tolist() == [1, 1, 0, 0, 0, 0, 1, 1, 0]
    assert binarize_gripper(np.array([0.9, 0.7, 0.85]), 0.8, 0.8).tolist() == [1, 0, 1]


def test_phases_cut_where_the_phase_or_the_gripper_changes():
    """The expert's phases replace HDBSCAN's clusters; a phase that recurs is a new segment, and the
    gripper's breakpoints still apply (here one inside the lift)."""
    phases = ["approach"] * 3 + ["descend"] * 2 + ["grasp"] + ["lift"] * 3 + ["move", "hold", "move"]
    states = np.zeros((len(phases), 7), dtype=np.float32)  # the pose plays no part
    states[:, 6] = [1.0] * 7 + [0.5] * 2 + [0.4] * 3  # reads closed from the lift's second frame
    config = segmentation_preset("paper", source="phases")
    ids = segment_trajectory(states, np.zeros_like(states), config, phases=phases)
    assert ids.tolist() == [0, 0, 0, 1, 1, 2, 3, 4, 4, 5, 6, 7]
    short = segment_trajectory(states[:2], states[:2], config, phases=phases[:2])  # shorter than a cluster
    assert short.tolist() == [0, 0]


def test_phases_are_required_and_must_match_the_frames():
    states = np.zeros((4, 7), dtype=np.float32)
    config = segmentation_preset("paper", source="phases")
    with pytest.raises(ValueError, match="needs the phase of every frame"):
        segment_trajectory(states, states, config)
    with pytest.raises(ValueError, match="3 phases for 4 frames"):
        segment_trajectory(states, states, config, phases=["approach"] * 3)


def test_config_rejects_nonsense():
    with pytest.raises(ValueError, match="segmentation source"):
        SegmentationConfig(source="clusters")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="min_cluster_size"):
        SegmentationConfig(min_cluster_size=1)
    with pytest.raises(ValueError, match="unknown segmentation preset"):
        segmentation_preset("nope")
    with pytest.raises(ValueError, match="must not exceed"):
        SegmentationConfig(gripper_closed_below=0.9, gripper_open_above=0.1)
