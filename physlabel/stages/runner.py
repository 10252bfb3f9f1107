"""The stage contract and the one way an item is run.

A stage is a small picklable object with a `name`, the `upstream` stage whose record it
consumes, a `config()` dict (everything that can change its result, and nothing that
cannot: no workers, time-outs or progress) and `process(ws, object_id) -> record` — a
per-object function that writes its own files (atomically) and returns the record. It
may define `preflight()` (checked once in the driver before any object, e.g. that a
server answers), `summary(ws)` (workspace-wide figures for the report) and `close()`
(called in the driver when the stage ends, e.g. to stop worker processes it started).

A stage may also define `prune(ws, object_id, produced)`, called once its new record is
written, to remove files that only the record it replaced named (segment writes a redo's
maps beside the ones in force, so a killed redo leaves the old record and its files intact).

`run_item` runs one item of any stage (ingest, the per-object stages, rasterize): it
calls the work, classifies a failure (bad input, outside service, bug), records it and
writes the record. `ObjectWork` decides per object: finished with these settings on these
inputs (skip), blocked upstream (wait), or to (re)do. The driver never builds a model;
each executor's workers build their own on first use.
"""
from __future__ import annotations

import logging
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Protocol

from physlabel import __version__
from physlabel.errors import ItemError, UserError, storage_error
from physlabel.fsutil import clean_stale_temps
from physlabel.identity import fingerprint
from physlabel.stages.executors import make_executor
from physlabel.stages.report import (DONE, FAILED, ITEM, PARTIAL, SKIPPED, TRANSIENT, WAITING, Outcome, StageReport,
                                     describe_exception, failure_kind)
from physlabel.workspace import Workspace

log = logging.getLogger(__name__)

__all__ = ["DONE", "FAILED", "PARTIAL", "SKIPPED", "WAITING", "Outcome", "Stage", "StageReport", "ObjectWork",
           "config_fingerprint", "describe_exception", "run_item", "run_stage"]


class Stage(Protocol):
    name: str
    upstream: str

    def config(self) -> dict[str, Any]: ...

    def process(self, ws: Workspace, object_id: str) -> dict[str, Any]: ...


def after_cleaning(ws: Workspace, object_id: str, produce: Callable[[], Any]) -> Callable[[], Any]:
    """`produce`, run once the temporary files a killed try left in the object's folder
    are gone (the workspace lock skips objects/, so a run cleans only what it redoes)."""
    def redo() -> Any:
        clean_stale_temps(ws.object_dir(object_id))
        return produce()
    return redo


def run_item(ws: Workspace, stage: str, object_id: str, produce: Callable[[], Any],
             record: Callable[[Any], dict[str, Any]] | None = None) -> tuple[Outcome, Any]:
    """Run `produce()` for one item. A failure is recorded (with its kind) and returned; a
    misuse (UserError) or a workspace that cannot take writes stops the whole run. With
    `record`, the record it builds from the result is written last, replacing the previous
    one only now that it is complete (so a failed redo keeps the finished result). A record
    may carry `incomplete` (why): it is kept and counted, and the next run redoes it."""
    try:
        value = produce()
    except UserError:
        raise
    except Exception as exc:  # one bad item never stops the run; a full disk does
        if (fatal := storage_error(exc)) is not None:
            raise fatal from None
        reason, kind = describe_exception(exc), failure_kind(exc)
        if kind != ITEM:
            log.debug("%s failed on %s:\n%s", stage, object_id, traceback.format_exc())
        ws.record_failure(stage, object_id, reason, kind=kind)
        return Outcome(FAILED, reason, kind), None
    if record is None:
        ws.clear_failure(stage, object_id)
        return Outcome(DONE), value
    rec = record(value)
    try:
        ws.write_record(stage, object_id, rec)
        if rec.get("incomplete"):
            ws.record_failure(stage, object_id, rec["incomplete"], kind=TRANSIENT)
    except OSError as exc:
        raise (storage_error(exc) or exc) from None
    if rec.get("incomplete"):
        return Outcome(PARTIAL, rec["incomplete"], TRANSIENT), value
    return Outcome(DONE), value


def config_fingerprint(ws: Workspace, config: dict[str, Any]) -> str:
    """The stage's settings plus the workspace's material table (names, values, vocabulary)."""
    return fingerprint({"config": config, "materials": ws.materials_fingerprint})


@dataclass(frozen=True)
class ObjectWork:
    """Picklable per-object job: skip what is finished with these settings on these inputs,
    wait for a blocked upstream, otherwise (re)do it."""

    ws: Workspace
    stage: Any
    force: bool
    config: dict[str, Any]
    config_fp: str

    @classmethod
    def for_stage(cls, ws: Workspace, stage: Stage, force: bool = False) -> "ObjectWork":
        config = stage.config()
        return cls(ws, stage, force, config, config_fingerprint(ws, config))

    def __call__(self, object_id: str) -> Outcome:
        ws, stage = self.ws, self.stage
        upstream_fp = ws.record_fingerprint(stage.upstream, object_id)
        try:
            if upstream_fp is None or ws.stale_link(stage.upstream, object_id) is not None:
                return Outcome(WAITING)
        except ItemError as exc:  # an upstream record that cannot be read: this object fails, others go on
            ws.record_failure(stage.name, object_id, str(exc), kind=ITEM)
            return Outcome(FAILED, str(exc), ITEM)
        try:
            current = ws.read_record(stage.name, object_id)
        except ItemError:  # its own record unreadable: redone, and replaced once done
            current = None
        if (current is not None and not self.force and current.get("upstream") == upstream_fp
                and current.get("config_fingerprint") == self.config_fp and not current.get("incomplete")):
            ws.clear_failure(stage.name, object_id)  # current now: an earlier failure (its upstream unreadable) is over
            return Outcome(SKIPPED)
        produce = after_cleaning(ws, object_id, lambda: stage.process(ws, object_id))
        outcome, produced = run_item(ws, stage.name, object_id, produce, self._record(upstream_fp))
        prune = getattr(stage, "prune", None)  # files only the replaced record named
        if produced is not None and prune is not None:
            prune(ws, object_id, produced)
        return outcome

    def close(self) -> None:
        """In each worker process, after its last object: what the stage started there ends
        (physlabel/stages/process_threads.py; the driver closes its own copy in run_stage)."""
        if hasattr(self.stage, "close"):
            self.stage.close()

    def _record(self, upstream_fp: str) -> Callable[[dict[str, Any]], dict[str, Any]]:
        return lambda produced: {"stage": self.stage.name, "version": __version__, "upstream": upstream_fp,
                                 "config": self.config, "config_fingerprint": self.config_fp, **produced}


def run_stage(ws: Workspace, stage: Stage, *, object_ids: Iterable[str] | None = None,
              force: bool = False, workers: int = 1, progress: bool = True, executor: str = "local",
              ray_address: str | None = None, cpus_per_worker: float = 1.0, gpus_per_worker: float = 0.0) -> StageReport:
    """Run one per-object stage over the workspace (all ingested objects by default), locally
    (sequentially, `workers` processes, or threads for server-bound stages) or on Ray."""
    with ws.lock():
        ids = list(object_ids) if object_ids is not None else ws.object_ids()
        if hasattr(stage, "preflight"):
            stage.preflight()  # e.g. the server answers and serves the model: one line if not
        work = ObjectWork.for_stage(ws, stage, force)
        runner = make_executor(executor, workers=workers, ray_address=ray_address, cpus_per_worker=cpus_per_worker,
                               gpus_per_worker=gpus_per_worker)
        try:
            report = runner.map(stage.name, ids, work, threads=getattr(stage, "object_threads", 1), progress=progress)
        finally:
            if hasattr(stage, "close"):
                stage.close()  # e.g. the query stage's panel worker processes
        # A stage may add workspace-wide figures (e.g. the query stage: calls, latency, tokens).
        extra = stage.summary(ws) if hasattr(stage, "summary") else {}
        ws.write_report(stage.name, {**report.as_dict(), **extra, "config": work.config,
                                     "config_fingerprint": work.config_fp, "version": __version__,
                                     "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    return report
