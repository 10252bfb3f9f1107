"""Filesystem helpers: atomic writes and path containment.

A file is written under a temporary name in its destination folder and renamed into
place, so a killed run never leaves a partial file that a later run takes for finished.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable, Iterator

from physlabel.errors import ItemError, UserError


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
    atomic_write_text(path, dumps_lines(obj) + "\n")


def write_beside(folder: Path, stem: str, suffix: str, data: bytes) -> str:
    """Write `stem + suffix` in `folder`, unless that file holds other bytes: then write
    `stem.<digest> + suffix` beside it, so that the record still in force keeps naming the
    files it was made from until its replacement is written (a redo killed before then
    leaves both intact). Returns the name written; `prune_unnamed` removes the files no
    record names any more once the new record is in. The same bytes get the same name, so
    a redo that changes nothing writes the same record."""
    plain, digested = stem + suffix, f"{stem}.{hashlib.sha1(data).hexdigest()[:12]}{suffix}"
    held = {name: _bytes_or_none(folder / name) for name in (plain, digested)}
    for name in (plain, digested):  # already there (an unchanged redo after a changed one)
        if held[name] == data:
            return name
    name = plain if held[plain] is None else digested
    atomic_write_bytes(folder / name, data)
    return name


def _bytes_or_none(path: Path) -> bytes | None:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        return None


def names_in(entries: Iterable[dict[str, Any]], keys: Iterable[str]) -> set[str]:
    """The file names (last path component) a record's entries give under `keys`: what
    prune_unnamed must keep."""
    keys = tuple(keys)
    return {Path(entry[key]).name for entry in entries for key in keys if entry.get(key)}


def prune_unnamed(folder: Path, named: set[str], ours: Callable[[str], bool] = lambda name: True) -> None:
    """Remove the files of `folder` that `ours` claims and no record names (see write_beside)."""
    if folder.is_dir():
        for path in folder.iterdir():
            if path.is_file() and path.name not in named and not path.name.endswith(".tmp") and ours(path.name):
                path.unlink(missing_ok=True)


def dumps_lines(obj: Any) -> str:
    """JSON with each key of a top-level object on its own line, and each item of a list
    or object there (a record's answers, views, parts) on a line of its own: as readable
    and as diff- and grep-friendly as an indented file, but written by json's C encoder,
    which `indent` turns off (the pure-Python one took about 1 ms for a 12-part query record)."""
    dump = lambda value: json.dumps(value, allow_nan=False)
    # objects with other keys are left to json, which turns them into strings its own way
    str_keyed = lambda value: isinstance(value, dict) and value and all(isinstance(k, str) for k in value)
    if not str_keyed(obj):
        return dump(obj)

    def member(value: Any) -> str:
        if isinstance(value, list) and value:
            return "[\n" + ",\n".join(f"  {dump(item)}" for item in value) + "\n ]"
        if str_keyed(value):
            return "{\n" + ",\n".join(f"  {dump(k)}: {dump(v)}" for k, v in value.items()) + "\n }"
        return dump(value)

    return "{\n" + ",\n".join(f" {dump(key)}: {member(value)}" for key, value in obj.items()) + "\n}"


def read_json(path: str | Path) -> Any:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def printable(name: str | Path) -> str:
    """A file name as text that can always be printed and stored: bytes that are not UTF-8
    (kept by Python as surrogate escapes) become backslash escapes."""
    return os.fsencode(str(name)).decode("utf-8", "backslashreplace")


def is_utf8(name: str) -> bool:
    """False for a name holding bytes that are not UTF-8 (see `printable`)."""
    try:
        os.fsencode(name).decode("utf-8", "strict")
    except UnicodeDecodeError:
        return False
    return True


def _realpath(path: str | Path, shown: Any) -> str:
    """`path` with every link resolved (os.path, not pathlib: this runs for every file a
    stage reads, and pathlib's parsing was most of its cost); a loop of links is refused."""
    resolved = os.path.realpath(path)
    try:
        os.stat(resolved)  # realpath leaves a loop unresolved; stat names it
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ItemError(f"{printable(shown)} is a loop of links") from None
    return resolved


def _escapes(root_resolved: str, resolved: str) -> bool:
    return resolved != root_resolved and not resolved.startswith(root_resolved.rstrip(os.sep) + os.sep)


def safe_join(root: str | Path, relative: str, *, root_resolved: str | None = None) -> Path:
    """`root/relative`, refusing anything that resolves outside `root` (.., absolute, symlinks).
    `root_resolved`: root with its links resolved, when the caller already knows it (a
    workspace resolves its object folders below its own resolved root instead of from /)."""
    if not isinstance(relative, str) or not relative or "\x00" in relative:
        raise ItemError(f"invalid path {relative!r}")
    if os.path.isabs(relative):
        raise ItemError(f"path {relative!r} is absolute; paths must stay inside {root}")
    if root_resolved is None:
        root_resolved = os.path.realpath(root)
    resolved = resolve_below(root_resolved, relative)
    if _escapes(root_resolved, resolved):
        raise ItemError(f"path {relative!r} escapes its folder {root}")
    return Path(resolved)


def resolve_below(root_resolved: str, relative: str) -> str:
    """root_resolved/relative with its links resolved (an lstat per component below the
    root when none is a link; realpath otherwise). No containment check: see safe_join."""
    return _plain_below(root_resolved, relative) or _realpath(os.path.join(root_resolved, relative), relative)


def _plain_below(root_resolved: str, relative: str) -> str | None:
    """root_resolved/relative when no component of `relative` is a link, `..` or empty
    (one lstat per component below the root, where realpath would check every component
    from /), else None: realpath decides."""
    path = root_resolved
    for name in relative.split(os.sep):
        if name in ("", "..") or (os.altsep and os.altsep in name):
            return None
        if name == ".":
            continue
        path = os.path.join(path, name)
        try:
            mode = os.lstat(path).st_mode
        except OSError:  # missing or unreadable: realpath names it the way the callers expect
            return None
        if stat.S_ISLNK(mode):
            return None
    return path


def inside(root: str | Path, path: str | Path) -> Path:
    """`path` with every link resolved, refused (ItemError "escapes its folder") unless it
    lies inside `root`. Names the path as found, relative to `root` when it is below it."""
    root, path = Path(root), Path(path)
    try:
        shown = path.relative_to(root)
    except ValueError:
        shown = path
    resolved = _realpath(path, shown)
    if _escapes(os.path.realpath(root), resolved):
        raise ItemError(f"{printable(shown)} escapes its folder (it leads to {printable(resolved)})")
    return Path(resolved)


def open_inside(root: str | Path, path: str | Path) -> BinaryIO:
    """A binary reader of `path`, opened only once its resolved location is checked to lie
    inside `root`. The resolved path is opened without following a final link, so a link
    put in its place after the check is refused instead of followed; FIFOs and devices are
    refused without blocking. Problems are ItemErrors naming the file."""
    resolved = inside(root, path)
    name = printable(Path(path).name)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(resolved, flags)
    except FileNotFoundError:
        raise ItemError(f"{name} is missing") from None
    except OSError as exc:
        if exc.errno == getattr(os, "ELOOP", 40):
            raise ItemError(f"{name} escapes its folder (it was replaced by a link)") from None
        raise ItemError(f"{name} cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ItemError(f"{name} is not a regular file")
    return os.fdopen(fd, "rb")


def read_inside(root: str | Path, path: str | Path) -> bytes:
    """The bytes of `path`, read under open_inside's checks."""
    with open_inside(root, path) as f:
        try:
            return f.read()
        except OSError as exc:
            raise ItemError(f"{printable(Path(path).name)} cannot be read ({exc.strerror})") from None


def model_folder_kind(folder: str | Path) -> str | None:
    """What a transformers model folder holds, from its config.json: "model_type
    (Architecture, ...)", or None when the file does not say. UserError if it is unreadable."""
    path = Path(folder) / "config.json"
    try:
        config = read_json(path)
    except (OSError, ValueError) as exc:
        raise UserError(f"{path} is not readable JSON ({str(exc).splitlines()[0][:120]})") from None
    if not isinstance(config, dict) or not isinstance(config.get("model_type"), str):
        return None
    archs = config.get("architectures")
    names = ", ".join(a for a in archs if isinstance(a, str)) if isinstance(archs, list) else ""
    return config["model_type"] + (f" ({names})" if names else "")


def clean_stale_temps(folder: str | Path, *, skip: tuple[str, ...] = ()) -> int:
    """Remove temporary files a killed run left behind under `folder`, except in its
    subfolders named in `skip`; returns how many."""
    folder = Path(folder)
    removed = 0
    trees = []
    with contextlib.suppress(OSError):  # a missing or unreadable folder holds nothing to clean
        trees = [folder / e.name for e in os.scandir(folder) if e.is_dir(follow_symlinks=False) and e.name not in skip]
    for tmp in [*folder.glob(".*.tmp"), *(t for tree in trees for t in tree.rglob(".*.tmp"))]:
        with contextlib.suppress(OSError):
            tmp.unlink()
            removed += 1
    return removed
