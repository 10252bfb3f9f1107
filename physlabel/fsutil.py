"""Filesystem helpers: atomic writes and path containment.

A file is written under a temporary name in its destination folder and renamed into
place, so a killed run never leaves a partial file that a later run takes for finished.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

from physlabel.errors import ItemError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp creates files readable by the owner only; outputs get the usual umask-based mode
_FILE_MODE = 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it replaces `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, _FILE_MODE)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=False, allow_nan=False) + "\n")


def read_json(path: str | Path) -> Any:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def safe_join(root: str | Path, relative: str) -> Path:
    """`root/relative`, refusing anything that resolves outside `root` (.., absolute, symlinks)."""
    root_resolved = Path(root).resolve()
    if not isinstance(relative, str) or not relative or "\x00" in relative:
        raise ItemError(f"invalid path {relative!r}")
    candidate = Path(relative)
    if candidate.is_absolute():
        raise ItemError(f"path {relative!r} is absolute; paths must stay inside {root}")
    resolved = (root_resolved / candidate).resolve()
    if resolved != root_resolved and root_resolved not in resolved.parents:
        raise ItemError(f"path {relative!r} escapes its folder {root}")
    return resolved


def clean_stale_temps(folder: str | Path) -> int:
    """Remove temporary files a killed run left behind; returns how many."""
    removed = 0
    for tmp in Path(folder).rglob(".*.tmp"):
        with contextlib.suppress(OSError):
            tmp.unlink()
            removed += 1
    return removed
