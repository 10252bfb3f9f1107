"""Content-addressed cache of model calls in SQLite, shared by processes and threads.

The key hashes everything that determines an answer: image bytes, prompt text and version,
backend, model and generation parameters. A rerun, or a restart after a kill, answers
finished calls from here and never repeats them.

A cache file that SQLite cannot read (truncated, overwritten) is moved aside under a new
name, which is logged, and an empty one takes its place: the calls are made again.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

from physlabel.errors import UserError
from physlabel.vlm.base import image_sha256

log = logging.getLogger(__name__)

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
              params: dict[str, Any], messages: list[dict[str, str]] | None = None) -> str:
    """`messages`: a conversation's earlier turns; left out of the hash when there are none,
    so single-turn keys are what they always were."""
    h = hashlib.sha256()
    parts = [prompt_version, backend, model, json.dumps(params, sort_keys=True), prompt]
    if messages:
        parts.append(json.dumps(messages, sort_keys=True))
    for part in parts:
        h.update(part.encode())
        h.update(b"\x00")
    for image in images:
        h.update(image_sha256(image))  # computed once, where the image was made
    return h.hexdigest()


def _is_corrupt(exc: sqlite3.DatabaseError) -> bool:
    # "file is not a database", "database disk image is malformed"; OperationalError is
    # locking, I/O or permissions: not a reason to throw the file away
    return not isinstance(exc, sqlite3.OperationalError)


@contextlib.contextmanager
def _exclusive(path: Path) -> Iterator[None]:
    """One process at a time checks (and maybe replaces) the cache file; without this a
    process could move aside the fresh file another one has just created."""
    with open(path.with_name(path.name + ".lock"), "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


class CallCache:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        with _exclusive(self.path):
            try:
                self._open_checked()
            except sqlite3.DatabaseError as exc:
                if not _is_corrupt(exc):
                    raise
                moved = self._move_aside()
                log.warning("model-call cache %s is corrupt (%s): moved it to %s and started an empty one; "
                            "its calls will be made again", self.path, exc, moved)
                self._open_checked()

    def _open_checked(self) -> None:
        conn = self._conn()
        _when_unlocked(lambda: conn.execute(
            "CREATE TABLE IF NOT EXISTS calls (key TEXT PRIMARY KEY, value TEXT NOT NULL, "
            "created REAL DEFAULT (julianday('now')))"))
        # reads every page once: a truncated file fails here, not halfway through a run
        problem = _when_unlocked(lambda: conn.execute("PRAGMA quick_check(1)").fetchone())[0]
        if problem != "ok":
            raise sqlite3.DatabaseError(problem)

    def _move_aside(self) -> Path:
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        target = self.path.with_name(f"{self.path.name}.corrupt-{stamp}")
        n = 1
        while target.exists():
            n += 1
            target = self.path.with_name(f"{self.path.name}.corrupt-{stamp}-{n}")
        os.replace(self.path, target)
        for suffix in ("-wal", "-shm"):  # the log belongs to the moved file, never to the new one
            side = self.path.with_name(self.path.name + suffix)
            if side.exists():
                os.replace(side, target.with_name(target.name + suffix))
        return target

    def _run(self, fn: Callable[[], T]) -> T:
        try:
            return _when_unlocked(fn)
        except sqlite3.DatabaseError as exc:
            if not _is_corrupt(exc):
                raise
            raise UserError(f"model-call cache {self.path} became unreadable ({exc}); rerun to move it aside "
                            "and start an empty one") from None

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=60, isolation_level=None)
            _when_unlocked(lambda: conn.execute("PRAGMA journal_mode=WAL"))  # readers never block the writer
            conn.execute("PRAGMA synchronous=NORMAL")
            self._local.conn = conn
        return conn

    def get(self, key: str) -> dict[str, Any] | None:
        row = self._run(lambda: self._conn().execute("SELECT value FROM calls WHERE key = ?", (key,)).fetchone())
        return json.loads(row[0]) if row else None

    def put(self, key: str, value: dict[str, Any]) -> None:
        data = json.dumps(value)
        self._run(lambda: self._conn().execute("INSERT OR REPLACE INTO calls (key, value) VALUES (?, ?)", (key, data)))

    def __len__(self) -> int:
        return self._conn().execute("SELECT COUNT(*) FROM calls").fetchone()[0]

    def __getstate__(self):  # picklable for process pools: reconnect in the child
        return {"path": self.path}

    def __setstate__(self, state):
        self.path = state["path"]
        self._local = threading.local()
