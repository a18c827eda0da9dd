"""Datasets compared frame by frame, whatever order their episodes were written in (sharded builds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_emma import schema

# Counters that follow the order episodes were merged in, not their content (the task's text is compared).
ORDER_FREE = ("index", "episode_index", "task_index")
PROVENANCE = [schema.SOURCE_FILE, schema.SOURCE_EPISODE_ID, schema.SOURCE_STEP]


def provenance_rows(root: Path, repo_id: str) -> pa.Table:
    """Every frame of a dataset with its task's text, in provenance order (source file, episode, step)."""
    table = pa.concat_tables([pq.read_table(path) for path in sorted((root / "data").rglob("*.parquet"))])
    tasks = LeRobotDataset(repo_id, root=root).meta.tasks
    text = dict(zip(tasks["task_index"], tasks.index, strict=True))
    table = table.append_column("task", pa.array([text[i] for i in table["task_index"].to_pylist()]))
    return table.sort_by([(name, "ascending") for name in PROVENANCE])


def assert_same_rows(found: Path, expected: Path, repo_id: str) -> None:
    """Every column but the global counters equal, frame by frame (NaN equals NaN), and LeRobot loads it."""
    left, right = provenance_rows(found, repo_id), provenance_rows(expected, repo_id)
    assert sorted(left.column_names) == sorted(right.column_names)
    assert left.num_rows == right.num_rows
    for name in right.column_names:
        if name not in ORDER_FREE:
            np.testing.assert_equal(left[name].to_pylist(), right[name].to_pylist(), err_msg=name)
    LeRobotDataset(repo_id, root=found)[0]
