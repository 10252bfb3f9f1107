"""Fingerprints of configurations and of model folders.

A stage record stores the fingerprint of the configuration that produced it, so a rerun
with other settings redoes the object instead of keeping a result those settings never
made. A model is known by the content of its folder, not its name: another model saved
into the same folder is another model. Hashing 16 GB on every run would be slow, so file
hashes are remembered by (path, size, modification time) in a small JSON file under
$PHYSLABEL_CACHE_DIR (default ~/.cache/physlabel).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import threading
from pathlib import Path
from typing import Any

from physlabel.fsutil import atomic_write_json

_MEMO_LOCK = threading.Lock()
_CHUNK = 1 << 22


def fingerprint(obj: Any) -> str:
    """A short stable hash of a JSON-able value (dict keys in any order)."""
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _memo_path() -> Path:
    base = os.environ.get("PHYSLABEL_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "physlabel")
    return Path(base) / "file-hashes.json"


def _load_memo(path: Path) -> dict[str, str]:
    try:
        with open(path, encoding="utf-8") as f:
            memo = json.load(f)
        return memo if isinstance(memo, dict) else {}
    except (OSError, ValueError):
        return {}  # missing or damaged: hashes are recomputed, never trusted blindly


def file_hash(path: Path, memo: dict[str, str]) -> str:
    st = path.stat()
    key = f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}"
    if key not in memo:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
        memo[key] = h.hexdigest()
    return memo[key]


def folder_fingerprint(folder: str | Path) -> str:
    """Hash of every file's name and content under `folder` (hidden files left out)."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file()
                   and not any(part.startswith(".") for part in p.relative_to(folder).parts))
    memo_path = _memo_path()
    with _MEMO_LOCK:
        memo = _load_memo(memo_path)
        before = len(memo)
        entries = [(p.relative_to(folder).as_posix(), file_hash(p, memo)) for p in files]
        if len(memo) != before:
            with contextlib.suppress(OSError):  # a read-only home only costs re-hashing next time
                atomic_write_json(memo_path, memo)
    return fingerprint(entries)


def model_identity(model: str | None) -> dict[str, Any]:
    """{"model": name, "weights": hash} for a local folder; just the name otherwise (a
    server's model name, or a hub id the backend resolves in the local cache)."""
    folder = _local_folder(model)
    if folder is not None:
        return {"model": str(model), "weights": folder_fingerprint(folder)}
    return {"model": model}


def _local_folder(model: str | None) -> Path | None:
    """The folder a model name stands for here: itself, or a hub id's snapshot in the local
    Hugging Face cache (looked up offline, never fetched)."""
    if not model:
        return None
    path = Path(model).expanduser()
    if path.is_dir():
        return path
    if model.count("/") != 1:
        return None
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    config = try_to_load_from_cache(model, "config.json")
    return Path(config).parent if isinstance(config, str) else None
