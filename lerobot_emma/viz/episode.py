"""One dataset episode as plain arrays (`EpisodeView`), the input of every drawing function."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.datasets.language import LANGUAGE_EVENTS, LANGUAGE_PERSISTENT
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

from lerobot_emma import schema


@dataclass(frozen=True)
class EpisodeView:
    task: str
    frames: np.ndarray  # (T, H, W, 3) uint8
    states: np.ndarray  # (T, 7)
    actions: np.ndarray  # (T, 7)
    segment_ids: np.ndarray  # (T,)
    lookahead: np.ndarray  # (T,) frame index; the episode's length where the target is past its last frame
    motion_plans: list[str]
    subtasks: list[str]
    reasons: list[str]
    gripper_px: np.ndarray  # (T, 2) image fractions, NaN = unknown
    lookahead_px: np.ndarray  # (T, 2) the gripper at each frame's look-ahead target, NaN = unknown

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def segment_starts(self) -> np.ndarray:
        return np.flatnonzero(np.diff(self.segment_ids, prepend=-1) != 0)


class WithoutLanguage(LeRobotDataset):
    """A LeRobotDataset whose frames leave out LeRobot's language columns (for LeRobot's viewer)."""

    def __getitem__(self, index: int) -> dict:
        item = super().__getitem__(index)
        for key in (LANGUAGE_PERSISTENT, LANGUAGE_EVENTS):
            item.pop(key, None)
        return item


def _open_dataset(dataset: str, episode: int) -> LeRobotDataset:
    """A local dataset folder (with meta/info.json) or a Hub repo id, restricted to one episode."""
    path = Path(dataset)
    if path.exists() and not (path / "meta" / "info.json").is_file():
        raise ValueError(f"{dataset} is a folder but not a LeRobot dataset (no meta/info.json)")
    repo_id, root = (f"local/{path.name}", path) if path.exists() else (dataset, None)
    total = LeRobotDatasetMetadata(repo_id, root=root).total_episodes
    if not 0 <= episode < total:
        raise ValueError(f"episode {episode} out of range: the dataset has {total}")
    return LeRobotDataset(repo_id, root=root, episodes=[episode])


def load_episode(dataset: str, episode: int, camera: str = "image_0") -> EpisodeView:
    """Read episode `episode` of a dataset built by `emma-build-dataset` (frames decoded from `camera`)."""
    data = _open_dataset(dataset, episode)
    key = f"{schema.IMAGE_PREFIX}{camera}"
    if key not in data.meta.features:
        cameras = [
            k.removeprefix(schema.IMAGE_PREFIX)
            for k in data.meta.features
            if k.startswith(schema.IMAGE_PREFIX)
        ]
        raise ValueError(f"no camera {camera!r} in the dataset; it has {cameras}")
    rows = [data[i] for i in range(len(data))]
    if not rows:
        raise ValueError(f"episode {episode} has no frames")

    def column(name: str) -> np.ndarray:
        return np.stack([np.asarray(row[name]) for row in rows])

    frames = (column(key).transpose(0, 2, 3, 1) * 255).round().clip(0, 255).astype(np.uint8)
    return EpisodeView(
        task=rows[0]["task"],
        frames=frames,
        states=column(schema.STATE),
        actions=column(schema.ACTION),
        segment_ids=column(schema.SEGMENT_INDEX).reshape(-1).astype(int),
        lookahead=column(schema.LOOKAHEAD_INDEX).reshape(-1).astype(int),
        motion_plans=[row[schema.MOTION_PLAN] for row in rows],
        subtasks=[row[schema.SUBTASK] for row in rows],
        reasons=[row[schema.REASON] for row in rows],
        gripper_px=column(schema.GRIPPER_PX).astype(np.float32),
        lookahead_px=column(schema.LOOKAHEAD_GRIPPER_PX).astype(np.float32),
    )
