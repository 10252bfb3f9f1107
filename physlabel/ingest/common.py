"""What every source layout produces (SourceObject) and how it lands in the workspace."""
from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physlabel.errors import ItemError, UserError
from physlabel.fsutil import names_in, printable, prune_unnamed, read_inside, write_beside
from physlabel.holdout import split_of
from physlabel.imageio import ids_in, load_depth, load_image, load_mask, read_label_png, write_label_png
from physlabel.material_table import MaterialTable
from physlabel.shards import SPLITS
from physlabel.workspace import Workspace, check_id

SPLIT_FRACTIONS = (0.8, 0.1, 0.1)  # train / validation / test when the source gives none


@dataclass
class SourceView:
    name: str
    image: Path
    mask: Path | None = None
    mask_threshold: int = 0  # JPEG masks (ABO) need a threshold, not "non-zero"
    depth: Path | None = None
    depth_invalid_above: float | None = None
    K: Any = None
    c2w: Any = None
    declared_size: tuple[int, int] | None = None  # (width, height) a camera file claims
    gt_parts: Path | None = None


@dataclass
class SourceObject:
    object_id: str
    views: list[SourceView]
    mass_kg: float | None = None
    split: str | None = None
    gt_parts: dict[str, dict[str, Any]] | None = None  # part id (str) -> material, shore, ...
    view_errors: list[dict[str, str]] = field(default_factory=list)  # found while listing
    source: str = ""
    root: Path | None = None  # the folder every file of the object must lie in (default: each file's own)


def present(path: Path) -> bool:
    """A file, or a link of any kind: links are kept so that reading them checks where they lead."""
    return path.is_file() or path.is_symlink()


def read_json_inside(root: Path, path: Path, what: str) -> dict:
    """A JSON object from `path`, read under the containment check of `root` (ItemError if bad)."""
    data = read_inside(root, path)
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ItemError(f"{what} is not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ItemError(f"{what} must hold a JSON object")
    return doc


def read_source_json(src: Path, path: Path) -> dict:
    """A file that every object of the source shares: a bad one stops the ingest (UserError)
    before any object is written, instead of failing or silently changing each object."""
    try:
        return read_json_inside(src, path, path.name)
    except ItemError as exc:
        raise UserError(f"{path}: {exc}; fix or remove it and rerun") from None


def hash_split(object_id: str, fractions: tuple[float, float, float] = SPLIT_FRACTIONS) -> str:
    """Deterministic split from the object id alone, so an object never lands in two splits."""
    u = int(hashlib.sha1(object_id.encode()).hexdigest()[:12], 16) / float(1 << 48)
    if u < fractions[0]:
        return "train"
    return "validation" if u < fractions[0] + fractions[1] else "test"


def flip_yz_axes(pose) -> list[list[float]]:
    """Camera-to-world with y up / z backward (OpenGL, ABO) to OpenCV's y down / z forward."""
    P = np.asarray(pose, dtype=np.float64).reshape(4, 4).copy()
    P[:3, 1:3] *= -1
    return P.tolist()


def pick_evenly(items: list[Any], n: int | None) -> list[Any]:
    """n items spread evenly over the list (first and last included)."""
    if not n or n >= len(items):
        return list(items)
    idx = np.round(np.linspace(0, len(items) - 1, n)).astype(int)
    return [items[i] for i in sorted(set(idx.tolist()))]


def validate_camera(view: SourceView, size: tuple[int, int]) -> tuple[list | None, list | None]:
    """K (3x3) and c2w (4x4) as nested lists, or an ItemError saying what is inconsistent."""
    w, h = size
    if view.declared_size is not None and tuple(view.declared_size) != (w, h):
        dw, dh = view.declared_size
        raise ItemError(f"inconsistent cameras: view {view.name} is {w}x{h}, cameras file says {dw}x{dh}")
    K = c2w = None
    if view.K is not None:
        try:
            Km = np.asarray(view.K, dtype=np.float64).reshape(3, 3)
        except (ValueError, TypeError):
            raise ItemError(f"inconsistent cameras: K of view {view.name} is not 3x3") from None
        fx, fy, cx, cy = Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]
        if not np.isfinite(Km).all() or fx <= 0 or fy <= 0:
            raise ItemError(f"inconsistent cameras: K of view {view.name} has non-positive or non-finite focal length")
        if not (0 <= cx <= w and 0 <= cy <= h):
            raise ItemError(f"inconsistent cameras: principal point ({cx:g}, {cy:g}) of view {view.name} lies outside its {w}x{h} image")
        K = Km.tolist()
    if view.c2w is not None:
        try:
            P = np.asarray(view.c2w, dtype=np.float64).reshape(4, 4)
        except (ValueError, TypeError):
            raise ItemError(f"inconsistent cameras: c2w of view {view.name} is not 4x4") from None
        R = P[:3, :3]
        if (not np.isfinite(P).all() or not np.allclose(P[3], [0, 0, 0, 1], atol=1e-6)
                or not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0):
            raise ItemError(f"inconsistent cameras: c2w of view {view.name} is not a rigid camera-to-world pose")
        c2w = P.tolist()
    return K, c2w


def _ingest_view(ws: Workspace, obj: SourceObject, view: SourceView, gt_ids: set[int] | None) -> dict[str, Any]:
    check_id("view name", view.name)
    object_id = obj.object_id

    def read(path: Path) -> bytes:  # every source byte comes through the containment check
        return read_inside(obj.root or path.parent, path)

    img = load_image(view.image, data=read(view.image))
    size = img.size
    K, c2w = validate_camera(view, size)
    # Every file goes beside the one of the record in force, not over it (fsutil.write_beside):
    # a re-ingest killed before its record leaves the old record with its own files.
    folder = ws.object_dir(object_id) / "views"
    entry: dict[str, Any] = {"name": view.name, "image": None, "width": size[0],
                             "height": size[1], "reencoded": img.reencoded, "source_file": view.image.name,
                             "K": K, "c2w": c2w, "mask": None, "depth": None, "gt_parts": None}
    mask = None
    if view.mask is not None:
        mask = load_mask(view.mask, size, view.mask_threshold, data=read(view.mask))
    elif img.alpha is not None:
        mask = img.alpha > 0
    if mask is not None:
        if not mask.any():
            raise ItemError(f"view {view.name}: the object mask is empty")
        entry["mask"] = "views/" + write_beside(folder, f"{view.name}.mask", ".png",
                                                write_label_png(mask.astype(np.uint8) * 255))
    if view.depth is not None:
        depth = load_depth(view.depth, size, invalid_above=view.depth_invalid_above, data=read(view.depth))
        buf = io.BytesIO()
        np.save(buf, depth, allow_pickle=False)
        entry["depth"] = "views/" + write_beside(folder, f"{view.name}.depth", ".npy", buf.getvalue())
    if view.gt_parts is not None:
        parts = read_label_png(view.gt_parts, data=read(view.gt_parts), stored_dtype=True)
        if (parts.shape[1], parts.shape[0]) != size:
            raise ItemError(f"view {view.name}: ground-truth part map is {parts.shape[1]}x{parts.shape[0]}, image is {size[0]}x{size[1]}")
        unknown = set(ids_in(parts)) - {0} - (gt_ids or set())
        if unknown:
            raise ItemError(f"view {view.name}: part ids {sorted(unknown)[:5]} are not in gt/parts.json")
        entry["gt_parts"] = "views/" + write_beside(folder, f"{view.name}.gt_parts", ".png", write_label_png(parts))
        if mask is not None:  # readers of both then need only the part map (labels.read_part_map)
            entry["gt_covers_mask"] = not bool((mask & (parts == 0)).any())
    # Image bytes last among the view's files: a view entry exists only in the record.
    entry["image"] = "views/" + write_beside(folder, view.name, img.ext, img.data)
    return entry


def prune_views(ws: Workspace, object_id: str, record: dict[str, Any]) -> None:
    """Once the object's new record is written: remove the view files it does not name
    (those of the record it replaced, or of a re-ingest that was killed)."""
    named = names_in(record.get("views", []), ("image", "mask", "depth", "gt_parts"))
    prune_unnamed(ws.object_dir(object_id) / "views", named)


def _validate_gt(gt: dict[str, dict[str, Any]], table: MaterialTable) -> dict[str, dict[str, Any]]:
    clean = {}
    for pid, part in gt.items():
        if not str(pid).isdigit() or int(pid) <= 0:
            raise ItemError(f"gt/parts.json: part id {pid!r} must be a positive integer")
        if not isinstance(part, dict) or part.get("material") not in table.by_name:
            material = part.get("material") if isinstance(part, dict) else part
            raise ItemError(f"gt/parts.json: part {pid} has material {material!r}, not in the material table")
        scale = part.get("shore_scale")
        shore = part.get("shore")
        if shore is not None:
            if scale not in ("A", "D") or not isinstance(shore, (int, float)) or not 0 <= shore <= 100:
                raise ItemError(f"gt/parts.json: part {pid} needs shore 0-100 with shore_scale A or D")
        clean[str(int(pid))] = dict(part)
    return clean


def ingest_object(ws: Workspace, obj: SourceObject, *, views: int | None = None) -> dict[str, Any]:
    """Copy one source object into the workspace; returns its record (written by the caller last)."""
    check_id("object id", obj.object_id)
    if obj.split is not None and obj.split not in SPLITS:
        raise ItemError(f"split {obj.split!r} is not one of {', '.join(SPLITS)}")
    if obj.mass_kg is not None and (not isinstance(obj.mass_kg, (int, float)) or not math.isfinite(obj.mass_kg) or obj.mass_kg <= 0):
        raise ItemError(f"mass_kg {obj.mass_kg!r} must be a positive number")
    if not obj.views:
        reason = obj.view_errors[0]["reason"] if obj.view_errors else "no view images"
        raise ItemError(f"no usable views ({reason})")
    gt = _validate_gt(obj.gt_parts, ws.materials) if obj.gt_parts is not None else None
    gt_ids = {int(k) for k in gt} if gt is not None else None
    entries, failed = [], list(obj.view_errors)
    for view in pick_evenly(obj.views, views):
        try:
            entries.append(_ingest_view(ws, obj, view, gt_ids))
        except ItemError as exc:
            failed.append({"view": printable(view.name), "reason": str(exc)})
    if not entries:
        raise ItemError(f"no usable views ({failed[0]['reason']})")
    return {
        "object_id": obj.object_id, "source": obj.source,
        **split_of(ws, obj.object_id, obj.split or hash_split(obj.object_id), "source" if obj.split else "hash"),
        "mass_kg": float(obj.mass_kg) if obj.mass_kg is not None else None,
        "views": entries, "failed_views": failed, "gt": {"parts": gt} if gt is not None else None,
    }
