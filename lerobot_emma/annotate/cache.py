"""SQLite cache of validated answers, so a rerun never asks the VLM again for an episode it answered.

Rows are keyed by (episode key, prompt digest over text and images, backend, model) and hold only the
validated answer (e.g. subtasks and reasons, or move reasons); failures and API keys are never stored.
Caches written before the `answers` table (subtasks and reasons in an `annotations` table) are read too.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from pathlib import Path

_SCHEMA = """
CREATE TABLE IF NOT EXISTS answers (
    episode_key TEXT NOT NULL,
    prompt_hash TEXT NOT NULL,
    backend TEXT NOT NULL,
    model TEXT NOT NULL,
    labels TEXT NOT NULL,
    PRIMARY KEY (episode_key, prompt_hash, backend, model)
)
"""
_LEGACY = """
INSERT OR IGNORE INTO answers
SELECT episode_key, prompt_hash, backend, model, '[' || subtasks || ',' || reasons || ']' FROM annotations
"""

CacheKey = tuple[str, str, str, str]  # (episode key, prompt hash, backend, model)
Labels = tuple[tuple[str, ...], ...]


class AnnotationCache:
    """Thread-safe: one connection, serialised by a lock (writes are tiny next to a VLM call)."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(path, check_same_thread=False)
        with self._lock, self._db:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(_SCHEMA)
            tables = {row[0] for row in self._db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if "annotations" in tables:
                self._db.execute(_LEGACY)

    def get(self, key: CacheKey) -> Labels | None:
        with self._lock:
            row = self._db.execute(
                "SELECT labels FROM answers"
                " WHERE episode_key = ? AND prompt_hash = ? AND backend = ? AND model = ?",
                key,
            ).fetchone()
        if row is None:
            return None
        return tuple(tuple(values) for values in json.loads(row[0]))

    def put(self, key: CacheKey, labels: Labels) -> None:
        with self._lock, self._db:
            self._db.execute(
                "INSERT OR REPLACE INTO answers VALUES (?, ?, ?, ?, ?)",
                (*key, json.dumps([list(values) for values in labels])),
            )

    def close(self) -> None:
        with self._lock:
            self._db.close()
