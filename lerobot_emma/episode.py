"""The one currency between pipeline stages: an `Episode` read from some source.

Readers (`lerobot_emma.bridge`) and simulator recorders (`lerobot_emma.envs.recorder`) produce Episodes;
later stages (labels, gripper localisation, annotation, the dataset builder) consume them and never reach
back into the source that made them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass
class Episode:
    """One robot trajectory with its provenance.

    Arrays are time-major with the same length T. `states` and `actions` follow the Bridge
    convention: state = end-effector [x, y, z, roll, pitch, yaw, gripper] (metres, radians,
    gripper 1 = open), action = [dx, dy, dz, droll, dpitch, dyaw, gripper].
    """

    instruction: str
    states: np.ndarray  # (T, 7) float32
    actions: np.ndarray  # (T, 7) float32
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (T, H, W, 3) uint8
    fps: float = 5.0
    source: str = ""  # e.g. RLDS `episode_metadata/file_path`, or a raw trajectory folder
    episode_id: int = 0  # index inside `source` (RLDS `episode_metadata/episode_id`)
    steps: np.ndarray | None = None  # (T,) original step index of each frame; None = 0..T-1
    # (T, 2) gripper (x, y) in the first camera as fractions of width/height, when the source knows it
    # (a simulator projects it exactly); the gripper stage then uses it instead of localising.
    gripper_px: np.ndarray | None = None
    # (T,) name of the scripted-expert phase that chose each frame's action (written as the
    # `provenance.phase` column); None for sources without phases (teleoperation, policies).
    phases: tuple[str, ...] | None = None
    # object name -> (T, 4) box [x0, y0, x1, y1] in the first camera as fractions of width/height, NaN
    # where out of view, when the source knows them (a simulator projects them exactly); ECoT's VISIBLE
    # OBJECTS. None for sources without boxes.
    object_boxes: dict[str, np.ndarray] | None = None

    def __post_init__(self) -> None:
        if self.steps is None:
            self.steps = np.arange(len(self.states), dtype=np.int64)
        tracks = {"gripper_px": self.gripper_px, "phases": self.phases}
        tracks.update({f"object_boxes[{name!r}]": boxes for name, boxes in (self.object_boxes or {}).items()})
        for name, value in tracks.items():
            if value is not None and len(value) != len(self.states):
                raise ValueError(f"{name} has {len(value)} entries for {len(self.states)} frames")

    @property
    def key(self) -> str:
        """Unique id of the episode across a dataset, as Emma-X keys it (`file_path|episode_id`)."""
        return f"{self.source}|{self.episode_id}"

    def __len__(self) -> int:
        return len(self.states)

    def take(self, frames: np.ndarray | slice) -> Episode:
        """The episode at `frames` (indices or a slice) only: every per-frame array selected alike."""
        return replace(
            self,
            states=self.states[frames],
            actions=self.actions[frames],
            images={name: images[frames] for name, images in self.images.items()},
            steps=self.steps[frames],
            gripper_px=None if self.gripper_px is None else self.gripper_px[frames],
            phases=None if self.phases is None else tuple(np.asarray(self.phases, dtype=object)[frames]),
            object_boxes=None
            if self.object_boxes is None
            else {name: boxes[frames] for name, boxes in self.object_boxes.items()},
        )


@dataclass(frozen=True)
class EpisodeCandidate:
    """An episode a reader has found but not decoded yet.

    Decoding can fail (corrupt record, unsafe pickle, missing file): long jobs call `load` in a try block,
    report `where` with the error and go on. `ordinal` is the candidate's position in the reader's fixed
    order, stable across runs over the same input, so jobs can shard and resume on it.
    """

    ordinal: int
    where: str  # e.g. "bridge_dataset-train.tfrecord-00000-of-01024: record 17" or a trajectory folder
    load: Callable[[bool], Episode]  # load(decode_images) -> Episode; raises ValueError or OSError


@dataclass(frozen=True)
class EpisodeSource:
    """Where a dataset build's episodes come from when it is not a BridgeV2 reader (e.g. sim rollouts).

    `candidates()` yields them in a fixed order with stable ordinals (so builds shard and resume), and
    `settings` says what decides their content, for the dataset card and the build report.
    """

    candidates: Callable[[], Iterator[EpisodeCandidate]]
    settings: dict
