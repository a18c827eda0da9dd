"""Stream BridgeV2 RLDS (`bridge_dataset` 1.0.0) TFDS shards as `Episode`s, without TensorFlow.

TFDS flattens one RLDS episode into one `tf.train.Example`: step features are lists of T values
(`steps/observation/state` = 7T floats, `steps/observation/image_k` = T JPEGs, ...), episode metadata
are lists of length 1. Shards are read one record at a time so the 124 GB dataset never sits in memory.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np
from PIL import Image

from lerobot_emma.bridge.tfrecord import CorruptRecordError, FeatureValue, iter_record_slots, parse_example
from lerobot_emma.episode import Episode, EpisodeCandidate

BRIDGE_FPS = 5.0
STATE_DIM = 7  # state: xyz + rpy + gripper; action: delta xyz + delta rpy + gripper
CAMERAS = ("image_0", "image_1", "image_2", "image_3")
_MAX_NAMED_MISSING = 5


def _shard_name(template: str, info: dict, split: str, index: int, num_shards: int) -> str:
    return template.format(
        DATASET=info["name"],
        SPLIT=split,
        FILEFORMAT=info.get("fileFormat", "tfrecord"),
        SHARD_INDEX=f"{index:05d}",
        NUM_SHARDS=f"{num_shards:05d}",
        SHARD_X_OF_Y=f"{index:05d}-of-{num_shards:05d}",
    )


def shard_paths(data_dir: str | Path, split: str = "train") -> list[tuple[Path, int]]:
    """(shard path, episode count) of a split, from `dataset_info.json`; fails early if any shard is absent.

    Checking up front means a partial download is reported before hours of conversion, not at its end.
    """
    data_dir = Path(data_dir)
    if not (data_dir / "dataset_info.json").is_file():
        raise FileNotFoundError(
            f"{data_dir}: no dataset_info.json; the RLDS folder is the version folder that holds it and the "
            "TFRecord shards (for example .../bridge_dataset/1.0.0)"
        )
    info = json.loads((data_dir / "dataset_info.json").read_text())
    splits = {entry["name"]: entry for entry in info["splits"]}
    if split not in splits:
        raise ValueError(f"{data_dir}: no split {split!r} in dataset_info.json (has {sorted(splits)})")
    entry = splits[split]
    lengths = [int(n) for n in entry["shardLengths"]]
    template = entry.get("filepathTemplate", "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}")
    paths = [data_dir / _shard_name(template, info, split, i, len(lengths)) for i in range(len(lengths))]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        named = ", ".join(missing[:_MAX_NAMED_MISSING])
        more = f" and {len(missing) - _MAX_NAMED_MISSING} more" if len(missing) > _MAX_NAMED_MISSING else ""
        raise FileNotFoundError(
            f"{data_dir}: split {split!r} is missing {len(missing)} of {len(paths)} shards: {named}{more}"
        )
    return list(zip(paths, lengths, strict=True))


def _single(features: dict[str, FeatureValue], name: str) -> bytes | np.generic:
    values = features[name]
    if len(values) != 1:
        raise ValueError(f"feature {name!r} has {len(values)} values, expected 1")
    return values[0]


def _step_vectors(features: dict[str, FeatureValue], name: str) -> np.ndarray:
    values = features[name]
    if not isinstance(values, np.ndarray) or values.dtype != np.float32 or values.size % STATE_DIM:
        raise ValueError(f"feature {name!r} is not a float list of {STATE_DIM} x T values")
    return values.reshape(-1, STATE_DIM)


def _decode_camera(jpegs: list[bytes]) -> np.ndarray:
    return np.stack([np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB")) for jpeg in jpegs])


def _present_cameras(features: dict[str, FeatureValue], num_steps: int) -> dict[str, np.ndarray]:
    """Decoded cameras, minus those that are all black: Bridge writes zeros for a missing camera and its
    `has_image_*` flags are always False, so the pixels are the only reliable signal."""
    images = {}
    for camera in CAMERAS:
        jpegs = features.get(f"steps/observation/{camera}")
        if jpegs is None:
            continue
        if len(jpegs) != num_steps:
            raise ValueError(f"{camera} has {len(jpegs)} frames for {num_steps} steps")
        frames = _decode_camera(jpegs)
        if frames.any():
            images[camera] = frames
    return images


def episode_from_example(features: dict[str, FeatureValue], decode_images: bool = True) -> Episode:
    """Map one decoded RLDS episode Example to an `Episode`; KeyError/ValueError/OSError if malformed.

    `decode_images=False` leaves `Episode.images` empty, for stages that only need states and actions.
    """
    states = _step_vectors(features, "steps/observation/state")
    actions = _step_vectors(features, "steps/action")
    num_steps = len(states)
    if num_steps == 0 or len(actions) != num_steps:
        raise ValueError(f"{num_steps} states and {len(actions)} actions, expected the same non-zero count")
    return Episode(
        instruction=features["steps/language_instruction"][0].decode("utf-8"),
        states=states,
        actions=actions,
        images=_present_cameras(features, num_steps) if decode_images else {},
        fps=BRIDGE_FPS,
        source=_single(features, "episode_metadata/file_path").decode("utf-8"),
        episode_id=int(_single(features, "episode_metadata/episode_id")),
        steps=np.arange(num_steps, dtype=np.int64),
    )


def _load_record(slot: bytes | CorruptRecordError, where: str, decode_images: bool) -> Episode:
    """The episode in a record: `CorruptRecordError` if the bytes are damaged, `ValueError` if they are
    intact but not a well-formed Bridge episode (missing feature, length mismatch, bad JPEG)."""
    if isinstance(slot, CorruptRecordError):
        raise slot
    features = parse_example(slot)
    try:
        return episode_from_example(features, decode_images)
    except KeyError as e:
        raise ValueError(f"{where}: missing feature {e}") from e
    except (ValueError, OSError) as e:
        raise ValueError(f"{where}: {e}") from e


def _fail(error: CorruptRecordError, decode_images: bool) -> Episode:
    raise error


def _shard_candidates(path: Path, expected: int, first_ordinal: int) -> Iterator[EpisodeCandidate]:
    """One candidate per declared record; records the file lacks come back as one failing candidate, and
    records beyond the declared count are not read (their ordinals would belong to the next shard)."""
    count = 0
    for index, slot in enumerate(iter_record_slots(path)):
        if index >= expected:
            break
        where = f"{path}: record {index}"
        yield EpisodeCandidate(first_ordinal + index, where, partial(_load_record, slot, where))
        count = index + 1
    if count < expected:
        error = CorruptRecordError(
            f"{path}: {count} records, dataset_info.json declares {expected} "
            f"(records {count}..{expected - 1} lost)"
        )
        yield EpisodeCandidate(first_ordinal + count, f"{path}: record {count}", partial(_fail, error))


def iter_rlds_candidates(data_dir: str | Path, split: str = "train") -> Iterator[EpisodeCandidate]:
    """Every episode of a split as a lazily decoded candidate, in shard order.

    Ordinals follow the record counts declared in `dataset_info.json`, so they stay the same when a shard
    is damaged. A record that fails its checksum or does not decode fails only its own candidate; broken
    framing fails the candidate at that point and the rest of that shard is lost (reported once).
    Missing shards raise FileNotFoundError here, before anything is read.
    """
    shards = shard_paths(data_dir, split)
    offsets = np.cumsum([0] + [expected for _, expected in shards])
    return (
        candidate
        for (path, expected), first in zip(shards, offsets.tolist(), strict=False)
        for candidate in _shard_candidates(path, expected, first)
    )


def read_rlds(data_dir: str | Path, split: str = "train", decode_images: bool = True) -> Iterator[Episode]:
    """Yield the episodes of a split one at a time, in shard order (images decoded unless told not to).

    Missing shards raise FileNotFoundError at call time; a truncated or checksum-failing record raises
    `CorruptRecordError`, a malformed episode `ValueError`, each naming the shard and record index.
    """
    candidates = iter_rlds_candidates(data_dir, split)
    return (candidate.load(decode_images) for candidate in candidates)
