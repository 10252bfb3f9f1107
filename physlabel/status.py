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
        done = shard_objects_done(ws) if stage == "rasterize" else {o for o in ids if ws.has_record(stage, o)}
        failed = [f for f in failures if f not in done]
        # Item failures inside finished objects: views that ingest or segment could not use
        # (the later stages' records keep no per-view status, so they are not read).
        view_failures = 0
        if stage == "ingest":
            view_failures = sum(len(ws.object_record(o).get("failed_views", [])) for o in ids)
        elif stage == "segment":
            view_failures = sum(1 for o in done for v in (ws.read_record(stage, o) or {}).get("views", {}).values()
                                if v.get("status") == "failed")
        total = len(ids) + (len([f for f in failures if f not in ids]) if stage == "ingest" else 0)
        stages[stage] = {"done": len(done), "failed": len(failed), "pending": max(total - len(done) - len(failed), 0),
                         "failures": failures, "view_failures": view_failures}
    return {"objects": len(ids), "stages": stages}
