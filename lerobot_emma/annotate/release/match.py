"""One input episode matched to the released Emma-X-GCOT samples and ECoT features: the frames they
annotate, the labels they imply and the column values they fix.

**Frames.** Both releases index frames from one RLDS step after ours (their pipelines drop each episode's
step 0): release frame `i` is our frame at RLDS step `i + 1`, and ECoT's step `i`. The episode keeps the
frames the release has samples for (Emma-X's when given, else ECoT's training frames, steps 1..T-2), so a
training run sees the release's samples and no others. The release's last frame, which only serves as the
last segment's look-ahead target, has no sample: it is not written, and that segment's look-ahead index is
the episode's length.

**Labels.** Segments are recovered from the samples: a new one starts wherever the look-ahead frame
changes (`aug_multiple_policy`, `multiple_policy`: the frame after the policy span), or, for
`single_policy`, whose look-ahead is always the next frame, wherever the subtask or reason changes (two
neighbouring segments the VLM gave the same text are then one). The movement text is the release's.

**Pixels.** CURRENT GRIPPER and NEXT GRIPPER come from ECoT's 256-grid track where it reproduces the
release's 224-grid value (`int(u * 224 / 256)`), else from the release's value itself. Both releases pair
the image at step `i + 1` with ECoT's pixel of step `i`: the columns keep that pairing, which is what the
checkpoints learned.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lerobot_emma import schema
from lerobot_emma.annotate.release import ecot as ecot_release
from lerobot_emma.annotate.release.emma_x import EmmaSample, split_sample
from lerobot_emma.annotate.release.index import ReleaseIndex
from lerobot_emma.episode import Episode
from lerobot_emma.labels.trajectory import TrajectoryLabels
from lerobot_emma.reasoning.cot import EMMA_GRID

STEP_OFFSET = 1  # release frame i = RLDS step i + 1
ECOT_GRID = 256
ECOT_TAG_COLUMNS = dict(
    zip(
        ("task", "plan", "bboxes", "subtask_reason", "subtask", "move_reason", "move", "gripper"),
        schema.ECOT_COLUMNS,
        strict=True,
    )
)


class ReleaseMismatch(ValueError):
    """The release's frames do not fit the input episode's (the episode is skipped, with this reason)."""


@dataclass
class ReleaseLookup:
    """The indexes a build matches its episodes against, and how its input frames relate to RLDS steps."""

    emma_x: ReleaseIndex | None
    ecot: ReleaseIndex | None
    tag: str = "aug_multiple_policy"
    # RLDS steps the input episode lost at its end before it got here (1 with `action_mode=relabelled`)
    trailing_steps_dropped: int = 0

    def match(self, episode: Episode) -> ReleasedEpisode | None:
        """The episode as the releases annotate it; None when neither has it; `ReleaseMismatch` when the
        release's frames do not fit it or one of its samples was rejected."""
        samples = self.emma_x.records(episode.key) if self.emma_x else {}
        rejected = self.emma_x.rejected(episode.key) if self.emma_x else []
        features = (self.ecot.records(episode.key) if self.ecot else {}).get(-1)
        if self.ecot:
            rejected += self.ecot.rejected(episode.key)
        if rejected:
            raise ReleaseMismatch(f"{episode.key}: release records rejected: {'; '.join(rejected[:3])}")
        if not samples and features is None:
            return None
        raw_length = int(episode.steps[-1]) + 1 + self.trailing_steps_dropped
        split = [split_sample(frame, samples[frame]) for frame in sorted(samples)]
        frames = (
            _emma_frames(split, raw_length, self.tag, episode)
            if split
            else _ecot_frames(features, raw_length)
        )
        positions = _positions(episode, frames)
        trimmed = episode.take(positions)
        released = ReleasedEpisode(trimmed, features)
        if split:
            released.set_samples(split, self.tag)
        if features is not None:
            released.set_ecot(features, frames)
        elif self.ecot is not None:
            released.counts["episodes not in ECoT's features"] += 1
        return released


def _emma_frames(samples: list[EmmaSample], raw_length: int, tag: str, episode: Episode) -> list[int]:
    """The release frames the samples annotate, checked against the input's length."""
    frames = [s.frame for s in samples]
    last = raw_length - 2 - 1  # the release's T' = T - 2 frames; samples stop one before its last
    targets = [s.frame + s.span for s in samples]
    problems = []
    if tag == "multiple_policy":  # a sample per segment: each span ends where the next sample starts
        if frames[0] != 0 or targets != [*frames[1:], last]:
            problems.append(
                f"segment samples at frames {frames} with look-ahead frames {targets} do not chain from 0 "
                f"to the release's last frame {last} (the input's {raw_length} steps)"
            )
    elif frames != list(range(last)):
        problems.append(
            f"samples for frames {_spans(frames)}, the input's {raw_length} steps imply 0..{last - 1}"
        )
    if max(targets) > last:
        problems.append(f"a look-ahead frame {max(targets)} beyond the release's last frame {last}")
    if tag == "single_policy" and any(s.span != 1 for s in samples):
        problems.append("single_policy samples with more than one action")
    if problems:
        raise ReleaseMismatch(f"{episode.key}: frame-count mismatch: {'; '.join(problems)}")
    return frames


def _ecot_frames(features: dict[str, Any], raw_length: int) -> list[int]:
    """ECoT's training frames: steps 0..T-3 of its reasoning, those it has."""
    steps = {int(step) for step in features.get("reasoning", {})}
    return [k for k in range(raw_length - 2) if k in steps]


def _spans(frames: list[int]) -> str:
    return f"{frames[0]}..{frames[-1]} ({len(frames)})" if frames else "none"


def _positions(episode: Episode, frames: list[int]) -> np.ndarray:
    """Our frame index of each release frame (its RLDS step is one more)."""
    where = {int(step): t for t, step in enumerate(episode.steps)}
    missing = [f for f in frames if f + STEP_OFFSET not in where]
    if missing:
        raise ReleaseMismatch(
            f"{episode.key}: release frames {missing[:5]} (RLDS steps one more) are not among the input's "
            f"steps {int(episode.steps[0])}..{int(episode.steps[-1])}"
        )
    return np.array([where[f + STEP_OFFSET] for f in frames], dtype=np.int64)


def _grid_fraction(value: int, grid: int) -> float:
    """A fraction of the image whose `int(f * grid)` (truncated toward zero) is `value`."""
    return (value + (0.5 if value >= 0 else -0.5)) / grid


@dataclass
class ReleasedEpisode:
    """An input episode trimmed to the release's frames, the labels and per-frame columns the release
    fixes, and counts for the build report."""

    episode: Episode
    ecot_record: dict[str, Any] | None
    labels: TrajectoryLabels | None = None  # from the Emma-X samples; None: labelled as usual
    gripper_px: np.ndarray | None = None  # (T, 2) fractions
    columns: list[dict[str, Any]] = field(default_factory=list)  # per frame
    subtasks: tuple[str, ...] = ()  # per segment, for ECoT's PLAN where ECoT's release has none
    reasons: tuple[str, ...] = ()
    counts: Counter = field(default_factory=Counter)

    @property
    def annotated(self) -> bool:
        """Whether the subtasks and reasons come from the release (no annotator needed)."""
        return self.labels is not None

    def set_samples(self, samples: list[EmmaSample], tag: str) -> None:
        """Labels, pixels and Emma columns from the Emma-X samples (one per kept frame)."""
        length = len(samples)
        index = {s.frame: t for t, s in enumerate(samples)}
        targets = [s.frame + s.span for s in samples]
        lookahead = np.array([index.get(target, length) for target in targets], dtype=np.int64)
        segments = self._segments(samples, targets, tag)
        motion = np.array([_motion_vector(s.delta_full_state) for s in samples])
        self.labels = TrajectoryLabels(segments, lookahead, motion, [s.movement or "" for s in samples])
        starts = np.flatnonzero(np.diff(segments, prepend=-1) != 0)
        self.subtasks = tuple(samples[t].subtask or "" for t in starts)
        self.reasons = tuple(samples[t].reason or "" for t in starts)
        self.gripper_px = np.array([self._pixel(s.gripper, s.frame) for s in samples], dtype=np.float32)
        self.counts["frames"] += length
        for t, sample in enumerate(samples):
            prompt_renders = sample.instruction == self.episode.instruction and sample.gripper is not None
            self.counts["verbatim prompt"] += not prompt_renders
            self.counts["verbatim reasoning"] += not sample.renders
            self.columns.append(
                {
                    schema.SUBTASK: sample.subtask or "",
                    schema.REASON: sample.reason or "",
                    schema.MOTION_PLAN: sample.movement or "",
                    schema.LOOKAHEAD_GRIPPER_PX: np.array(
                        self._pixel(sample.gripper_next, targets[t]), dtype=np.float32
                    ),
                    schema.POLICY_BINS: json.dumps(sample.policy_bins),
                    schema.VERBATIM_PROMPT: "" if prompt_renders else sample.user,
                    schema.VERBATIM_REASONING: "" if sample.renders else sample.answer,
                }
            )

    @staticmethod
    def _segments(samples: list[EmmaSample], targets: list[int], tag: str) -> np.ndarray:
        """Segment ids (module docstring): a new segment where the look-ahead frame (or, for
        `single_policy`, the subtask or reason) changes."""
        keys = [(s.subtask, s.reason) for s in samples] if tag == "single_policy" else targets
        changes = [t > 0 and keys[t] != keys[t - 1] for t in range(len(samples))]
        return np.cumsum(changes).astype(np.int64)

    def _pixel(self, grid224: tuple[int, int] | None, frame: int) -> tuple[float, float]:
        """A fraction pair for a release pixel: ECoT's 256-grid pixel of `frame` where it gives the
        release's 224-grid value, else the 224-grid value itself; NaN when there is none."""
        if grid224 is None:
            return (np.nan, np.nan)
        ecot = ecot_release.gripper_pixel(self.ecot_record, frame) if self.ecot_record else None
        if ecot is not None and tuple(int(v * EMMA_GRID / ECOT_GRID) for v in ecot) == tuple(grid224):
            return (ecot[0] / ECOT_GRID, ecot[1] / ECOT_GRID)
        if ecot is not None:
            self.counts["ECoT pixel differs from the release's"] += 1
        return (_grid_fraction(grid224[0], EMMA_GRID), _grid_fraction(grid224[1], EMMA_GRID))

    def set_ecot(self, record: dict[str, Any], frames: list[int]) -> None:
        """ECoT's tag values (and, without Emma-X samples, its pixels) for the kept frames."""
        if not self.columns:
            self.columns = [{} for _ in frames]
            track = [ecot_release.gripper_pixel(record, frame) for frame in frames]
            self.gripper_px = np.array(
                [(np.nan, np.nan) if xy is None else (xy[0] / ECOT_GRID, xy[1] / ECOT_GRID) for xy in track],
                dtype=np.float32,
            )
        for columns, frame in zip(self.columns, frames, strict=True):
            values = ecot_release.step_values(record, frame)
            if values is None:
                self.counts["ECoT steps without reasoning"] += 1
                values = dict.fromkeys(ECOT_TAG_COLUMNS, "")
            self.counts["ECoT values holding '@'"] += any("@" in value for value in values.values())
            columns.update({ECOT_TAG_COLUMNS[key]: value for key, value in values.items()})

    def apply(self, frames: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The builder's frame dicts with the release's column values put in."""
        for frame, columns in zip(frames, self.columns, strict=True):
            frame.update(columns)
        return frames


def _motion_vector(delta_full_state: list[float]) -> list[float]:
    """The release's `delta_full_state` (xyz change in m, target roll/pitch/yaw in rad, target gripper) in
    our motion units: mm, degrees, gripper."""
    delta = np.asarray(delta_full_state, dtype=np.float64)
    return [*(delta[:3] * 1000), *np.degrees(delta[3:6]), delta[6]]
