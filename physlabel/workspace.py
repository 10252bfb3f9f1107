"""The workspace: one folder that every stage reads and writes.

    WS/workspace.json             format version, source, ingest options
    WS/materials.toml             the material table the workspace was built with
    WS/objects/<id>/object.json   ingest record (views, cameras, mass, split, ground truth)
    WS/objects/<id>/<stage>.json  a stage's record for the object: its completion marker,
                                  written last, after the stage's files
    WS/objects/<id>/review.json   a person's corrections (physlabel review); no stage rewrites it
    WS/failures/<stage>/<id>.json why a stage failed on an object, and the kind of failure
                                  (cleared on success)
    WS/reports/<stage>.json       the last run's configuration and counters
    WS/pipeline.json              the effective configuration of the last `physlabel run`
    WS/.lock                      the one-writer lock (physlabel/lock.py)
    WS/shards/                    training shards (rasterize)

Layout details: docs/workspace.md.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Iterator

from physlabel.errors import ItemError, UserError
from physlabel.fsutil import atomic_write_json, atomic_write_text, read_json, resolve_below, safe_join
from physlabel.material_table import MaterialTable, load_table, table_to_toml
from physlabel.redact import redact

FORMAT_VERSION = 1
STAGES = ("ingest", "segment", "query", "refine", "rasterize")
UPSTREAM = {"segment": "ingest", "query": "segment", "refine": "query"}  # the per-object chain
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$")


def check_id(kind: str, value: str) -> str:
    """Object ids and view names become file names: letters, digits, '.', '_', '-'."""
    if not isinstance(value, str) or not _ID_RE.match(value) or ".." in value:
        raise ItemError(f"{kind} {value!r} is not a valid name (letters, digits, '.', '_', '-')")
    return value


@dataclass(frozen=True)
class Workspace:
    root: Path

    # --- opening -------------------------------------------------------------------------
    @classmethod
    def create(cls, root: str | Path, *, info: dict[str, Any], table: MaterialTable) -> "Workspace":
        ws = cls(Path(root))
        (ws.root / "objects").mkdir(parents=True, exist_ok=True)
        if ws.info_path.exists():
            old = read_json(ws.info_path)
            if old.get("format") != FORMAT_VERSION:
                raise UserError(f"{ws.root}: workspace format {old.get('format')} is not {FORMAT_VERSION}")
        atomic_write_json(ws.info_path, {"format": FORMAT_VERSION, **info})
        atomic_write_text(ws.root / "materials.toml", table_to_toml(table))
        return ws

    @classmethod
    def open(cls, root: str | Path) -> "Workspace":
        ws = cls(Path(root))
        if not ws.info_path.is_file():
            raise UserError(f"{root} is not a physlabel workspace (no workspace.json); run `physlabel ingest SRC {root}` first")
        fmt = ws.info.get("format")
        if fmt != FORMAT_VERSION:
            raise UserError(f"{root}: workspace format {fmt} is not supported (expected {FORMAT_VERSION})")
        return ws

    @property
    def info_path(self) -> Path:
        return self.root / "workspace.json"

    @cached_property
    def info(self) -> dict[str, Any]:
        try:
            info = read_json(self.info_path)
        except (OSError, ValueError) as exc:  # empty, truncated or not JSON (UnicodeDecodeError too)
            info = exc
        if not isinstance(info, dict):
            why = f"({str(info).splitlines()[0][:120]})" if isinstance(info, Exception) else "(not a JSON object)"
            raise UserError(f"{self.info_path} is corrupt {why}; restore it, or delete it and rerun "
                            f"`physlabel ingest SRC {self.root}` to rewrite it (ingested objects are kept)")
        return info

    @cached_property
    def materials(self) -> MaterialTable:
        return load_table(self.root / "materials.toml")

    @cached_property
    def materials_fingerprint(self) -> str:
        """Hash of the workspace's material table: part of every stage's configuration."""
        return hashlib.sha256((self.root / "materials.toml").read_bytes()).hexdigest()[:16]

    # --- objects -------------------------------------------------------------------------
    def object_dir(self, object_id: str) -> Path:
        snapshot = self.__dict__.get("_snapshot")
        if snapshot is None:
            return self.root / "objects" / check_id("object id", object_id)
        key = ("dir", object_id)
        if key not in snapshot:
            snapshot[key] = self.root / "objects" / check_id("object id", object_id)
        return snapshot[key]

    def object_ids(self) -> list[str]:
        """Ingested objects, sorted (the order every stage and the shard plan use)."""
        base = self.root / "objects"
        if not base.is_dir():
            return []
        return sorted(p.parent.name for p in base.glob("*/object.json"))

    def object_record(self, object_id: str) -> dict[str, Any]:
        path = self.object_dir(object_id) / "object.json"
        record = self._record_at(path)
        if record is None:
            raise FileNotFoundError(errno.ENOENT, "no such record", str(path))
        return record

    def _record_at(self, path: Path) -> dict[str, Any] | None:
        """A record's content, None when there is no such file (read once). One that is not
        a JSON object (cut off when a disk filled, edited by hand) is an ItemError naming
        the file: that object fails, the others go on."""
        snapshot = self.__dict__.get("_snapshot")
        if snapshot is not None and ("json", path) in snapshot:
            return snapshot[("json", path)]
        data = self._record_bytes(path)
        if data is None:
            return None
        try:
            record = json.loads(data)
        except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
            why = getattr(exc, "msg", None) or exc.__class__.__name__
        else:
            if isinstance(record, dict):
                if snapshot is not None:
                    snapshot[("json", path)] = record
                return record
            why = f"a JSON {type(record).__name__}, not an object"
        rel = path.relative_to(self.root) if path.is_relative_to(self.root) else path
        raise ItemError(f"{rel} is unreadable ({why}); redo the stage that wrote it with --force")

    def _record_bytes(self, path: Path) -> bytes | None:
        """A record file's bytes, None when there is none; once per file inside `snapshot()`."""
        snapshot = self.__dict__.get("_snapshot")
        if snapshot is not None and path in snapshot:
            return snapshot[path]
        try:
            data = path.read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            data = None
        if snapshot is not None:
            snapshot[path] = data
        return data

    @contextlib.contextmanager
    def snapshot(self) -> Iterator["Workspace"]:
        """Read and parse each record file once while inside (`status` reads every object's
        records along every stage's chain; without it a record was read up to six times).
        Only for readers, who must not change the records they get: nothing written inside
        is seen."""
        self.__dict__["_snapshot"] = {}  # frozen dataclass: beside its fields, as cached_property does
        try:
            yield self
        finally:
            self.__dict__.pop("_snapshot", None)

    @cached_property
    def resolved_root(self) -> str:
        """The workspace folder with its links resolved (once: stages resolve thousands of
        files below it)."""
        return os.path.realpath(self.root)

    def object_file(self, object_id: str, relative: str) -> Path:
        """A file named in a record, resolved inside the object's folder."""
        folder = self.object_dir(object_id)
        return safe_join(folder, relative, root_resolved=resolve_below(self.resolved_root, f"objects/{folder.name}"))

    # --- stage records -------------------------------------------------------------------
    def record_path(self, stage: str, object_id: str) -> Path:
        name = "object.json" if stage == "ingest" else f"{stage}.json"
        return self.object_dir(object_id) / name

    def has_record(self, stage: str, object_id: str) -> bool:
        return self.record_path(stage, object_id).is_file()

    def read_record(self, stage: str, object_id: str) -> dict[str, Any] | None:
        return self._record_at(self.record_path(stage, object_id))

    def write_record(self, stage: str, object_id: str, record: dict[str, Any]) -> None:
        atomic_write_json(self.record_path(stage, object_id), record)
        self.clear_failure(stage, object_id)

    def record_fingerprint(self, stage: str, object_id: str) -> str | None:
        """Hash of a stage record's bytes; downstream records store it to detect staleness."""
        data = self._record_bytes(self.record_path(stage, object_id))
        return None if data is None else hashlib.sha1(data).hexdigest()[:16]

    def remove_record(self, stage: str, object_id: str) -> None:
        self.record_path(stage, object_id).unlink(missing_ok=True)

    def stale_link(self, stage: str, object_id: str) -> str | None:
        """The first stage along the chain below `stage` whose record changed after the
        record that consumed it was written (the object's `stage` result is then stale), or
        None when the chain is current. Only meaningful where `stage` has a record."""
        while stage in UPSTREAM:
            record = self.read_record(stage, object_id)
            upstream = UPSTREAM[stage]
            if record is None:
                return stage
            if record.get("upstream") != self.record_fingerprint(upstream, object_id):
                return upstream
            stage = upstream
        return None

    # --- failures ------------------------------------------------------------------------
    def failure_path(self, stage: str, object_id: str) -> Path:
        try:
            name = check_id("object id", object_id)
        except ItemError:  # an invalid id still gets a failure record, under a safe name
            name = "_invalid-" + hashlib.sha1(str(object_id).encode()).hexdigest()[:12]
        return self.root / "failures" / stage / f"{name}.json"

    def record_failure(self, stage: str, object_id: str, reason: str, *, kind: str = "item") -> None:
        atomic_write_json(self.failure_path(stage, object_id),
                          {"object_id": object_id, "stage": stage, "reason": reason, "kind": kind,
                           "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})

    def clear_failure(self, stage: str, object_id: str) -> None:
        self.failure_path(stage, object_id).unlink(missing_ok=True)

    def failures(self, stage: str) -> dict[str, str]:
        return {object_id: rec["reason"] for object_id, rec in self.failure_records(stage).items()}

    def failure_records(self, stage: str) -> dict[str, dict[str, Any]]:
        """object id -> {reason, kind, time} for every recorded failure of `stage`."""
        folder = self.root / "failures" / stage
        out = {}
        for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            object_id, rec = _read_failure(path)
            out[object_id] = rec
        return out

    def failure_record(self, stage: str, object_id: str) -> dict[str, Any] | None:
        """One object's failure of `stage` ({reason, kind, time}), or None: one file read,
        where a per-object check must not list the whole folder."""
        path = self.failure_path(stage, object_id)
        return _read_failure(path)[1] if path.is_file() else None

    # --- reports -------------------------------------------------------------------------
    def write_report(self, stage: str, report: dict[str, Any]) -> None:
        atomic_write_json(self.root / "reports" / f"{stage}.json", report)

    def lock(self, command: str | None = None, *, clean_temps: bool = True):
        """The one-writer lock (`with ws.lock():`); see physlabel/lock.py."""
        from physlabel.lock import WorkspaceLock

        return WorkspaceLock(self.root, command, clean_temps=clean_temps)

    def write_pipeline(self, config: dict[str, Any]) -> None:
        """The effective configuration of a `physlabel run` (per stage, every option), with
        a --url's user:password masked."""
        atomic_write_json(self.root / "pipeline.json", _redacted(config))

    def read_pipeline(self) -> dict[str, Any] | None:
        return _read_summary(self.root / "pipeline.json")

    def read_report(self, stage: str) -> dict[str, Any] | None:
        return _read_summary(self.root / "reports" / f"{stage}.json")

    def iter_records(self, stage: str) -> Iterator[tuple[str, dict[str, Any]]]:
        """(object id, record) of every object with a readable `stage` record: the stage
        summaries read them all, and an unreadable one is that object's failure, shown by
        `status`, not a reason to lose the summary."""
        for object_id in self.object_ids():
            try:
                record = self.read_record(stage, object_id)
            except ItemError:
                continue
            if record is not None:
                yield object_id, record


def _read_failure(path: Path) -> tuple[str, dict[str, Any]]:
    try:
        rec = read_json(path)
        return str(rec.get("object_id", path.stem)), {"reason": str(rec["reason"]), "kind": str(rec.get("kind", "item")),
                                                      "time": rec.get("time")}
    except (OSError, ValueError, KeyError, AttributeError):  # AttributeError: not a JSON object
        return path.stem, {"reason": "unreadable failure record", "kind": "item", "time": None}


def _redacted(value: Any) -> Any:
    if isinstance(value, str):
        return redact(value)
    if isinstance(value, dict):
        return {k: _redacted(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_redacted(v) for v in value]
    return value


def _read_summary(path: Path) -> dict[str, Any] | None:
    """A report or the pipeline settings: a summary each run rewrites, so one that cannot
    be read (cut off, edited by hand) counts as absent rather than stopping `status`."""
    try:
        summary = read_json(path) if path.is_file() else None
    except ValueError:
        return None
    return summary if isinstance(summary, dict) else None
