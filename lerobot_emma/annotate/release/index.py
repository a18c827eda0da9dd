"""An on-disk index of a released annotation file, keyed by trajectory: built once, streaming, then shared.

The released files are several GB of JSON. They are read once with a streaming parser (ijson), record by
record, into SQLite rows keyed by (trajectory, frame), so memory stays flat whatever the file's size and
every dataset shard task looks up only its own episodes. The index is named after the file's path, size
and modification time, so a changed file is indexed afresh; it is written to a `.partial` file and renamed
when complete, under a lock, so concurrent shard tasks build it once and never read half of one.

Records the reader rejects (a wrong type, an oversized string, an unreadable key) and duplicate keys are
kept in the index with the sample's position and why, for the build report. A file that is not JSON to
its end (truncated, or not UTF-8) is an error naming the file, the byte and the last good sample.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sqlite3
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from lerobot_emma.utils.progress import progress

INDEX_VERSION = 2
MIB = 1 << 20
_SCHEMA = (
    # bodies are zlib-compressed JSON: the index is then a sixth of the file's size, not twice it
    "CREATE TABLE records (trajectory TEXT NOT NULL, frame INTEGER NOT NULL, body BLOB NOT NULL,"
    " UNIQUE (trajectory, frame))",
    "CREATE TABLE rejected (sample INTEGER NOT NULL, trajectory TEXT, reason TEXT NOT NULL)",
    "CREATE INDEX rejected_by_trajectory ON rejected (trajectory)",
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
)


class ReleaseFileError(ValueError):
    """A released file that cannot be read as a whole (not JSON to its end, not UTF-8, empty)."""


@dataclass(frozen=True)
class Record:
    """One record of a released file: `frame` is the frame it annotates (-1 for a whole trajectory)."""

    sample: int  # its position in the file, for messages
    trajectory: str  # `<file_path>|<episode_id>`, our `Episode.key`
    frame: int
    body: dict[str, Any]


@dataclass(frozen=True)
class Rejected:
    """A record the reader could not use, and why."""

    sample: int
    trajectory: str | None
    reason: str


Reader = Callable[[BinaryIO], Iterator[Record | Rejected]]


class _CountingReader:
    """A binary file that reports bytes read to a progress bar (ijson reads in chunks)."""

    def __init__(self, stream: BinaryIO, bar: Any) -> None:
        self.stream, self.bar, self.offset = stream, bar, 0

    def read(self, size: int = -1) -> bytes:
        data = self.stream.read(size)
        before, self.offset = self.offset, self.offset + len(data)
        self.bar.update(self.offset // MIB - before // MIB)  # whole MiB
        return data


def default_index_dir() -> Path:
    """`$XDG_CACHE_HOME/lerobot_emma/release_index` (default `~/.cache/...`): shared by every build."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "lerobot_emma" / "release_index"


def index_path(source: Path, kind: str, index_dir: Path | None) -> Path:
    """Where the index of `source` lives: its name digests the path, size and modification time."""
    stat = source.stat()
    digest = hashlib.sha256(
        f"{INDEX_VERSION}|{kind}|{source.resolve()}|{stat.st_size}|{stat.st_mtime_ns}".encode()
    ).hexdigest()[:20]
    return (index_dir or default_index_dir()) / f"{kind}-{source.stem}-{digest}.sqlite"


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def ensure_index(source: Path, kind: str, reader: Reader, index_dir: Path | None = None) -> Path:
    """The index of `source` (built now if there is none yet): its path."""
    if not source.is_file():
        raise FileNotFoundError(f"released {kind} file not found: {source}")
    path = index_path(source, kind, index_dir)
    if path.exists():
        return path
    with _locked(path):
        if path.exists():  # another task built it while this one waited
            return path
        partial = path.with_suffix(".partial")
        partial.unlink(missing_ok=True)
        try:
            _build(source, kind, reader, partial)
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
        os.replace(partial, path)
    return path


def _build(source: Path, kind: str, reader: Reader, target: Path) -> None:
    db = sqlite3.connect(target)
    try:
        for statement in _SCHEMA:
            db.execute(statement)
        counts = {"records": 0, "rejected": 0, "duplicates": 0}
        size_mib = source.stat().st_size // MIB
        with (
            open(source, "rb") as raw,
            progress(total=size_mib, desc=f"indexing {source.name}", unit="MiB") as bar,
        ):
            stream = _CountingReader(raw, bar)
            last = -1
            try:
                for item in reader(stream):  # type: ignore[arg-type]
                    last = item.sample
                    _store(db, item, counts)
            except ReleaseFileError:
                raise
            except Exception as error:  # ijson's errors: truncated JSON, invalid UTF-8, not JSON
                raise ReleaseFileError(
                    f"{source}: not readable JSON at byte {stream.offset} (after sample {last}): "
                    f"{type(error).__name__}: {error}"
                ) from error
        if not counts["records"] and not counts["rejected"]:
            raise ReleaseFileError(f"{source}: no {kind} records found (is it the right file?)")
        meta = {"kind": kind, "source": str(source), **{k: str(v) for k, v in counts.items()}}
        db.executemany("INSERT INTO meta VALUES (?, ?)", meta.items())
        db.commit()
    finally:
        db.close()


def _store(db: sqlite3.Connection, item: Record | Rejected, counts: dict[str, int]) -> None:
    if isinstance(item, Rejected):
        counts["rejected"] += 1
        db.execute("INSERT INTO rejected VALUES (?, ?, ?)", (item.sample, item.trajectory, item.reason))
        return
    body = zlib.compress(json.dumps(item.body, ensure_ascii=False, separators=(",", ":")).encode(), 1)
    cursor = db.execute("INSERT OR IGNORE INTO records VALUES (?, ?, ?)", (item.trajectory, item.frame, body))
    if cursor.rowcount:
        counts["records"] += 1
    else:
        counts["duplicates"] += 1
        reason = f"duplicate key (frame {item.frame}): the first one is kept"
        db.execute("INSERT INTO rejected VALUES (?, ?, ?)", (item.sample, item.trajectory, reason))


class ReleaseIndex:
    """Read-only lookups in an index built by `ensure_index` (one connection per process)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, check_same_thread=False)
        self.meta = dict(self._db.execute("SELECT key, value FROM meta"))

    def records(self, trajectory: str) -> dict[int, dict[str, Any]]:
        """Frame -> record body of one trajectory ({} when the release has none)."""
        rows = self._db.execute("SELECT frame, body FROM records WHERE trajectory = ?", (trajectory,))
        return {frame: json.loads(zlib.decompress(body)) for frame, body in rows}

    def rejected(self, trajectory: str) -> list[str]:
        """Why records of this trajectory were rejected or duplicated, each naming its sample."""
        rows = self._db.execute(
            "SELECT sample, reason FROM rejected WHERE trajectory = ? ORDER BY sample", (trajectory,)
        )
        return [f"sample {sample}: {reason}" for sample, reason in rows]

    def trajectories(self) -> Iterator[str]:
        for (trajectory,) in self._db.execute("SELECT DISTINCT trajectory FROM records ORDER BY trajectory"):
            yield trajectory

    def unkeyed_rejections(self) -> list[str]:
        """Rejected records with no readable trajectory key."""
        rows = self._db.execute(
            "SELECT sample, reason FROM rejected WHERE trajectory IS NULL ORDER BY sample"
        )
        return [f"sample {sample}: {reason}" for sample, reason in rows]

    def close(self) -> None:
        self._db.close()
