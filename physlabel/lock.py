"""One writer per workspace: an exclusive OS file lock on WS/.lock.

The lock is `flock`, so the kernel drops it when its holder dies, however it dies; a
killed run never blocks the next. It is re-entrant within a process (`physlabel run`
holds it across its stages). It guards one machine: flock is not reliable on network
file systems shared by several hosts (docs/workspace.md); Ray workers write under the
driver's lock, each into its own per-object files.
"""
from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

from physlabel.errors import UserError, storage_error
from physlabel.fsutil import clean_stale_temps
from physlabel.redact import redact

LOCK_NAME = ".lock"
_held: dict[Path, list[int]] = {}  # resolved root -> [fd, depth]
_guard = threading.Lock()


def _holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 4096) or b"{}")
    except (OSError, ValueError):
        return "another process"
    return (f"pid {info.get('pid', '?')} on {info.get('host', '?')} ({info.get('command', '?')}, "
            f"since {info.get('started', '?')})")


class WorkspaceLock:
    """`with WorkspaceLock(root, command):` - raises UserError naming the holder when taken.

    Taking it first removes temporary files that killed runs left in the workspace outside
    objects/ (reports, failures, shards): no other writer can be in the middle of writing
    one. An object's own folder is cleaned when a run redoes the object (runner.py), so
    taking the lock costs the same for ten objects as for a million."""

    def __init__(self, root: str | Path, command: str | None = None, *, clean_temps: bool = True):
        self.root = Path(root).resolve()
        # stored in the lock file and shown to a second writer: never a --url's user:password
        self.command = redact(command or " ".join(["physlabel", *sys.argv[1:]]))[:300]
        self.clean_temps = clean_temps  # a run cleans once; a short write (a review correction) need not
        self.removed_temps = 0

    def __enter__(self) -> "WorkspaceLock":
        with _guard:
            if self.root in _held:
                _held[self.root][1] += 1
                return self
            try:
                fd = os.open(self.root / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise (storage_error(exc) or exc) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder(fd)
                os.close(fd)
                raise UserError(f"workspace {self.root} is in use by {holder}; wait for it to finish "
                                "(or stop it) and rerun") from None
            info = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                    "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
            _held[self.root] = [fd, 1]
        if self.clean_temps:
            self.removed_temps = clean_stale_temps(self.root, skip=("objects",))
        return self

    def __exit__(self, *exc) -> None:
        with _guard:
            entry = _held[self.root]
            entry[1] -= 1
            if entry[1] == 0:
                del _held[self.root]
                os.close(entry[0])  # releases the flock


def lock_holder(root: str | Path) -> str | None:
    """Who holds the workspace's lock now (for `physlabel status`), or None."""
    path = Path(root) / LOCK_NAME
    if not path.is_file():
        return None
    root = Path(root).resolve()
    if root in _held:
        return f"this process (pid {os.getpid()})"
    fd = os.open(path, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
