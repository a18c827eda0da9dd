"""Last pass over a built dataset's parquet files: restore NaN columns, add LeRobot's language columns.

LeRobot's aggregation (used to merge parts and shards) writes NaN floats as nulls, so the
NaN-until-filled gripper columns are restored here. The same pass derives LeRobot's native
`language_persistent` rows from the Emma columns (a `motion` row at each segment start, plus `subtask`
rows and one `plan` row once subtasks are annotated), so LeRobot's own language tools see them too.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from lerobot.datasets.io_utils import load_info, write_info, write_table_one_row_group_per_episode
from lerobot.datasets.language import LANGUAGE_EVENTS, LANGUAGE_PERSISTENT, language_feature_info

from lerobot_emma import schema


def _nan_restored(table: pa.Table, column: str) -> pa.Table:
    values = table.column(column).combine_chunks()
    width = schema.EMMA_FEATURES[column][0]["shape"][0]
    flat = pc.fill_null(values.flatten(), np.float32("nan")).cast(pa.float32())
    fixed = pa.FixedSizeListArray.from_arrays(flat, width)
    return table.set_column(table.schema.get_field_index(column), column, fixed)


def _row(style: str, content: str, timestamp: float) -> dict:
    return {"role": "assistant", "content": content, "style": style, "timestamp": timestamp, "camera": None,
            "tool_calls": None}  # fmt: skip


def persistent_rows(segments: np.ndarray, timestamps: np.ndarray, motions: list, subtasks: list) -> list:
    """Rows of one episode: each takes effect at its segment's first frame and holds until the next."""
    starts = np.flatnonzero(np.diff(segments, prepend=-1) != 0)
    rows = []
    for start in starts.tolist():
        stamp = float(timestamps[start])  # the float32 parquet value, so LeRobot matches it exactly
        rows.append(_row("motion", motions[start], stamp))
        if subtasks[start]:
            rows.append(_row("subtask", subtasks[start], stamp))
    if any(subtasks[s] for s in starts):
        plan = "\n".join(f"{i + 1}. {subtasks[s]}" for i, s in enumerate(starts.tolist()) if subtasks[s])
        rows.append(_row("plan", plan, float(timestamps[0])))
    return sorted(rows, key=lambda r: (r["timestamp"], r["style"]))


def _with_language_columns(table: pa.Table) -> pa.Table:
    episodes = table.column("episode_index").to_numpy()
    segments = table.column(schema.SEGMENT_INDEX).to_numpy()
    timestamps = table.column("timestamp").to_numpy()
    motions = table.column(schema.MOTION_PLAN).to_pylist()
    subtasks = table.column(schema.SUBTASK).to_pylist()
    bounds = np.flatnonzero(np.diff(episodes, prepend=-1, append=-1) != 0)
    per_frame: list[list[dict]] = []
    for begin, end in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        rows = persistent_rows(
            segments[begin:end], timestamps[begin:end], motions[begin:end], subtasks[begin:end]
        )
        per_frame.extend([rows] * (end - begin))
    for name in (LANGUAGE_PERSISTENT, LANGUAGE_EVENTS):
        if name in table.column_names:
            table = table.drop_columns(name)
    # pyarrow infers the struct type, as LeRobot's own language writer does
    table = table.append_column(LANGUAGE_PERSISTENT, pa.array(per_frame))
    return table.append_column(LANGUAGE_EVENTS, pa.array([[] for _ in range(table.num_rows)]))


def finish_dataset(root: Path) -> None:
    """Rewrite each data file once (atomically) and declare the language columns in `meta/info.json`."""
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        for column in schema.NAN_UNTIL_FILLED:
            table = _nan_restored(table, column)
        partial = path.with_name(path.name + ".partial")
        write_table_one_row_group_per_episode(_with_language_columns(table), partial)
        os.replace(partial, path)
    info = load_info(root)
    info.features = {**info.features, **language_feature_info()}
    write_info(info, root)
