"""Importers of released annotations: Emma-X-GCOT's samples (`--annotations.*`) and ECoT's embodied features
(`--ecot_features.*`), so a dataset trains on exactly the text the released checkpoints were trained on.

Each file is indexed once, streaming (`index.py`); `match.py` matches an input episode to its records and
says which frames, labels and column values the release fixes.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from lerobot_emma.annotate.release import ecot, emma_x
from lerobot_emma.annotate.release.index import ReleaseFileError, ReleaseIndex, ensure_index
from lerobot_emma.annotate.release.match import ReleasedEpisode, ReleaseLookup, ReleaseMismatch

SOURCES = ("none", "emma_x_gcot")


@dataclass
class ReleasedAnnotationsConfig:
    """`--annotations.*`: the Emma-X-GCOT release as the source of the Emma columns."""

    # `emma_x_gcot` reads `declare-lab/Emma-X-GCOT`; `none` (default) annotates with `--annotator.*`.
    source: str = "none"
    # `second_version.json`, or a folder holding `<tag>/second_version.json` (or `dataset/<tag>/...`, the
    # Hub repository's layout).
    path: Path | None = None
    # Which of the release's three sample sets: `aug_multiple_policy` (the default, what the checkpoint was
    # trained on: a sample per frame, its POLICIES the actions up to the look-ahead frame),
    # `multiple_policy` (a sample per segment) or `single_policy` (a sample per frame, one action).
    tag: str = "aug_multiple_policy"
    # Where the file's index goes (built once, reused by every build); None = ~/.cache/lerobot_emma.
    index_dir: Path | None = None

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"annotations.source must be one of {SOURCES}, got {self.source!r}")
        if self.tag not in emma_x.TAGS:
            raise ValueError(f"annotations.tag must be one of {emma_x.TAGS}, got {self.tag!r}")
        if self.source != "none" and self.path is None:
            raise ValueError(
                "--annotations.source=emma_x_gcot needs --annotations.path=<second_version.json or folder>"
            )

    def file(self) -> Path:
        """The samples file `path` names."""
        path = Path(self.path)  # type: ignore[arg-type]
        if path.is_file():
            return path
        for candidate in (path / self.tag / emma_x.FILE_NAME, path / "dataset" / self.tag / emma_x.FILE_NAME):
            if candidate.is_file():
                return candidate
        raise FileNotFoundError(
            f"no {emma_x.FILE_NAME} at {path}, {path / self.tag} or {path / 'dataset' / self.tag} "
            f"(--annotations.path, --annotations.tag={self.tag})"
        )

    def statistics(self) -> Path | None:
        """The release's `dataset_statistics.json` beside the samples, if there is one."""
        candidate = self.file().with_name(emma_x.STATISTICS)
        return candidate if candidate.is_file() else None


@dataclass
class EcotFeaturesConfig:
    """`--ecot_features.*`: ECoT's `embodied_features_bridge.json`, for ECoT's tags and the gripper track."""

    path: Path | None = None
    index_dir: Path | None = None  # None = ~/.cache/lerobot_emma


def open_lookup(
    annotations: ReleasedAnnotationsConfig, features: EcotFeaturesConfig, trailing_steps_dropped: int
) -> ReleaseLookup | None:
    """The indexes of the configured releases (built now if needed), or None when neither is configured."""
    emma = None
    if annotations.source != "none":
        emma = ReleaseIndex(
            ensure_index(annotations.file(), "emma_x", emma_x.read_samples, annotations.index_dir)
        )
    ecot_index = None
    if features.path is not None:
        ecot_index = ReleaseIndex(
            ensure_index(Path(features.path), "ecot", ecot.read_episodes, features.index_dir)
        )
    if emma is None and ecot_index is None:
        return None
    return ReleaseLookup(emma, ecot_index, annotations.tag, trailing_steps_dropped)


def unmatched_trajectories(lookup: ReleaseLookup, seen: set[str]) -> Iterator[str]:
    """Trajectories a release annotates that are not among the input episodes `seen`."""
    indexes = [index for index in (lookup.emma_x, lookup.ecot) if index is not None]
    found = sorted({trajectory for index in indexes for trajectory in index.trajectories()} - seen)
    yield from found


__all__ = [
    "EcotFeaturesConfig",
    "ReleaseFileError",
    "ReleaseIndex",
    "ReleaseLookup",
    "ReleaseMismatch",
    "ReleasedAnnotationsConfig",
    "ReleasedEpisode",
    "open_lookup",
    "unmatched_trajectories",
]
