"""The stage contract and the runner that every per-object stage shares.

A stage is a small picklable object with a `name`, the `upstream` stage whose record it
consumes, a `config()` dict, and `process(ws, object_id) -> record` — a pure per-object
function that writes its own files (atomically) and returns the record. The runner does
the rest: skipping finished objects, redoing stale ones (the upstream record changed),
recording failures with their reason, progress, parallel workers and the stage report.
The same `process` runs under other executors (a process pool here, Ray later).
"""
from __future__ import annotations

import collections
import logging
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Protocol

from tqdm import tqdm

from physlabel import __version__
from physlabel.errors import ItemError, UserError, storage_error
from physlabel.workspace import Workspace

log = logging.getLogger(__name__)

DONE, SKIPPED, FAILED, WAITING = "done", "skipped", "failed", "waiting"


class Stage(Protocol):
    name: str
    upstream: str

    def config(self) -> dict[str, Any]: ...

    def process(self, ws: Workspace, object_id: str) -> dict[str, Any]: ...


@dataclass
class StageReport:
    stage: str
    counts: collections.Counter = field(default_factory=collections.Counter)
    reasons: collections.Counter = field(default_factory=collections.Counter)
    seconds: float = 0.0

    def summary(self) -> str:
        c = self.counts
        text = (f"{self.stage}: {c[DONE]} done, {c[SKIPPED]} already finished, {c[FAILED]} failed"
                + (f", {c[WAITING]} waiting for upstream" if c[WAITING] else "")
                + f" ({self.seconds:.1f} s)")
        if self.reasons:
            top = "; ".join(f"{n}x {r}" for r, n in self.reasons.most_common(3))
            text += f"\n  failures: {top}"
        return text

    def as_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "counts": dict(self.counts), "seconds": round(self.seconds, 3),
                "failure_reasons": dict(self.reasons.most_common(20))}


def describe_exception(exc: BaseException) -> str:
    """One-line reason for a record; unexpected errors keep their type for bug reports."""
    if isinstance(exc, ItemError):
        return str(exc)
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    return f"unexpected {type(exc).__name__}: {exc}".splitlines()[0][:300]


def make_tally(report: StageReport, bar: tqdm) -> Callable[[str, str | None], None]:
    """Count one item's outcome into the report and the progress bar (shared by executors)."""
    def tally(status: str, reason: str | None) -> None:
        report.counts[status] += 1
        if reason and status == FAILED:
            report.reasons[reason] += 1
        bar.update(1)
        bar.set_postfix(done=report.counts[DONE], failed=report.counts[FAILED], refresh=False)
    return tally


def drive(name: str, items: list[Any], work: Callable[[Any], tuple[str, str | None]], *,
          workers: int = 1, threads: int = 1, progress: bool = True) -> StageReport:
    """Run `work(item) -> (status, reason)` over items: sequentially, in a process pool
    (`workers`, CPU-bound stages) or in a thread pool (`threads`, stages waiting on a server)."""
    report = StageReport(stage=name)
    start = time.perf_counter()
    bar = tqdm(total=len(items), desc=name, unit="obj", disable=not progress, dynamic_ncols=True)
    tally = make_tally(report, bar)
    try:
        if (workers <= 1 and threads <= 1) or len(items) <= 1:
            for item in items:
                tally(*work(item))
        else:
            pool_type = ProcessPoolExecutor if workers > 1 else ThreadPoolExecutor
            with pool_type(max_workers=max(workers, threads)) as pool:
                futures = [pool.submit(work, item) for item in items]
                for future in as_completed(futures):
                    tally(*future.result())
    finally:
        bar.close()
        report.seconds = time.perf_counter() - start
    return report


@dataclass(frozen=True)
class _ObjectWork:
    """Picklable per-object job: decides skip / stale / run, and records the outcome."""

    ws: Workspace
    stage: Any
    force: bool

    def __call__(self, object_id: str) -> tuple[str, str | None]:
        ws, stage = self.ws, self.stage
        upstream_fp = ws.record_fingerprint(stage.upstream, object_id)
        if upstream_fp is None:
            return WAITING, None
        current = ws.read_record(stage.name, object_id)
        if current is not None and not self.force and current.get("upstream") == upstream_fp:
            return SKIPPED, None
        try:
            record = stage.process(ws, object_id)
        except UserError:
            raise  # misuse (e.g. a model folder that does not exist) stops the run with its message
        except Exception as exc:  # one bad object never stops the run; a full disk does
            if (fatal := storage_error(exc)) is not None:
                raise fatal from None
            reason = describe_exception(exc)
            if not isinstance(exc, ItemError):
                log.debug("%s failed on %s:\n%s", stage.name, object_id, traceback.format_exc())
            ws.remove_record(stage.name, object_id)
            ws.record_failure(stage.name, object_id, reason)
            return FAILED, reason
        record = {"stage": stage.name, "version": __version__, "upstream": upstream_fp,
                  "config": stage.config(), **record}
        try:
            ws.write_record(stage.name, object_id, record)
        except OSError as exc:
            raise (storage_error(exc) or exc) from None
        return DONE, None


def run_stage(ws: Workspace, stage: Stage, *, object_ids: Iterable[str] | None = None,
              force: bool = False, workers: int = 1, progress: bool = True, executor: str = "local",
              ray_address: str | None = None, cpus_per_worker: float = 1.0, gpus_per_worker: float = 0.0) -> StageReport:
    """Run one per-object stage over the workspace (all ingested objects by default), locally
    (sequentially, `workers` processes, or threads for server-bound stages) or on Ray."""
    ids = list(object_ids) if object_ids is not None else ws.object_ids()
    work = _ObjectWork(ws, stage, force)
    if executor == "ray":
        from physlabel.stages.ray_executor import drive_ray

        report = drive_ray(stage.name, ids, work, workers=workers, cpus_per_worker=cpus_per_worker,
                           gpus_per_worker=gpus_per_worker, address=ray_address, progress=progress)
    else:
        # object_threads may build the backend (a VLM client): only ever on the local path
        threads = getattr(stage, "object_threads", 1) if workers <= 1 else 1
        report = drive(stage.name, ids, work, workers=workers, threads=threads, progress=progress)
    # A stage may add workspace-wide figures (e.g. the query stage: calls, latency, tokens).
    extra = stage.summary(ws) if hasattr(stage, "summary") else {}
    ws.write_report(stage.name, {**report.as_dict(), **extra, "config": stage.config(), "version": __version__,
                                 "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    return report
