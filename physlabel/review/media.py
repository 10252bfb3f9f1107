"""Pictures for the review pages: the view images as stored, part outlines as SVG paths
(so the page recolours them when a label changes, and a click picks a part), and the
three-panel query image of a part."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from physlabel.errors import ItemError
from physlabel.imageio import read_label_png, read_rgb
from physlabel.labels import segment_foreground
from physlabel.query.panels import PanelComposer, encode
from physlabel.workspace import Workspace

MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}


def view_entry(ws: Workspace, object_id: str, view: str) -> dict:
    for entry in ws.object_record(object_id)["views"]:
        if entry["name"] == view:
            return entry
    raise ItemError(f"{object_id} has no view {view!r}")


def view_image(ws: Workspace, object_id: str, view: str) -> tuple[bytes, str]:
    """The view's image bytes as ingest stored them, and their MIME type."""
    path = ws.object_file(object_id, view_entry(ws, object_id, view)["image"])
    return path.read_bytes(), MIME.get(path.suffix.lower(), "application/octet-stream")


def image_suffix(view: dict) -> str:
    return Path(view["image"]).suffix.lower() or ".png"


def part_map(ws: Workspace, object_id: str, view: str) -> np.ndarray | None:
    entry = ((ws.read_record("segment", object_id) or {}).get("views") or {}).get(view)
    if not entry or entry.get("status") != "ok":
        return None
    return read_label_png(ws.object_file(object_id, entry["parts"]))


def outlines(parts: np.ndarray) -> dict[int, str]:
    """part id -> SVG path of its outline (holes included; fill-rule evenodd), in pixels."""
    out = {}
    for pid in np.unique(parts[parts > 0]).tolist():
        contours, _ = cv2.findContours((parts == pid).astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        pieces = []
        for c in contours:
            c = cv2.approxPolyDP(c, 0.7, True).reshape(-1, 2)
            if len(c) >= 2:
                pieces.append("M" + "L".join(f"{x} {y}" for x, y in c.tolist()) + "Z")
        if pieces:
            out[int(pid)] = "".join(pieces)
    return out


def _saved_panel(ws: Workspace, object_id: str, view: str, part: int) -> Path | None:
    for ext in (".jpg", ".png"):
        saved = ws.object_dir(object_id) / "query" / f"{view}_p{int(part)}{ext}"
        if saved.is_file():
            return saved
    return None


def panel_suffix(ws: Workspace, object_id: str, view: str, part: int) -> str:
    """The file suffix of panel_image's bytes: .png for a panel the query saved as PNG
    (--panel-format png --save-panels), else .jpg (saved or composed as JPEG)."""
    saved = _saved_panel(ws, object_id, view, part)
    return saved.suffix if saved is not None else ".jpg"


def panel_image(ws: Workspace, object_id: str, view: str, part: int) -> tuple[bytes, str]:
    """The three-panel query image of one part: the one the query saved (--save-panels),
    else composed again the same way at the query's panel size."""
    saved = _saved_panel(ws, object_id, view, part)
    if saved is not None:
        return saved.read_bytes(), MIME[saved.suffix]
    entry = ((ws.read_record("segment", object_id) or {}).get("views") or {}).get(view)
    if not entry or entry.get("status") != "ok":
        raise ItemError(f"{object_id}: view {view} is not segmented")
    rgb = read_rgb(ws.object_file(object_id, view_entry(ws, object_id, view)["image"]))
    parts = read_label_png(ws.object_file(object_id, entry["parts"]))
    if not (parts == int(part)).any():
        raise ItemError(f"{object_id}: view {view} has no part {part}")
    fg = segment_foreground(ws, object_id, entry)
    size = int(((ws.read_record("query", object_id) or {}).get("config") or {}).get("panel_size") or 336)
    return encode(PanelComposer.from_rgb(rgb, parts, foreground=fg, panel=size).compose(int(part)), "jpeg")
