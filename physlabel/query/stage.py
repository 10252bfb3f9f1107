"""Query: every segmented part gets a material and a Shore range from a vision-language model.

Per (view, part): a three-panel image and the prompt go to the backend through the cached
client; each answer is validated against the schema and kept with its status (accepted,
low_confidence, invalid, error). Only accepted answers are used downstream.
"""
from __future__ import annotations

import collections
import logging
import socket
import statistics
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from physlabel.errors import ItemError, TransientError, UserError
from physlabel.fsutil import atomic_write_bytes
from physlabel.heap import keep_freed_buffers
from physlabel.imageio import check_same_size, read_bgr, read_label_png
from physlabel.labels import gt_truth_of_parts, segment_foreground
from physlabel.query.panels import PanelComposer
from physlabel.query.panel_pool import close_panel_pools, panel_pool
from physlabel.stages.executors import map_ordered
from physlabel.identity import fingerprint
from physlabel.vlm.base import (TRANSIENT_KINDS, EncodedImage, VLMRequest, backend_identity, build_backend,
                                stop_on_setup_failure)
from physlabel.vlm.cache import CallCache
from physlabel.vlm.client import CallResult, VLMClient
from physlabel.vlm.prompts import load_template, render
from physlabel.vlm.schema import ERROR, INVALID, part_schema, validate_part_answer
from physlabel.workspace import Workspace

log = logging.getLogger(__name__)


def cache_path(ws: Workspace) -> Path:
    """One SQLite file per host: SQLite's locking does not work across hosts on NFS/Lustre,
    so Ray workers on several nodes must not share a file."""
    return ws.root / "cache" / f"vlm-{socket.gethostname()}.sqlite"


class VLMStage:
    """What the query and refine stages share: a backend built lazily in the process that
    uses it (never in a driver that only hands out objects) and its cached client."""

    name = ""
    upstream = ""
    prompt_version = ""

    def __init__(self, *, backend: str = "mock", backend_options: dict[str, Any] | None = None,
                 answer_retries: int = 1):
        self.backend_name = backend
        self.backend_options = dict(backend_options or {})
        self.answer_retries = answer_retries
        self._client: VLMClient | None = None
        self._client_lock = threading.Lock()
        self.identity = backend_identity(backend, self.backend_options)  # hashes local weights once
        if backend == "http":
            build_backend(backend, **self.backend_options)  # bad options fail before any object (no model here)

    @property
    def object_threads(self) -> int:
        """Objects in flight at once, so the backend's pool never drains between objects."""
        return max(1, self._concurrency // 4)

    @property
    def _concurrency(self) -> int:
        return int(self.backend_options.get("concurrency", 8)) if self.backend_name == "http" else 1

    @property
    def client(self) -> VLMClient:
        # The object threads start together: one of them builds the backend (a local model
        # loads its weights once) and the client whose pool bounds the requests in flight.
        with self._client_lock:
            if self._client is None:
                backend = build_backend(self.backend_name, **self.backend_options)
                self._client = VLMClient(backend, None, prompt_version=self.prompt_version,
                                         answer_retries=self.answer_retries, identity=self.identity)
            return self._client

    def client_for(self, ws: Workspace) -> VLMClient:
        client = self.client
        with self._client_lock:
            if client.cache is None:
                client.cache = CallCache(cache_path(ws))
        return client

    def preflight(self) -> None:
        """Once, in the driver: an http server must answer and serve the model."""
        if self.backend_name == "http":
            build_backend("http", **self.backend_options).check_server()

    def backend_config(self) -> dict[str, Any]:
        return {**self.identity, "prompt_version": self.prompt_version,
                "prompt_sha": fingerprint(load_template(self.prompt_version))}

    @property
    def is_mock(self) -> bool:
        return self.backend_name == "mock"

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_client"] = None  # each process builds its own backend and cache connection
        state.pop("_client_lock", None)  # a lock does not pickle; __setstate__ makes a new one
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._client_lock = threading.Lock()


class QueryStage(VLMStage):
    name = "query"
    upstream = "segment"

    def __init__(self, *, min_confidence: float = 0.5, panel_size: int = 336, panel_format: str = "jpeg",
                 save_panels: bool = False, prompt_version: str = "query_v1", panel_workers: int = 0, **kw: Any):
        if not 0 <= min_confidence <= 1:
            raise UserError("--min-confidence must lie in [0, 1]")
        if panel_size < 32:
            raise UserError("--panel-size must be at least 32 pixels")
        self.prompt_version = prompt_version
        render(prompt_version, vocabulary="")  # the template must exist
        self.min_confidence, self.panel_size, self.panel_format = min_confidence, panel_size, panel_format
        self.save_panels = save_panels
        if panel_workers < 0:
            raise UserError("--panel-workers must be 0 or more")
        self.panel_workers = panel_workers  # processes building panels (query/panel_pool.py); 0: in the caller
        super().__init__(**kw)

    def close(self) -> None:
        """At the end of the stage (runner.run_stage): the panel worker processes exit."""
        close_panel_pools()

    def config(self) -> dict[str, Any]:
        return {**self.backend_config(), "min_confidence": self.min_confidence, "panel_size": self.panel_size,
                "panel_format": self.panel_format}

    def summary(self, ws: Workspace) -> dict[str, Any]:
        return query_report(ws)

    def _panel_jobs(self, ws: Workspace, object_id: str) -> list["PanelJob"]:
        record = ws.object_record(object_id)
        segment = ws.read_record("segment", object_id) or {}
        gt_parts = (record.get("gt") or {}).get("parts") if self.is_mock else None
        jobs = []
        for view in record["views"]:
            seg = segment.get("views", {}).get(view["name"])
            if seg and seg.get("status") == "ok":
                jobs.append(PanelJob(str(ws.root), object_id, view, seg, self.panel_size, self.panel_format,
                                     self.save_panels, self.is_mock, gt_parts))
        return jobs

    def process(self, ws: Workspace, object_id: str) -> dict[str, Any]:
        client = self.client_for(ws)
        vocabulary = ws.materials.names
        prompt = render(self.prompt_version, vocabulary="\n".join(f"- {m}" for m in vocabulary))
        schema = part_schema(vocabulary)
        parses = lambda text: validate_part_answer(text, vocabulary, 0.0).answer is not None
        failed_views: list[dict] = []
        items, futures = [], []
        jobs = self._panel_jobs(ws, object_id)
        # Views come back in order as they are built (in panel worker processes when there
        # are any); a part's call is on the wire while the next view's panels are made.
        for panels, failure in map_ordered(panel_pool(self.panel_workers), view_panels, jobs, ahead=max(1, len(jobs))):
            if failure is not None:
                failed_views.append(failure)
            for item, data, mime, hints in panels:
                items.append(item)
                futures.append(client.submit(VLMRequest(images=[data], mime=mime, prompt=prompt, schema=schema,
                                                        task="query", choices={"material": vocabulary}, hints=hints),
                                             parses))
        if not items:
            raise ItemError("no segmented parts to query" + (f" ({failed_views[0]['reason']})" if failed_views else ""))
        results = [f.result() for f in futures]
        answers = [self._answer(item, result, vocabulary) for item, result in zip(items, results)]
        check_calls(results)
        return {"answers": answers, "failed_views": failed_views, "mock": client.backend.name == "mock",
                "calls": {"made": sum(not r.cached for r in results), "cached": sum(r.cached for r in results),
                          "attempts": sum(r.attempts for r in results)},
                "usage": {k: sum(r.usage.get(k, 0) for r in results) for k in ("prompt_tokens", "completion_tokens")}}

    def _answer(self, item: dict[str, Any], result: CallResult, vocabulary: list[str]) -> dict[str, Any]:
        base = {**item, "cached": result.cached, "latency_s": round(result.latency_s, 4), "attempts": result.attempts}
        if result.finish_reason:
            base["finish_reason"] = result.finish_reason
        if result.mock:
            base["mock"] = True
        if result.text is None:
            return {**base, "status": ERROR, "error_kind": result.error_kind, "error": result.error}
        checked = validate_part_answer(result.text, vocabulary, self.min_confidence)
        if checked.answer is None:
            kind, error = invalid_kind(result, checked.error)
            return {**base, "status": INVALID, "error_kind": kind, "error": error, "raw": result.text[:500]}
        return {**base, **checked.answer, "status": checked.status}


@dataclass(frozen=True)
class PanelJob:
    """What building one view's panels needs: small and picklable, for a worker process."""

    root: str
    object_id: str
    view: dict[str, Any]
    segment: dict[str, Any]
    panel_size: int
    panel_format: str
    save_panels: bool
    mock: bool
    gt_parts: dict[str, Any] | None = None  # the object's ground-truth parts, for the mock's hints


def view_panels(job: PanelJob) -> tuple[list[tuple[dict[str, Any], bytes, str, dict[str, Any]]], dict | None]:
    """(item, encoded image, MIME type, mock hints) per part of one view, and the view's
    failure (a missing or unreadable file) or None."""
    keep_freed_buffers()  # once per process (physlabel/heap.py)
    ws, object_id, view, seg = Workspace(Path(job.root)), job.object_id, job.view, job.segment
    try:
        bgr = read_bgr(ws.object_file(object_id, view["image"]))
        parts = read_label_png(ws.object_file(object_id, seg["parts"]), stored_dtype=True)
        check_same_size(f"view {view['name']}", bgr, parts, "its part map")
        fg = segment_foreground(ws, object_id, seg)  # None: the parts' pixels
    except (ItemError, OSError) as exc:
        return [], {"view": view["name"], "reason": str(exc)}
    hints_for = _mock_hints(ws, object_id, view, bgr, parts, job.gt_parts) if job.mock else (lambda pid: {})
    composer = PanelComposer(bgr, parts, foreground=fg, panel=job.panel_size)
    out = []
    for pid in composer.part_ids():
        data, mime = composer.encoded(pid, job.panel_format)
        if job.save_panels:
            ext = "png" if job.panel_format == "png" else "jpg"
            atomic_write_bytes(ws.object_dir(object_id) / "query" / f"{view['name']}_p{pid}.{ext}", data)
        # the digest made here, in the panel worker; base64 where the request is sent (vlm/base.py)
        out.append(({"view": view["name"], "part": pid}, EncodedImage.of(data), mime, hints_for(pid)))
    return out, None


def _mock_hints(ws: Workspace, object_id: str, view: dict, bgr: np.ndarray, parts: np.ndarray,
                gt_parts: dict[str, Any] | None):
    """part id -> what only the mock backend may know (ground truth, a stable key, the mean
    colour); a real model gets the image and the prompt alone."""
    truth, gt_map = gt_truth_of_parts(ws, object_id, view, parts)

    def hints(pid: int) -> dict[str, Any]:
        b, g, r = cv2.mean(bgr, mask=(parts == pid).astype(np.uint8))[:3]
        out: dict[str, Any] = {"key": f"{object_id}/{view['name']}/{pid}", "mean_rgb": [round(c, 1) for c in (r, g, b)]}
        if pid in truth:
            out["truth"] = truth[pid]
            gt_part = _gt_part_for(gt_parts, truth[pid], gt_map, parts, pid)
            if gt_part:
                out["truth_shore"], out["truth_scale"] = gt_part.get("shore"), gt_part.get("shore_scale")
        return out
    return hints


def invalid_kind(result: CallResult, error: str) -> tuple[str, str]:
    """(error kind, reason) of an unusable answer: cut off by the token budget, or wrong."""
    if result.truncated:
        return "truncated", f"answer cut off by the token budget (finish_reason length): {error}"
    return "invalid_answer", error


def check_calls(results: list[CallResult]) -> None:
    """An object whose model calls failed is a failed object, never a finished one with
    `error` answers: transient (server down, slow, overloaded) when any failure was, so the
    next run asks again; the answers that came back are in the cache and are not re-asked.
    A call the setup failed (key refused, no such model) stops the stage instead."""
    failed = [r for r in results if r.text is None]
    if not failed:
        return
    for result in failed:
        stop_on_setup_failure(result.error_kind, result.error)
    kinds = collections.Counter(r.error_kind for r in failed)
    first = next(r for r in failed if r.error_kind == kinds.most_common(1)[0][0])
    others = "".join(f"; {n}x {k}" for k, n in kinds.most_common()[1:])
    text = f"{len(failed)} of {len(results)} model calls failed ({kinds[first.error_kind]}x {first.error_kind}: {first.error}{others})"
    raise (TransientError if any(k in TRANSIENT_KINDS for k in kinds) else ItemError)(text)


def _gt_part_for(gt_parts: dict, material: str, gt_map: np.ndarray, parts: np.ndarray, pid: int) -> dict | None:
    """The ground-truth part covering most of predicted part `pid` (for the mock's Shore hint)."""
    ids, counts = np.unique(gt_map[parts == pid], return_counts=True)
    for gid in ids[np.argsort(-counts)]:
        entry = gt_parts.get(str(int(gid)))
        if entry and entry.get("material") == material:
            return entry
    return None


def query_report(ws: Workspace) -> dict[str, Any]:
    """Totals over the workspace's query records: calls, failures by kind, latency, tokens."""
    made = cached = failed_views = 0
    statuses: dict[str, int] = {}
    kinds: dict[str, int] = {}
    latencies: list[float] = []
    tokens = {"prompt_tokens": 0, "completion_tokens": 0}
    for _, rec in ws.iter_records("query"):
        made += rec.get("calls", {}).get("made", 0)
        cached += rec.get("calls", {}).get("cached", 0)
        failed_views += len(rec.get("failed_views", []))
        for k in tokens:
            tokens[k] += rec.get("usage", {}).get(k, 0)
        for a in rec.get("answers", []):
            statuses[a["status"]] = statuses.get(a["status"], 0) + 1
            if a.get("error_kind"):
                kinds[a["error_kind"]] = kinds.get(a["error_kind"], 0) + 1
            if not a.get("cached"):
                latencies.append(a.get("latency_s", 0.0))
    pct = {}
    if latencies:
        q = statistics.quantiles(latencies, n=100, method="inclusive") if len(latencies) > 1 else latencies * 99
        pct = {"p50": q[49], "p90": q[89], "p99": q[98], "max": max(latencies)}
    return {"calls_made": made, "calls_cached": cached, "answers": statuses, "failed_views": failed_views,
            "failures_by_kind": kinds,
            "latency_s": pct, "tokens": tokens}
