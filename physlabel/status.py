"""Per-stage state of every object, read from records, failure files and reports only.

States (docs/workspace.md):
- done: a record made from the current upstream records with the stage's last settings;
- stale: a record exists but an upstream stage changed since it was made, or the stage
  last ran with other settings (what changed is given);
- failed: the last try failed (why; a kept earlier result is said), retried by a rerun;
- incomplete: a record was kept but part of it failed (e.g. refine's composite call);
- blocked: an upstream stage is not done for this object (which one);
- pending: upstream is done, this stage has not run on it yet.

Beside the stages, `human` counts a person's corrections (physlabel review): those in force
and those gone stale because the segmentation under them changed.
"""
from __future__ import annotations

import collections
from typing import Any

from physlabel.errors import ItemError
from physlabel.lock import lock_holder
from physlabel.review.corrections import human_summary
from physlabel.stages.rasterize import RasterizeConfig, current_shard_objects
from physlabel.workspace import STAGES, UPSTREAM, Workspace

DONE, STALE, FAILED, INCOMPLETE, BLOCKED, PENDING = "done", "stale", "failed", "incomplete", "blocked", "pending"
STATES = (DONE, STALE, FAILED, INCOMPLETE, BLOCKED, PENDING)


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> dict[str, Any]:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = value
    return out


def config_changes(old: dict[str, Any] | None, new: dict[str, Any] | None, limit: int = 3) -> str:
    """'min_confidence 0.5 -> 0.7, ...': the settings that differ between two configs."""
    a, b = _flatten("", old or {}, {}), _flatten("", new or {}, {})
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    shown = ", ".join(f"{k} {a.get(k)!r} -> {b.get(k)!r}" for k in keys[:limit])
    return shown + (f" (+{len(keys) - limit} more)" if len(keys) > limit else "") if keys else "material table"


def _object_stage_state(ws: Workspace, stage: str, object_id: str, last: dict[str, Any] | None,
                        failure: dict[str, Any] | None, states: dict[str, dict[str, tuple[str, str]]]) -> tuple[str, str]:
    try:
        record = ws.read_record(stage, object_id)
        outdated = _outdated(ws, stage, object_id, record, last) if record is not None else None
    except ItemError as exc:  # a record that cannot be read
        return FAILED, str(exc)
    if record is None:
        if failure:
            return FAILED, failure["reason"]
        upstream = UPSTREAM[stage]
        up_state = states[upstream].get(object_id, (DONE, ""))[0] if upstream != "ingest" else DONE
        if up_state != DONE:
            return BLOCKED, f"by {upstream} ({up_state})"
        return PENDING, ""
    if failure and failure["reason"] == record.get("incomplete"):  # the record's own note (run_item)
        failure = None
    if failure:  # the last try failed: that comes first, whatever the kept result is
        return FAILED, f"{failure['reason']} (the earlier result is kept" + (f"; it is stale: {outdated})" if outdated else ")")
    if outdated:
        return STALE, outdated
    if record.get("incomplete"):
        return INCOMPLETE, record["incomplete"]
    return DONE, ""


def _ingest_state(ws: Workspace, object_id: str) -> tuple[str, str]:
    try:
        ws.object_record(object_id)
    except ItemError as exc:
        return FAILED, str(exc)
    return DONE, ""


def _outdated(ws: Workspace, stage: str, object_id: str, record: dict[str, Any], last: dict[str, Any] | None) -> str | None:
    """Why a record is stale (an upstream record changed, or the stage last ran with other
    settings), or None."""
    if (changed := ws.stale_link(stage, object_id)) is not None:
        return f"{changed} changed since"
    if last and record.get("config_fingerprint") != last.get("config_fingerprint"):
        return f"settings changed: {config_changes(record.get('config'), last.get('config'))}"
    return None


def workspace_status(ws: Workspace) -> dict[str, Any]:
    with ws.snapshot():  # each record file read once, however many chains pass through it
        return _workspace_status(ws)


def _workspace_status(ws: Workspace) -> dict[str, Any]:
    ids = ws.object_ids()
    states: dict[str, dict[str, tuple[str, str]]] = {}
    stages: dict[str, Any] = {}
    for stage in STAGES:
        failures = ws.failure_records(stage)
        if stage == "ingest":
            per = {o: _ingest_state(ws, o) for o in ids}
            per.update({o: (FAILED, f["reason"]) for o, f in failures.items() if o not in per})
        elif stage == "rasterize":
            per = _rasterize_states(ws, ids, failures, states)
        else:
            last = ws.read_report(stage)
            per = {o: _object_stage_state(ws, stage, o, last, failures.get(o), states) for o in ids}
        states[stage] = per
        counts = collections.Counter(state for state, _ in per.values())
        entry: dict[str, Any] = {state: counts[state] for state in STATES}
        entry["failures"] = {o: why for o, (state, why) in per.items() if state == FAILED}
        entry["details"] = {state: {o: why for o, (s, why) in per.items() if s == state}
                            for state in (STALE, INCOMPLETE, BLOCKED) if counts[state]}
        entry["failure_kinds"] = dict(collections.Counter(f["kind"] for o, f in failures.items()
                                                          if per.get(o, (None,))[0] == FAILED))
        entry["view_failures"] = _view_failures(ws, stage, [o for o, (s, _) in per.items() if s == DONE])
        stages[stage] = entry
    return {"objects": len(ids), "stages": stages, "human": human_summary(ws, ids), "lock": lock_holder(ws.root),
            "pipeline": ws.read_pipeline()}


def _rasterize_states(ws: Workspace, ids: list[str], failures: dict[str, dict], states: dict) -> dict[str, tuple[str, str]]:
    last = ws.read_report("rasterize") or {}
    config = RasterizeConfig(**{k: v for k, v in (last.get("config") or {}).items()
                                if k in RasterizeConfig.__dataclass_fields__})
    current, written, excluded = current_shard_objects(ws, config)
    per = {}
    for o in ids:
        if o in failures:
            per[o] = (FAILED, failures[o]["reason"])
        elif o in current:
            per[o] = (DONE, "")
        elif o in written:  # in a shard, but not with its current labels
            per[o] = (STALE, excluded.get(o, "its labels changed since its shard was written"))
        elif o in excluded:
            per[o] = (BLOCKED, excluded[o])
        else:
            per[o] = (PENDING, "")
    return per


def _view_failures(ws: Workspace, stage: str, done: list[str]) -> int:
    """Item failures inside finished objects: views that ingest, segment or query could not
    use (refine's and rasterize's records keep no per-view status, so they are not read)."""
    if stage == "ingest":
        return sum(len(ws.object_record(o).get("failed_views", [])) for o in done)
    if stage == "segment":
        return sum(1 for o in done for v in (ws.read_record(stage, o) or {}).get("views", {}).values()
                   if v.get("status") == "failed")
    if stage == "query":
        return sum(len((ws.read_record(stage, o) or {}).get("failed_views", [])) for o in done)
    return 0
