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
from pathlib import Path
from typing import Any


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
        with self._conn() as conn:
            conn.execute("CREATE TABLE IF NOT EXISTS calls (key TEXT PRIMARY KEY, value TEXT NOT NULL, "
                         "created REAL DEFAULT (julianday('now')))")

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=60, isolation_level=None)
            conn.execute("PRAGMA journal_mode=WAL")  # readers never block the writer
            conn.execute("PRAGMA synchronous=NORMAL")
            self._local.conn = conn
        return conn

    def get(self, key: str) -> dict[str, Any] | None:
        row = self._conn().execute("SELECT value FROM calls WHERE key = ?", (key,)).fetchone()
        return json.loads(row[0]) if row else None

    def put(self, key: str, value: dict[str, Any]) -> None:
        self._conn().execute("INSERT OR REPLACE INTO calls (key, value) VALUES (?, ?)", (key, json.dumps(value)))

    def __len__(self) -> int:
        return self._conn().execute("SELECT COUNT(*) FROM calls").fetchone()[0]

    def __getstate__(self):  # picklable for process pools: reconnect in the child
        return {"path": self.path}

    def __setstate__(self, state):
        self.path = state["path"]
        self._local = threading.local()
