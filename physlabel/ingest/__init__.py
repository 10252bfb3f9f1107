"""`physlabel ingest`: build a workspace from a folder, ABO or ABO-500 source."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from physlabel import __version__
from physlabel.errors import ItemError, UserError
from physlabel.fsutil import is_utf8, printable
from physlabel.holdout import apply_to_records as apply_holdout, for_ingest as holdout_for_ingest
from physlabel.ingest.abo import AboLayout
from physlabel.ingest.abo500 import Abo500Layout
from physlabel.ingest.common import ingest_object, prune_views
from physlabel.ingest.folder import FolderLayout
from physlabel.material_table import load_table
from physlabel.stages.executors import LocalExecutor
from physlabel.stages.report import SKIPPED, Outcome, StageReport
from physlabel.stages.runner import after_cleaning, run_item
from physlabel.workspace import Workspace

log = logging.getLogger(__name__)
LAYOUTS = ("auto", "folder", "abo", "abo500")


def open_layout(src: Path, layout: str, listings: Path | None = None):
    if not src.is_dir():
        raise UserError(f"source {src} is not a folder")
    if layout == "auto":
        layout = "abo500" if Abo500Layout.detect(src) else "abo" if AboLayout.detect(src) else "folder"
    if layout == "abo500":
        return Abo500Layout(src)
    if layout == "abo":
        return AboLayout(src, listings)
    if layout == "folder":
        return FolderLayout(src)
    raise UserError(f"unknown layout {layout!r} (choose from {', '.join(LAYOUTS)})")


@dataclass(frozen=True)
class _IngestWork:
    ws: Workspace
    reader: Any
    views: int | None
    force: bool

    def __call__(self, object_id: str) -> Outcome:
        ws = self.ws
        if not is_utf8(object_id):
            # its undecodable bytes must reach no file name, record or terminal: fail it by its printable name
            return run_item(ws, "ingest", printable(object_id), lambda: _not_utf8(object_id))[0]
        try:
            if not self.force and ws.has_record("ingest", object_id):
                return Outcome(SKIPPED)
        except ItemError:
            pass  # an invalid id: ws.object_dir in after_cleaning fails it with the reason
        produce = after_cleaning(ws, object_id, lambda: ingest_object(ws, self.reader.load_object(object_id),
                                                                         views=self.views))
        outcome, record = run_item(ws, "ingest", object_id, produce, lambda record: {"version": __version__, **record})
        if record is not None:
            prune_views(ws, object_id, record)  # files only the replaced record named
        return outcome


def _not_utf8(object_id: str):
    raise ItemError(f"object folder {printable(object_id)!r} has a name that is not valid UTF-8; "
                    "rename it (letters, digits, '.', '_', '-')")


def ingest(src: str | Path, ws_root: str | Path, *, layout: str = "auto", views: int | None = None,
           force: bool = False, workers: int = 1, materials: str | Path | None = None,
           listings: str | Path | None = None, progress: bool = True,
           holdout: str | Path | None = None) -> StageReport:
    """Build (or extend) workspace `ws_root` from `src`; finished objects are skipped on rerun.

    `holdout`: an ABO-500 folder (or its splits.json) whose test items go to the test split
    (physlabel.holdout); an ABO-500 source holds its own test list out anyway."""
    src = Path(src)
    if views is not None and views < 1:
        raise UserError("--views must be at least 1")
    reader = open_layout(src, layout, Path(listings) if listings else None)
    if hasattr(reader, "preload"):
        reader.preload()  # a bad file shared by all objects stops here, before the workspace is touched
    table = load_table(materials)
    ws_path = Path(ws_root)
    if (ws_path / "workspace.json").is_file():
        old = Workspace.open(ws_path)  # a corrupt workspace.json stops here, naming itself
        if materials is None:
            table = old.materials  # keep the table the workspace was built with
    held = holdout_for_ingest(reader, holdout, ws_path)
    ws = Workspace.create(ws_path, info={"source": str(src.resolve()), "layout": reader.name,
                                         "ingest": {"views": views}, "version": __version__,
                                         **({"holdout": held} if held else {})}, table=table)
    for object_id in apply_holdout(ws):
        log.warning("%s: moved to the test split (%s hold-out)", object_id, held["name"])
    with ws.lock():
        ids = _drop_duplicates(ws, reader.list_objects())
        report = LocalExecutor(workers=workers).map("ingest", ids, _IngestWork(ws, reader, views, force),
                                                   progress=progress)
        ws.write_report("ingest", {**report.as_dict(), "layout": reader.name, "source": str(src)})
    return report


def _drop_duplicates(ws: Workspace, ids: list[str]) -> list[str]:
    """Ids equal up to case would share a folder on case-insensitive filesystems: keep the first."""
    seen: dict[str, str] = {}
    keep = []
    for object_id in ids:
        key = object_id.lower()
        if key in seen:
            ws.record_failure("ingest", printable(object_id),
                              printable(f"duplicate object id: {object_id!r} collides with {seen[key]!r}"))
            continue
        seen[key] = object_id
        keep.append(object_id)
    return keep
