"""Human corrections: their own stage record per object, `objects/<id>/review.json`.

    {"stage": "review", "version", "corrections": [{"view", "part", "material", "shore_scale",
     "shore_min", "shore_max", "time", "reviewer" | null, "scope": "part" | "track",
     "track" | null, "part_sha", "before": {"material", "source"} | null}]}

One correction per (view, part); a newer one replaces it. No pipeline stage writes this
file, so corrections survive every rerun (`--force` included). Each correction keeps the
hash of the pixels its part covered (`part_sha`): when the segmentation under it changes
(the part moved, shrank, vanished or was renumbered) the correction is stale, is no longer
applied, and `status` and the review page say so. Writes go through the workspace lock,
briefly, like any stage.
"""
from __future__ import annotations

import contextlib
import hashlib
import threading
import time
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from physlabel import __version__
from physlabel.errors import ItemError, UserError, WorkspaceError
from physlabel.imageio import read_label_png
from physlabel.workspace import Workspace

STAGE = "review"
HUMAN = "human"  # the label source human corrections have in the shards
SCALES = ("A", "D")
_write_guard = threading.Lock()  # the OS lock is re-entrant in one process: serialise the server's threads


class WorkspaceBusy(UserError):
    """Another process holds the workspace lock: nothing was written (the message names it)."""


@contextlib.contextmanager
def _writing(ws: Workspace, what: str):
    """The workspace lock for one write, taken briefly like any stage takes it."""
    with _write_guard:
        lock = ws.lock(f"physlabel review ({what})", clean_temps=False)
        try:
            lock.__enter__()
        except WorkspaceError:  # cannot write at all (disk full, read-only): said as it is
            raise
        except UserError as exc:
            raise WorkspaceBusy(f"{exc}; nothing was written") from None
        try:
            yield
        finally:
            lock.__exit__(None, None, None)


@dataclass(frozen=True)
class Correction:
    view: str
    part: int
    material: str
    shore_scale: str
    shore_min: float
    shore_max: float
    time: str
    reviewer: str | None
    scope: str
    track: str | None
    part_sha: str | None
    before: dict[str, Any] | None
    stale: str | None = None  # why it no longer applies, or None

    @property
    def key(self) -> tuple[str, int]:
        return self.view, self.part

    def as_record(self) -> dict[str, Any]:
        out = dict(vars(self))
        out.pop("stale")
        return out


def part_sha(parts: np.ndarray, part_id: int) -> str:
    """Hash of the pixels one part covers (its mask and the map's size)."""
    mask = parts == part_id
    return hashlib.sha1(f"{parts.shape}".encode() + np.packbits(mask).tobytes()).hexdigest()[:16]


class _PartMaps:
    """Segmentation part maps per view of one object, read once."""

    def __init__(self, ws: Workspace, object_id: str):
        self.ws, self.object_id = ws, object_id
        self.entries = ((ws.read_record("segment", object_id) or {}).get("views") or {})
        self._maps: dict[str, np.ndarray | None] = {}

    def get(self, view: str) -> np.ndarray | None:
        if view not in self._maps:
            entry = self.entries.get(view)
            try:
                ok = entry and entry.get("status") == "ok"
                self._maps[view] = read_label_png(self.ws.object_file(self.object_id, entry["parts"])) if ok else None
            except (ItemError, OSError):
                self._maps[view] = None
        return self._maps[view]


def read_corrections(ws: Workspace, object_id: str, *, check: bool = True) -> list[Correction]:
    """The object's corrections; with `check`, each marked stale when the segmentation
    under it changed since it was made."""
    record = ws.read_record(STAGE, object_id)
    if not record:
        return []
    maps = _PartMaps(ws, object_id) if check else None
    out = []
    for c in record.get("corrections", []):
        stale = None
        if maps is not None:
            parts = maps.get(c["view"])
            if parts is None:
                stale = f"view {c['view']} is no longer segmented"
            elif not (parts == int(c["part"])).any():
                stale = f"part {c['part']} is gone from view {c['view']}"
            elif part_sha(parts, int(c["part"])) != c.get("part_sha"):
                stale = f"the segmentation of view {c['view']} part {c['part']} changed"
        out.append(Correction(**{k: c.get(k) for k in Correction.__dataclass_fields__ if k != "stale"}, stale=stale))
    return out


def current_corrections(ws: Workspace, object_id: str) -> dict[tuple[str, int], Correction]:
    """(view, part) -> the corrections that still apply (not stale)."""
    return {c.key: c for c in read_corrections(ws, object_id) if c.stale is None}


def corrections_state(ws: Workspace, object_id: str) -> str | None:
    """What the shards depend on: the record and which of its corrections still apply (a
    part map can change under a correction without any record changing). None = none."""
    if not ws.has_record(STAGE, object_id):
        return None
    stale = [f"{c.view}:{c.part}" for c in read_corrections(ws, object_id) if c.stale]
    return f"{ws.record_fingerprint(STAGE, object_id)}" + (f"-stale:{','.join(stale)}" if stale else "")


def check_correction(ws: Workspace, material: str, shore_scale: str, shore_min: Any, shore_max: Any) -> tuple[float, float]:
    """A user's values, checked as strictly as a model's answer: one-line UserError if wrong."""
    names = ', '.join(ws.materials.names)
    if not isinstance(material, str):  # a list or object is not a name (and cannot be looked up)
        raise UserError(f"material must be a string naming one of the workspace's table ({names})")
    if material not in ws.materials.by_name:
        raise UserError(f"unknown material {material!r} (the workspace's table has {names})")
    if not isinstance(shore_scale, str) or shore_scale not in SCALES:
        raise UserError(f"Shore scale must be A or D, not {shore_scale!r}")
    if isinstance(shore_min, bool) or isinstance(shore_max, bool):  # float(True) would read as 1
        raise UserError("Shore range must be two numbers")
    try:
        lo, hi = float(shore_min), float(shore_max)
    except (TypeError, ValueError):
        raise UserError("Shore range must be two numbers") from None
    if not (0 <= lo <= hi <= 100):
        raise UserError(f"Shore range must satisfy 0 <= min <= max <= 100 (got {lo:g}-{hi:g})")
    return lo, hi


def write_corrections(ws: Workspace, object_id: str, targets: Iterable[tuple[str, int]], *, material: str,
                      shore_scale: str, shore_min: Any, shore_max: Any, reviewer: str | None = None,
                      scope: str = "part", track: str | None = None,
                      before: dict[tuple[str, int], dict[str, Any]] | None = None) -> list[Correction]:
    """Record one correction for each (view, part) in `targets`, under the workspace lock
    (UserError naming the holder when another process has it). Returns what was written."""
    lo, hi = check_correction(ws, material, shore_scale, shore_min, shore_max)
    targets = sorted(set((str(v), int(p)) for v, p in targets))
    if not targets:
        raise UserError("nothing to correct")
    if reviewer is not None and not isinstance(reviewer, str):
        raise UserError(f"reviewer must be a string, not {type(reviewer).__name__}")
    reviewer = (reviewer or "").strip()[:80] or None
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    with _writing(ws, "writing a correction"):
        maps = _PartMaps(ws, object_id)
        written = []
        for view, part in targets:
            parts = maps.get(view)
            if parts is None or not (parts == part).any():
                raise UserError(f"{object_id}: view {view} has no segmented part {part}")
            written.append(Correction(view, part, material, shore_scale, lo, hi, stamp, reviewer, scope, track,
                                      part_sha(parts, part), (before or {}).get((view, part))))
        _store(ws, object_id, [c for c in read_corrections(ws, object_id, check=False)
                               if c.key not in set(targets)] + written)
    return written


def remove_corrections(ws: Workspace, object_id: str, targets: Iterable[tuple[str, int]]) -> int:
    """Drop the corrections of these parts (the model's label applies again); how many went."""
    targets = set((str(v), int(p)) for v, p in targets)
    with _writing(ws, "removing a correction"):
        kept = read_corrections(ws, object_id, check=False)
        remaining = [c for c in kept if c.key not in targets]
        if len(remaining) != len(kept):
            _store(ws, object_id, remaining)
    return len(kept) - len(remaining)


def _store(ws: Workspace, object_id: str, corrections: list[Correction]) -> None:
    if not corrections:
        ws.remove_record(STAGE, object_id)
        return
    ws.write_record(STAGE, object_id, {
        "stage": STAGE, "version": __version__, "upstream": ws.record_fingerprint("segment", object_id),
        "corrections": [c.as_record() for c in sorted(corrections, key=lambda c: c.key)]})


def human_summary(ws: Workspace, object_ids: list[str] | None = None) -> dict[str, Any]:
    """For `status`: corrections in force and stale ones (with why), over the workspace."""
    current = stale = 0
    objects = 0
    details: dict[str, str] = {}
    for object_id in object_ids if object_ids is not None else ws.object_ids():
        if not ws.has_record(STAGE, object_id):
            continue
        corrections = read_corrections(ws, object_id)
        objects += bool(corrections)
        bad = [c for c in corrections if c.stale]
        current += len(corrections) - len(bad)
        stale += len(bad)
        if bad:
            details[object_id] = f"{len(bad)} stale: {bad[0].stale}" + (" (and more)" if len(bad) > 1 else "")
    return {"corrections": current + stale, "current": current, "stale": stale, "objects": objects,
            "stale_details": details}
