"""Per-stage progress of a workspace, read from records and failure files only."""
from __future__ import annotations

from typing import Any

from physlabel.stages.rasterize import shard_objects_done
from physlabel.workspace import STAGES, Workspace


def workspace_status(ws: Workspace) -> dict[str, Any]:
    ids = ws.object_ids()
    stages: dict[str, Any] = {}
    for stage in STAGES:
        failures = ws.failures(stage)
        if stage == "rasterize":
            done = shard_objects_done(ws)
        else:
            done = {o for o in ids if ws.has_record(stage, o)}
        view_failures = 0
        if stage == "ingest":
            view_failures = sum(len(ws.object_record(o).get("failed_views", [])) for o in ids)
        else:
            for o in done:
                rec = ws.read_record(stage, o) or {}
                view_failures += sum(1 for v in (rec.get("views") or {}).values()
                                     if isinstance(v, dict) and v.get("status") == "failed")
        total = len(ids) if stage != "ingest" else len(ids) + len([f for f in failures if f not in ids])
        stages[stage] = {"done": len(done), "failed": len([f for f in failures if f not in done]),
                         "pending": max(total - len(done) - len([f for f in failures if f not in done]), 0),
                         "failures": failures, "view_failures": view_failures}
    return {"objects": len(ids), "stages": stages}
