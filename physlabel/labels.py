"""Which part map and which label each view's pixels get, from the workspace records.

Label sources, in the order `auto` tries them: `refined` (refine.json), `raw` (accepted
query answers), and on request `gt` (the source's ground truth, with its own part maps).
Over any model source, a person's corrections (`human`, review.json, physlabel.review)
win where they still apply (`part_labels(..., human=True)`, as rasterize asks).
Record formats: docs/workspace.md.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Any

import numpy as np

from physlabel.errors import ItemError
from physlabel.imageio import load_mask, read_label_png
from physlabel.review.corrections import HUMAN, current_corrections
from physlabel.workspace import Workspace

LABEL_SOURCES = ("auto", "refined", "raw", "gt")
ACCEPTED = "accepted"  # query answer status that downstream stages use


@dataclass(frozen=True)
class PartLabel:
    material: str
    shore: float | None  # reading 0-100 on shore_scale; None = the material's typical value
    shore_scale: str | None
    source: str  # refined | raw | gt | human


def shore_midpoint(answer: dict[str, Any]) -> float | None:
    lo, hi = answer.get("shore_min"), answer.get("shore_max")
    if lo is None or hi is None:
        return None
    return (float(lo) + float(hi)) / 2.0


def resolve_source(ws: Workspace, object_id: str, source: str) -> str:
    """The concrete source `auto` means for this object: refined, else raw when refine was
    never run on it. A refine that failed is never papered over with the raw labels."""
    if source != "auto":
        return source
    if ws.has_record("refine", object_id):
        return "refined"
    failed = ws.failure_record("refine", object_id)
    if failed:
        raise ItemError(f"refine failed ({failed['reason']}); rerun `physlabel refine`, or rasterize with --labels raw")
    if ws.has_record("query", object_id):
        return "raw"
    raise ItemError("no labels yet: run `physlabel query` (and `refine`) first")


def usable_label_count(ws: Workspace, object_id: str, source: str) -> int:
    """Parts with a label the shards can use (accepted answer, refined label, human
    correction or ground truth)."""
    return len(part_labels(ws, object_id, source, human=True))


def upstream_stages(source: str) -> tuple[str, ...]:
    return {"refined": ("ingest", "segment", "query", "refine"), "raw": ("ingest", "segment", "query"),
            "gt": ("ingest",)}[source]


def part_labels(ws: Workspace, object_id: str, source: str, *, human: bool = False) -> dict[tuple[str, int], PartLabel]:
    """(view, part id) -> label, for one concrete source; with `human`, a person's current
    corrections replace the model's labels (never the ground truth's, which is not a guess)."""
    labels = _source_labels(ws, object_id, source)
    if human and source != "gt":
        for key, c in current_corrections(ws, object_id).items():
            labels[key] = PartLabel(c.material, (c.shore_min + c.shore_max) / 2.0, c.shore_scale, HUMAN)
    return labels


def _source_labels(ws: Workspace, object_id: str, source: str) -> dict[tuple[str, int], PartLabel]:
    if source not in ("gt", "refined", "raw"):
        raise ValueError(f"unknown label source {source!r}")
    try:
        return _read_labels(ws, object_id, source)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:  # a record edited by hand, or cut off
        what = {"gt": "object.json's ground truth", "refined": "refine.json's labels", "raw": "query.json's answers"}
        raise ItemError(f"objects/{object_id}/{what[source]} cannot be read ({type(exc).__name__}: {exc}); "
                        "redo that stage with --force") from None


def _read_labels(ws: Workspace, object_id: str, source: str) -> dict[tuple[str, int], PartLabel]:
    if source == "gt":
        gt = (ws.object_record(object_id).get("gt") or {}).get("parts")
        if gt is None:
            raise ItemError("no ground truth in this object")
        labels = {}
        for view in ws.object_record(object_id)["views"]:
            for pid, part in gt.items():
                labels[(view["name"], int(pid))] = PartLabel(part["material"], part.get("shore"), part.get("shore_scale"), "gt")
        return labels
    if source == "refined":
        record = ws.read_record("refine", object_id)
        if record is None:
            raise ItemError("no refine record")
        return {(l["view"], int(l["part"])): PartLabel(l["material"], shore_midpoint(l), l.get("shore_scale"),
                                                       "refined" if l.get("refined") else "raw")
                for l in record.get("labels", []) if l.get("material")}
    if source == "raw":
        record = ws.read_record("query", object_id)
        if record is None:
            raise ItemError("no query record")
        return {(a["view"], int(a["part"])): PartLabel(a["material"], shore_midpoint(a), a.get("shore_scale"), "raw")
                for a in record.get("answers", []) if a.get("status") == ACCEPTED}
    raise AssertionError(source)  # _source_labels checked it


@dataclass(frozen=True)
class StoredPartMap:
    """One view's foreground and part ids as stored (uint8 or uint16), with the part map
    file's bytes (rasterize reuses them when the index map is the part map itself)."""
    fg: np.ndarray
    parts: np.ndarray
    png: bytes


def view_part_map(ws: Workspace, object_id: str, view: dict[str, Any], source: str, *,
                  stored_dtype: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(foreground bool HxW, part ids HxW, 0 = no part) for one view entry; ids as int32,
    or as stored (uint8 or uint16) with `stored_dtype`."""
    stored = read_part_map(ws, object_id, view, source)
    return stored.fg, stored.parts if stored_dtype else stored.parts.astype(np.int32)


def read_part_map(ws: Workspace, object_id: str, view: dict[str, Any], source: str) -> StoredPartMap:
    """view_part_map's maps as stored, with the part map file's bytes. The foreground file
    is read only where the record says it reaches beyond the parts (`gt_covers_mask` from
    ingest, `parts_cover_foreground` from segment: each a PNG decode a view saved)."""
    size = (view["width"], view["height"])
    if source == "gt":
        if not view.get("gt_parts"):
            raise ItemError(f"view {view['name']} has no ground-truth part map")
        png = _read_bytes(ws.object_file(object_id, view["gt_parts"]))
        parts = read_label_png(view["gt_parts"], data=png, stored_dtype=True)
        fg = parts > 0
        if view.get("mask") and not view.get("gt_covers_mask"):  # ingest found mask pixels outside every part
            fg |= load_mask(ws.object_file(object_id, view["mask"]), size)
        return StoredPartMap(fg, parts, png)
    seg = ws.read_record("segment", object_id)
    entry = (seg or {}).get("views", {}).get(view["name"])
    if not entry or entry.get("status") != "ok":
        reason = (entry or {}).get("reason", "not segmented")
        raise ItemError(f"view {view['name']} has no part map ({reason})")
    png = _read_bytes(ws.object_file(object_id, entry["parts"]))
    parts = read_label_png(entry["parts"], data=png, stored_dtype=True)
    if (parts.shape[1], parts.shape[0]) != size:
        raise ItemError(f"view {view['name']}: part map size differs from the image")
    fg = segment_foreground(ws, object_id, entry, size)
    return StoredPartMap(parts > 0 if fg is None else fg | (parts > 0), parts, png)


def segment_foreground(ws: Workspace, object_id: str, entry: dict[str, Any],
                       size: tuple[int, int] | None = None) -> np.ndarray | None:
    """A segment view entry's foreground mask, or None where it is the parts' pixels: the
    entry names no file, or segment recorded that the parts cover it
    (`parts_cover_foreground`), so the file need not be decoded."""
    if entry.get("foreground") and not entry.get("parts_cover_foreground"):
        return load_mask(ws.object_file(object_id, entry["foreground"]), size)
    return None


def _read_bytes(path) -> bytes:
    """The file's bytes; b"" when it is missing or unreadable (read_label_png then names it)."""
    try:
        return path.read_bytes()
    except OSError:
        return b""


def majority_gt_material(gt: np.ndarray, pred: np.ndarray, gt_material: dict[int, str]) -> dict[int, str]:
    """Per predicted part, the ground-truth material covering most of its pixels."""
    n_pred = int(pred.max(initial=0)) + 1
    joint = np.bincount(gt.ravel().astype(np.int64) * n_pred + pred.ravel().astype(np.int64),
                        minlength=(int(gt.max(initial=0)) + 1) * n_pred).reshape(-1, n_pred)
    out = {}
    for p in np.flatnonzero(joint[1:].sum(axis=0)[1:]) + 1:
        votes: collections.Counter = collections.Counter()
        for g in np.flatnonzero(joint[1:, p]) + 1:
            if int(g) in gt_material:
                votes[gt_material[int(g)]] += int(joint[g, p])
        if votes:
            out[int(p)] = votes.most_common(1)[0][0]
    return out


def gt_truth_of_parts(ws: Workspace, object_id: str, view: dict[str, Any],
                      parts: np.ndarray) -> tuple[dict[int, str], np.ndarray | None]:
    """Per predicted part of one view, its ground-truth material (majority of its pixels),
    and the view's ground-truth part map; ({}, None) without ground truth."""
    gt_parts = (ws.object_record(object_id).get("gt") or {}).get("parts")
    if not gt_parts or not view.get("gt_parts"):
        return {}, None
    gt_map = read_label_png(ws.object_file(object_id, view["gt_parts"]))
    return majority_gt_material(gt_map, parts, {int(k): v["material"] for k, v in gt_parts.items()}), gt_map
