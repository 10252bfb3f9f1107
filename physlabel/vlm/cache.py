"""Content-addressed cache of model calls in SQLite, shared by processes and threads.

The key hashes everything that determines an answer: image bytes, prompt text and version,
backend, model and generation parameters. A rerun, or a restart after a kill, answers
finished calls from here and never repeats them.
"""
from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any, Callable, TypeVar

T = TypeVar("T")


def _when_unlocked(fn: Callable[[], T], attempts: int = 40) -> T:
    """Run an SQLite statement, retrying while another process holds the lock. The busy
    timeout covers most waits, but some lock upgrades (switching to WAL, a first CREATE
    while another process writes) report SQLITE_BUSY at once."""
    for attempt in range(attempts):
        try:
            return fn()
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) and "busy" not in str(exc) or attempt == attempts - 1:
                raise
            time.sleep(min(0.02 * (attempt + 1), 0.5))
    raise AssertionError("unreachable")


def cache_key(*, images: list[bytes], prompt: str, prompt_version: str, backend: str, model: str,
              params: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for part in (prompt_version, backend, model, json.dumps(params, sort_keys=True), prompt):
        h.update(part.encode())
        h.update(b"\x00")
    for image in images:
        h.update(hashlib.sha256(image).digest())
    return h.hexdigest()


class CallCache:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        _when_unlocked(lambda: self._conn().execute(
            "CREATE TABLE IF NOT EXISTS calls (key TEXT PRIMARY KEY, value TEXT NOT NULL, "
            "created REAL DEFAULT (julianday('now')))"))

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=60, isolation_level=None)
            _when_unlocked(lambda: conn.execute("PRAGMA journal_mode=WAL"))  # readers never block the writer
            conn.execute("PRAGMA synchronous=NORMAL")
            self._local.conn = conn
        return conn

    def get(self, key: str) -> dict[str, Any] | None:
        row = _when_unlocked(lambda: self._conn().execute("SELECT value FROM calls WHERE key = ?", (key,)).fetchone())
        return json.loads(row[0]) if row else None

    def put(self, key: str, value: dict[str, Any]) -> None:
        data = json.dumps(value)
        _when_unlocked(lambda: self._conn().execute("INSERT OR REPLACE INTO calls (key, value) VALUES (?, ?)", (key, data)))

    def __len__(self) -> int:
        return self._conn().execute("SELECT COUNT(*) FROM calls").fetchone()[0]

    def __getstate__(self):  # picklable for process pools: reconnect in the child
        return {"path": self.path}

    def __setstate__(self, state):
        self.path = state["path"]
        self._local = threading.local()
