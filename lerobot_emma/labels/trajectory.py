"""`label_trajectory`: segment ids, look-ahead targets and motion plans for one trajectory, and a batch path
that spreads many trajectories over worker processes."""

from __future__ import annotations

import multiprocessing
import multiprocessing.pool
import warnings
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from itertools import islice
from multiprocessing.pool import AsyncResult

import numpy as np

from lerobot_emma.labels.gripper import binarize_gripper
from lerobot_emma.labels.motion import MotionStyle, describe_motions, motion_vectors
from lerobot_emma.labels.segmentation import (
    SegmentationConfig,
    lookahead_indices,
    segment_trajectory,
    segmentation_preset,
)
from lerobot_emma.labels.validation import ACTION_DIM, STATE_DIM, check_array, check_timestamps
from lerobot_emma.utils.progress import progress as progress_bar


@dataclass(frozen=True)
class LabelConfig:
    """Everything `label_trajectory` needs to know."""

    # Segmentation rules (default: the paper's preset; see `segmentation_preset("emma_x_release")`).
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    # Motion-plan wording: `emma_x` (release, what the Emma-X CoT format expects) or `paper` (Appendix E).
    motion_style: MotionStyle = "emma_x"

    @classmethod
    def preset(cls, name: str, motion_style: MotionStyle = "emma_x", **segmentation: object) -> LabelConfig:
        """A segmentation preset, some of its fields replaced (`source="phases"`, say)."""
        return cls(segmentation=segmentation_preset(name, **segmentation), motion_style=motion_style)


@dataclass(frozen=True)
class TrajectoryLabels:
    """Per-frame hierarchical labels of one trajectory (all arrays have length T)."""

    segment_ids: np.ndarray  # (T,) int64, 0..n-1, non-decreasing
    lookahead: np.ndarray  # (T,) int64, first frame of the next segment (last segment: T-1)
    motion: np.ndarray  # (T, 7) float64: mm for xyz, degrees for angles, target gripper 0/1
    motion_plans: list[str]  # (T,) motion-plan text from frame t to lookahead[t]

    @property
    def num_segments(self) -> int:
        return int(self.segment_ids[-1]) + 1

    @property
    def segment_starts(self) -> np.ndarray:
        """First frame of each segment."""
        return np.flatnonzero(np.diff(self.segment_ids, prepend=-1) != 0)


def _time_in_frames(timestamps: np.ndarray | None, length: int) -> np.ndarray | None:
    """Timestamps expressed in nominal frame periods (median spacing), so β stays 'per frame'."""
    if timestamps is None:
        return None
    stamps = check_timestamps(timestamps, length)
    if length < 2:
        return np.zeros(length)
    return (stamps - stamps[0]) / np.median(np.diff(stamps))


def label_trajectory(
    states: np.ndarray,
    actions: np.ndarray,
    timestamps: np.ndarray | None = None,
    config: LabelConfig | None = None,
    phases: Sequence[str] | None = None,
) -> TrajectoryLabels:
    """Label one trajectory: states (T, 7) end-effector [xyz, rpy, gripper], actions (T, 7), optional
    timestamps (T,) in seconds and phases (T,) (for `SegmentationConfig.source="phases"`). Raises
    `ValueError` naming the problem for malformed input."""
    config = config or LabelConfig()
    states = check_array("states", states, STATE_DIM)
    actions = check_array("actions", actions, ACTION_DIM, length=len(states))
    frames = _time_in_frames(timestamps, len(states))
    segment_ids = segment_trajectory(states, actions, config.segmentation, frames, phases)
    lookahead = lookahead_indices(segment_ids)
    gripper_open = binarize_gripper(actions[:, 6])  # Bridge's rule for the continuous gripper action
    motion = motion_vectors(states, gripper_open, lookahead, config.motion_style)
    return TrajectoryLabels(segment_ids, lookahead, motion, describe_motions(motion, config.motion_style))


@dataclass(frozen=True)
class LabelResult:
    """One item of a batch: its labels, or why it could not be labelled."""

    index: int
    labels: TrajectoryLabels | None
    error: str | None = None


Trajectory = tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray | None]


def _label_chunk(chunk: list[tuple[int, Trajectory]], config: LabelConfig) -> list[LabelResult]:
    results = []
    for index, trajectory in chunk:
        try:
            results.append(LabelResult(index, label_trajectory(*trajectory, config=config)))
        except ValueError as error:
            results.append(LabelResult(index, None, str(error)))
    return results


def _chunks(items: Iterable[Trajectory], size: int) -> Iterator[list[tuple[int, Trajectory]]]:
    numbered = enumerate(items)
    while chunk := list(islice(numbered, size)):
        yield chunk


def _worker_pool(workers: int) -> multiprocessing.pool.Pool:
    """Processes forked from this one: they inherit the imported modules, where spawned ones would re-import
    LeRobot and torch (~2 s each). The workers run numpy/hdbscan only, so the thread pools they inherit are
    never used; Python 3.12 warns about any fork of a threaded process, hence the filter while forking."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "This process .* is multi-threaded", DeprecationWarning)
        return multiprocessing.get_context("fork").Pool(workers)


def _chunk_results(
    chunks: Iterator[list[tuple[int, Trajectory]]], config: LabelConfig, workers: int
) -> Iterator[list[LabelResult]]:
    """Results chunk by chunk, in input order, with at most 2 chunks per worker in flight."""
    if workers <= 1:
        for chunk in chunks:
            yield _label_chunk(chunk, config)
        return
    with _worker_pool(workers) as pool:
        pending: deque[AsyncResult] = deque()
        for chunk in chunks:
            pending.append(pool.apply_async(_label_chunk, (chunk, config)))
            if len(pending) >= 2 * workers:
                yield pending.popleft().get()
        while pending:
            yield pending.popleft().get()


def iter_label_trajectories(
    trajectories: Iterable[Trajectory],
    config: LabelConfig | None = None,
    workers: int = 2,
    chunk_size: int = 256,
    progress: bool = True,
    total: int | None = None,
) -> Iterator[LabelResult]:
    """Label many trajectories, in input order, over `workers` processes (1 = in this process).

    Each item is (states, actions) or (states, actions, timestamps). A malformed trajectory does not stop
    the batch: its result carries the error message instead of labels.
    """
    config = config or LabelConfig()
    if total is None and hasattr(trajectories, "__len__"):
        total = len(trajectories)  # type: ignore[arg-type]
    failed = 0
    with progress_bar(total=total, desc="labelling", unit="traj", disable=not progress) as bar:
        for results in _chunk_results(_chunks(trajectories, chunk_size), config, workers):
            failed += sum(result.error is not None for result in results)
            bar.update(len(results))
            bar.set_postfix(failed=failed, refresh=False)
            yield from results


def label_trajectories(
    trajectories: Iterable[Trajectory],
    config: LabelConfig | None = None,
    workers: int = 2,
    chunk_size: int = 256,
    progress: bool = False,
) -> list[TrajectoryLabels]:
    """Batch `label_trajectory`; raises `ValueError` naming the first malformed trajectory."""
    labels = []
    for result in iter_label_trajectories(trajectories, config, workers, chunk_size, progress):
        if result.labels is None:
            raise ValueError(f"trajectory {result.index}: {result.error}")
        labels.append(result.labels)
    return labels
