"""`physlabel review WS --export DIR`: the same pages as files, read-only, that open from disk.

The layout is the server's (index.html, summary.html, objects/<id>.html,
media/<id>/views/..., media/<id>/panels/...), so every relative link works unchanged.
"""
from __future__ import annotations

from pathlib import Path

from physlabel.errors import ItemError, UserError
from physlabel.fsutil import atomic_write_bytes, atomic_write_text
from physlabel.review import media, pages
from physlabel.review.data import object_parts
from physlabel.workspace import Workspace


def export(ws: Workspace, out: str | Path, *, progress: bool = False) -> dict[str, int]:
    """Write every page and picture under `out`; returns counts of what was written."""
    out = Path(out)
    if out.resolve() == ws.root.resolve() or ws.root.resolve() in out.resolve().parents:
        raise UserError(f"export folder {out} lies inside the workspace; choose a folder outside it")
    atomic_write_text(out / "index.html", pages.queue_page(ws, live=False))
    atomic_write_text(out / "summary.html", pages.summary_page(ws, live=False))
    counts = {"objects": 0, "views": 0, "panels": 0}
    for object_id in ws.object_ids():
        atomic_write_text(out / "objects" / f"{object_id}.html", pages.object_page(ws, object_id, live=False))
        for view in ws.object_record(object_id)["views"]:
            data, _ = media.view_image(ws, object_id, view["name"])
            atomic_write_bytes(out / "media" / object_id / "views" / f"{view['name']}{media.image_suffix(view)}", data)
            counts["views"] += 1
        for p in object_parts(ws, object_id)[0]:
            try:
                data, mime = media.panel_image(ws, object_id, p.view, p.part)
            except ItemError:  # a part the segmentation no longer has: its page says so
                continue
            suffix = ".png" if mime == "image/png" else ".jpg"  # the name the page links (media.panel_suffix)
            atomic_write_bytes(out / "media" / object_id / "panels" / f"{p.view}_p{p.part}{suffix}", data)
            counts["panels"] += 1
        counts["objects"] += 1
        if progress:
            print(f"\rexport: {counts['objects']} objects", end="", flush=True)
    if progress:
        print()
    return counts
