"""BridgeV2 readers: RLDS / TFDS TFRecord shards to `Episode`s, with no TensorFlow dependency."""

from lerobot_emma.bridge.raw import (
    InvalidTrajectoryError,
    iter_raw_candidates,
    iter_raw_trajectories,
    read_raw,
    read_raw_trajectory,
)
from lerobot_emma.bridge.rlds import episode_from_example, iter_rlds_candidates, read_rlds, shard_paths
from lerobot_emma.bridge.tfrecord import CorruptRecordError, iter_records, parse_example
from lerobot_emma.utils.safe_pickle import UnsafePickleError, load_pickle

__all__ = [
    "CorruptRecordError",
    "InvalidTrajectoryError",
    "UnsafePickleError",
    "episode_from_example",
    "iter_raw_candidates",
    "iter_raw_trajectories",
    "iter_records",
    "iter_rlds_candidates",
    "load_pickle",
    "parse_example",
    "read_raw",
    "read_raw_trajectory",
    "read_rlds",
    "shard_paths",
]
