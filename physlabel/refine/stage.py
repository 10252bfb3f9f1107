"""Refine: cross-view correspondence, composite correction and majority vote per physical part."""
from __future__ import annotations

from typing import Any

import numpy as np

from physlabel.errors import ItemError, UserError
from physlabel.fsutil import atomic_write_bytes
from physlabel.imageio import check_same_size, load_depth, read_label_png, read_rgb
from physlabel.labels import ACCEPTED, gt_truth_of_parts
from physlabel.query.panels import encode
from physlabel.query.stage import VLMStage, invalid_kind
from physlabel.refine.composite import build_composite, parse_corrections, refine_schema
from physlabel.refine.correspondence import ViewParts, build_tracks
from physlabel.refine.vote import vote
from physlabel.vlm.base import TRANSIENT_KINDS, VLMRequest, stop_on_setup_failure
from physlabel.vlm.prompts import render
from physlabel.workspace import Workspace


class RefineStage(VLMStage):
    name = "refine"
    upstream = "query"

    def __init__(self, *, tile_size: int = 320, prompt_version: str = "refine_v1", preview: bool = False,
                 composite: bool = True, **kw: Any):
        if tile_size < 64:
            raise UserError("--tile-size must be at least 64 pixels")
        self.prompt_version = prompt_version
        render(prompt_version, vocabulary="", labels="")  # the template must exist
        self.tile_size, self.preview, self.composite = tile_size, preview, composite
        super().__init__(**kw)

    @property
    def object_threads(self) -> int:
        return max(1, self._concurrency)  # one composite call per object

    def summary(self, ws: Workspace) -> dict[str, Any]:
        return composite_report(ws)

    def config(self) -> dict[str, Any]:
        return {**self.backend_config(), "tile_size": self.tile_size, "composite": self.composite}

    def _views(self, ws: Workspace, object_id: str) -> list[ViewParts]:
        record = ws.object_record(object_id)
        segment = ws.read_record("segment", object_id) or {}
        views = []
        for view in record["views"]:
            seg = segment.get("views", {}).get(view["name"])
            if not seg or seg.get("status") != "ok":
                continue
            depth = load_depth(ws.object_file(object_id, view["depth"])) if view.get("depth") else None
            rgb, parts = read_rgb(ws.object_file(object_id, view["image"])), read_label_png(ws.object_file(object_id, seg["parts"]))
            check_same_size(f"view {view['name']}", rgb, parts, "its part map")
            if depth is not None:
                check_same_size(f"view {view['name']}", rgb, depth, "its depth map")
            views.append(ViewParts(
                name=view["name"], parts=parts, rgb=rgb, depth=depth,
                K=np.asarray(view["K"], np.float64) if view.get("K") else None,
                c2w=np.asarray(view["c2w"], np.float64) if view.get("c2w") else None))
        return views

    def process(self, ws: Workspace, object_id: str) -> dict[str, Any]:
        query = ws.read_record("query", object_id) or {}
        raw = {(a["view"], int(a["part"])): a for a in query.get("answers", []) if a.get("status") == ACCEPTED}
        views = self._views(ws, object_id)
        if not views:
            raise ItemError("no segmented views")
        tracks = build_tracks(views)
        corrections, composite_info = {}, {"status": "skipped", "reason": "single view"}
        if len(views) > 1:
            if self.composite:
                corrections, composite_info = self._correct(ws, object_id, views, raw)
            else:
                composite_info = {"status": "disabled"}
        # Without corrections (call failed, answer unusable, disabled) the vote still decides.
        labels, summaries = vote(tracks.members, raw, corrections, ws.materials, refined=len(views) > 1)
        # the vote alone, before any correction: what needs no model beyond the query (score)
        voted = labels if not corrections else vote(tracks.members, raw, {}, ws.materials, refined=len(views) > 1)[0]
        if self.preview:
            self._write_preview(ws, object_id, views, labels)
        record = {"labels": labels, "vote_labels": [{"view": l["view"], "part": l["part"], "material": l["material"]}
                                                    for l in voted],
                  "tracks": summaries, "correspondence": {"method": tracks.method,
                  "edges": tracks.edges[:500]}, "composite": composite_info, "mock": self.is_mock}
        if composite_info["status"] == "failed" and composite_info.get("error_kind") in TRANSIENT_KINDS:
            # kept with the vote's labels, and asked again by the next run (runner: `incomplete`)
            record["incomplete"] = f"composite correction failed ({composite_info['reason']}); vote labels kept"
        return record

    def _correct(self, ws: Workspace, object_id: str, views: list[ViewParts], raw: dict) -> tuple[dict, dict]:
        client = self.client_for(ws)
        comp = build_composite(views, tile=self.tile_size)
        tag_of = {name: tag for tag, name in comp.tags.items()}
        vocabulary = ws.materials.names
        lines = [f"{tag_of[v]}.P{p}: {a['material']} (confidence {a['confidence']:.2f})" for (v, p), a in sorted(raw.items())]
        prompt = render(self.prompt_version, vocabulary="\n".join(f"- {m}" for m in vocabulary),
                        labels="\n".join(lines) or "(none)")
        data, mime = encode(comp.image, "jpeg")
        if self.preview:
            atomic_write_bytes(ws.object_dir(object_id) / "refine" / "composite.jpg", data)
        parts_of = {v.name: set(v.part_ids()) for v in views}
        schema = refine_schema(vocabulary, list(comp.tags), max_part=max((max(p, default=1) for p in parts_of.values()), default=1),
                               max_items=sum(len(p) for p in parts_of.values()))
        request = VLMRequest(images=[data], mime=mime, prompt=prompt, schema=schema,
                             task="refine", hints=self._hints(ws, object_id, views, raw))
        result = client.ask(request, lambda text: parse_corrections(text, comp.tags, parts_of, vocabulary)[0] is not None)
        info: dict[str, Any] = {"cached": result.cached, "attempts": result.attempts, "latency_s": round(result.latency_s, 4),
                                "finish_reason": result.finish_reason}
        if result.text is None:
            stop_on_setup_failure(result.error_kind, result.error)  # not a record with the vote's labels alone
            return {}, {**info, "status": "failed", "error_kind": result.error_kind, "reason": result.error}
        good, dropped = parse_corrections(result.text, comp.tags, parts_of, vocabulary)
        if good is None:
            kind, reason = invalid_kind(result, dropped[0])
            return {}, {**info, "status": "failed", "error_kind": kind, "reason": reason, "raw": result.text[:500]}
        return ({(c["view"], c["part"]): c["material"] for c in good},
                {**info, "status": "ok", "corrections": good, "dropped": dropped})

    def _hints(self, ws: Workspace, object_id: str, views: list[ViewParts], raw: dict) -> dict[str, Any]:
        """Ground truth for the mock backend only (never sent to a real model)."""
        if not self.is_mock:
            return {}
        by_name = {v["name"]: v for v in ws.object_record(object_id)["views"]}
        truth: dict[tuple[str, int], str] = {}
        for view in views:
            for p, m in gt_truth_of_parts(ws, object_id, by_name[view.name], view.parts)[0].items():
                truth[(view.name, p)] = m
        tag_of = {v.name: f"V{k}" for k, v in enumerate(views)}
        return {"key": object_id, "labels": [{"view": tag_of[v], "part": p, "material": a["material"],
                                              "truth": truth.get((v, p))} for (v, p), a in sorted(raw.items())]}

    def _write_preview(self, ws: Workspace, object_id: str, views: list[ViewParts], labels: list[dict]) -> None:
        text = {(l["view"], l["part"]): ("*" if l["refined"] else "") + l["material"] for l in labels}
        data, _ = encode(build_composite(views, tile=self.tile_size, labels=text).image, "png")
        atomic_write_bytes(ws.object_dir(object_id) / "refine" / "result.png", data)


def composite_report(ws: Workspace) -> dict[str, Any]:
    """How the composite corrections went over the workspace: status counts and reasons."""
    statuses: dict[str, int] = {}
    reasons: dict[str, int] = {}
    corrected = 0
    for _, rec in ws.iter_records("refine"):
        info = rec.get("composite", {})
        statuses[info.get("status", "?")] = statuses.get(info.get("status", "?"), 0) + 1
        if info.get("status") == "failed":
            reasons[info.get("reason", "?")] = reasons.get(info.get("reason", "?"), 0) + 1
        corrected += len(info.get("corrections", []))
    return {"composite": statuses, "composite_failures": reasons, "corrections": corrected}
