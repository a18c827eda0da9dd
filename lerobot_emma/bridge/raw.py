"""Stream raw BridgeV2 trajectory folders (JPEGs + pickles, as collected) as `Episode`s.

Layout: `<collection>/…/<task>/[<NN>/]<YYYY-MM-DD_HH-MM-SS>/raw/traj_group<G>/traj<N>/`, holding
`obs_dict.pkl` (`full_state` (T+1, 7)), `policy_out.pkl` (T actions), optional `lang.txt` and one
`images<k>/im_<t>.jpg` folder per camera (T+1 frames). The pickles are downloaded data, so they are read with
the allowlisting `safe_pickle` loader rather than `pickle.load`.

Alignment follows the Bridge converters (bridge.md §2, `bridgedata_raw_to_numpy.py`), so a raw episode has the
frames its RLDS copy has. Frame t pairs observation `steps[t]` (state and images) with action t:

- every folder: the final observation, which has no action after it, is dropped: T frames,
  `steps = 0..T-1`;
- folders dated before 2021-07-23 (one-step camera lag): the first observation and the last action are
  dropped as well: T-1 frames, frame t = (observation t+1, action t), `steps = 1..T-1`.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Iterator
from datetime import datetime
from functools import partial
from pathlib import Path

import numpy as np
from PIL import Image

from lerobot_emma.bridge.rlds import BRIDGE_FPS, STATE_DIM
from lerobot_emma.episode import Episode, EpisodeCandidate
from lerobot_emma.utils.safe_pickle import load_pickle

LATENCY_FIXED = datetime(2021, 7, 23)  # data collected before this date has a one-step camera lag
DATED_FOLDER_FORMAT = "%Y-%m-%d_%H-%M-%S"
_GROUP = re.compile(r"traj_group\d+")
_TRAJECTORY = re.compile(r"traj(\d+)")
_CAMERA = re.compile(r"images(\d+)")  # not depth_images<k>
_FRAME = re.compile(r"im_(\d+)\.jpg")


class InvalidTrajectoryError(ValueError):
    """A raw trajectory folder that cannot become an Episode; the message names the folder and the problem."""


def _raise(error: OSError) -> None:
    raise error


def _natural_key(path: Path) -> tuple[tuple[str | int, ...], ...]:
    """Compare digit runs as numbers, so traj2 comes before traj10 (collection order)."""
    return tuple(
        tuple(int(token) if token.isdigit() else token for token in re.split(r"(\d+)", part))
        for part in path.parts
    )


def _trajectories_in(raw: Path) -> list[Path]:
    return [
        trajectory
        for group in raw.iterdir()
        if group.is_dir() and _GROUP.fullmatch(group.name)
        for trajectory in group.iterdir()
        if trajectory.is_dir() and _TRAJECTORY.fullmatch(trajectory.name)
    ]


def iter_raw_trajectories(root: str | Path) -> Iterator[Path]:
    """The `…/raw/traj_group*/traj<N>` folders under `root`, in natural sort order.

    Folders whose name contains `lmdb` are skipped, as by every Bridge converter. The walk stops at each
    `raw/`, so the image folders below it (most of the dataset's directory entries) are never listed. The
    walk runs at call time: a missing or unreadable folder raises OSError before any episode is read.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a folder")
    found = []
    for folder, subfolders, _ in root.walk(on_error=_raise, follow_symlinks=True):
        subfolders[:] = [name for name in subfolders if "lmdb" not in name]
        if folder.name == "raw":
            found.extend(_trajectories_in(folder))
            subfolders.clear()
    return iter(sorted(found, key=_natural_key))


def _layout(trajectory: Path) -> tuple[int, bool]:
    """(episode id N of `traj<N>`, whether the dated folder above `raw/` predates the latency fix)."""
    match = _TRAJECTORY.fullmatch(trajectory.name)
    group, raw = trajectory.parent, trajectory.parent.parent
    if not match or not _GROUP.fullmatch(group.name) or raw.name != "raw":
        raise ValueError("not a raw/traj_group<G>/traj<N> folder")
    dated = raw.parent.name
    try:
        collected = datetime.strptime(dated, DATED_FOLDER_FORMAT)
    except ValueError:
        raise ValueError(f"dated folder {dated!r} is not named YYYY-MM-DD_HH-MM-SS") from None
    return int(match[1]), collected < LATENCY_FIXED


def _load(trajectory: Path, name: str) -> object:
    path = trajectory / name
    if not path.is_file():
        raise ValueError(f"missing {name}")
    return load_pickle(path)


def _vectors(value: object, what: str, length: str) -> np.ndarray:
    """`value` as a float32 (n, 7) array, or a ValueError saying what it is instead."""
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} is not a numeric array: {e}") from e
    if array.ndim != 2 or array.shape[1] != STATE_DIM:
        raise ValueError(f"{what} has shape {array.shape}, expected ({length}, {STATE_DIM})")
    return array


def _states(obs_dict: object) -> np.ndarray:
    if not isinstance(obs_dict, dict) or "full_state" not in obs_dict:
        raise ValueError("obs_dict.pkl is not a dict with 'full_state'")
    return _vectors(obs_dict["full_state"], "obs_dict.pkl full_state", "T+1")


def _action(entry: object) -> object:
    """New data stores dicts with an `actions` entry, old data the bare array."""
    if not isinstance(entry, dict):
        return entry
    if "actions" not in entry:
        raise ValueError(f"policy_out.pkl entry has no 'actions' (keys {sorted(map(str, entry))})")
    return entry["actions"]


def _actions(policy_out: object) -> np.ndarray:
    if not isinstance(policy_out, list | tuple):
        raise ValueError(f"policy_out.pkl holds a {type(policy_out).__name__}, expected a list")
    return _vectors([_action(entry) for entry in policy_out], "policy_out.pkl actions", "T")


def _frame_paths(camera: Path, count: int) -> list[Path]:
    """`im_<t>.jpg` in numeric order of t (a string sort puts im_10 before im_2); t must run 0..count-1."""
    indexed = {int(match[1]): path for path in camera.iterdir() if (match := _FRAME.fullmatch(path.name))}
    if sorted(indexed) != list(range(count)):
        raise ValueError(
            f"{camera.name} has {len(indexed)} frames, expected im_0..im_{count - 1}.jpg, one per observation"
        )
    return [indexed[t] for t in range(count)]


def _cameras(trajectory: Path, num_observations: int) -> dict[str, list[Path]]:
    """Camera `image_<k>` (named as in RLDS) -> its frame files, checked against the observation count."""
    folders = {}
    for folder in trajectory.iterdir():
        match = _CAMERA.fullmatch(folder.name)
        if match and folder.is_dir():
            folders[int(match[1])] = folder
    if not folders:
        raise ValueError("no images<k> camera folder")
    return {f"image_{k}": _frame_paths(folders[k], num_observations) for k in sorted(folders)}


def _rgb(path: Path) -> np.ndarray:
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def _decode(camera: str, paths: list[Path]) -> np.ndarray:
    try:
        return np.stack([_rgb(path) for path in paths])
    except (OSError, ValueError) as e:
        raise ValueError(f"{camera}: {e}") from e


def _instruction(trajectory: Path) -> str:
    """First line of `lang.txt` that is not a `confidence` annotation; "" without such a file or line."""
    path = trajectory / "lang.txt"
    if not path.is_file():
        return ""
    lines = [
        line.strip() for line in path.read_text(encoding="utf-8").splitlines() if "confidence" not in line
    ]
    return lines[0] if lines else ""


def _episode(trajectory: Path, root: Path, decode_images: bool) -> Episode:
    source = trajectory.relative_to(root).as_posix()
    episode_id, lagged = _layout(trajectory)
    states = _states(_load(trajectory, "obs_dict.pkl"))
    actions = _actions(_load(trajectory, "policy_out.pkl"))
    if len(states) != len(actions) + 1:
        raise ValueError(
            f"mismatched lengths: {len(states)} observations in obs_dict.pkl and {len(actions)} actions in "
            "policy_out.pkl, expected one more observation than actions"
        )
    cameras = _cameras(trajectory, len(states))
    # Observation index of each frame; frame t pairs observation steps[t] with action t (module docstring).
    steps = np.arange(1 if lagged else 0, len(actions), dtype=np.int64)
    if len(steps) == 0:
        raise ValueError(f"no frames left from {len(actions)} actions (camera lag: {lagged})")
    return Episode(
        instruction=_instruction(trajectory),
        states=states[steps],
        actions=actions[: len(steps)],
        images={camera: _decode(camera, [paths[i] for i in steps]) for camera, paths in cameras.items()}
        if decode_images
        else {},
        fps=BRIDGE_FPS,
        source=source,
        episode_id=episode_id,
        steps=steps,
    )


def read_raw_trajectory(path: str | Path, root: str | Path, decode_images: bool = True) -> Episode:
    """Read one trajectory folder; `Episode.source` is its path relative to `root`.

    Raises `InvalidTrajectoryError` (a ValueError) naming the folder for a missing pickle, mismatched lengths,
    a camera with the wrong frame count, an unreadable image, or a corrupt or unsafe pickle (its
    `UnsafePickleError` is the `__cause__`). Camera frame counts are checked even with `decode_images=False`.
    """
    path = Path(path)
    try:
        return _episode(path, Path(root), decode_images)
    except (ValueError, OSError, pickle.UnpicklingError) as e:
        raise InvalidTrajectoryError(f"{path}: {e}") from e


def iter_raw_candidates(root: str | Path) -> Iterator[EpisodeCandidate]:
    """Every trajectory under `root` as a lazily read candidate (`where` = its folder), in
    `iter_raw_trajectories` order; `load` raises `InvalidTrajectoryError` for that trajectory only."""
    root = Path(root)
    paths = iter_raw_trajectories(root)
    return (
        EpisodeCandidate(ordinal, str(path), partial(read_raw_trajectory, path, root))
        for ordinal, path in enumerate(paths)
    )


def read_raw(root: str | Path, decode_images: bool = True) -> Iterator[Episode]:
    """Yield the episodes under `root` one at a time, in `iter_raw_trajectories` order.

    Stops at the first bad trajectory with `InvalidTrajectoryError`; a long run that should skip and report
    bad folders loads `iter_raw_candidates` one by one instead.
    """
    return (candidate.load(decode_images) for candidate in iter_raw_candidates(root))
