"""The Ray executor: per-object stage work on an actor pool, locally or on a cluster.

`RayExecutor` is the local executor's counterpart (stages/executors.py) with Ray underneath. It starts `workers` actors. Each actor
holds one copy of the work object, so one copy of the stage and of its model, which the
stage loads the first time it is used in that process. Each actor gets object ids one at a
time (`threads` at a time when set) and calls the same work (`runner.ObjectWork`) that a
local worker calls. So the actors decide skip / stale / run and write records and failures
straight into the workspace, which has to sit on a filesystem every node sees at the same
path. The driver hands out ids, counts the returned statuses and shows progress. It never
writes a record, except when an object keeps killing its worker (below).

Resumability: a record is the last thing written for an object, so a killed actor loses only
the objects it had in flight. The driver sees `RayActorError` (`ActorDiedError`) for each of
them, starts a replacement actor and gives the object out again, up to
`max_actor_restarts` times. After that the object is recorded as failed
(`failures/<stage>/<id>.json`) with the reason, and the run goes on. A rerun of the whole
command skips everything that finished, exactly as with the local executor.

Ray is optional (`pip install 'physlabel[ray]'`). It is imported only here, inside
`drive_ray`.
"""
from __future__ import annotations

import collections
import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Any, Callable

from tqdm import tqdm

from physlabel.errors import UserError
from physlabel.stages.report import FAILED, UNEXPECTED, Outcome, StageReport, make_tally
from physlabel.workspace import Workspace

log = logging.getLogger(__name__)

INSTALL_HINT = "the Ray executor needs Ray: pip install 'physlabel[ray]' (or: pip install 'ray[default]')"
STARTUP_TIMEOUT_S = 600.0  # no actor placed for this long (cluster without the asked resources): give up


def import_ray():
    """Import Ray or fail with a single-line UserError that gives the install command."""
    try:
        import ray
    except ImportError:
        raise UserError(INSTALL_HINT) from None
    return ray


class _StageActor:
    """One Ray worker process. It keeps one work object (stage plus model) for its whole life."""

    def __init__(self, work: Callable[[Any], Outcome]):
        self.work = work

    def ready(self) -> int:
        import os

        return os.getpid()

    def run(self, item: Any) -> Outcome:
        return self.work(item)


def _absolute_workspace(work: Any) -> Any:
    """Actors on other nodes do not share the driver's cwd, so a relative workspace root
    is made absolute. The shared filesystem must be mounted at the same path everywhere."""
    ws = getattr(work, "ws", None)
    if dataclasses.is_dataclass(work) and isinstance(ws, Workspace) and not ws.root.is_absolute():
        return dataclasses.replace(work, ws=Workspace(ws.root.resolve()))
    return work


def _connect(ray, address: str | None) -> bool:
    """ray.init unless already initialised. Returns True when this call started Ray (and so
    must shut it down)."""
    if ray.is_initialized():
        return False
    try:
        ray.init(address=address, log_to_driver=True)
    except ConnectionError as exc:
        raise UserError(f"cannot connect to the Ray cluster at {address!r}: {str(exc).splitlines()[0]}") from None
    return True


def _fits_somewhere(ray, cpus: float, gpus: float) -> bool:
    for node in ray.nodes():
        res = node.get("Resources", {}) if node.get("Alive") else {}
        if res.get("CPU", 0.0) >= cpus and res.get("GPU", 0.0) >= gpus:
            return True
    return False


def _death_reason(attempts: int) -> str:
    return (f"the Ray worker died {attempts} times while processing this object "
            "(crash, out-of-memory kill or lost node; see the Ray logs)")


def drive_ray(name: str, items: list[Any], work: Callable[[Any], Outcome], *,
              workers: int = 1, cpus_per_worker: float = 1, gpus_per_worker: float = 0,
              address: str | None = None, progress: bool = True, max_actor_restarts: int = 2,
              threads: int = 1, startup_timeout: float = STARTUP_TIMEOUT_S) -> StageReport:
    """Run `work(item) -> Outcome` over items on a pool of `workers` Ray actors.

    Returns the same StageReport, with the same counts, as the local executor. `address`: a Ray
    cluster address ("auto", "HEAD:6379", "ray://..."). None starts a local cluster, unless
    Ray is already initialised in this process, in which case that cluster is used.
    `threads`: objects in flight in each actor at once (for stages that wait on a server).
    A Ray cluster started here is shut down at the end.
    """
    if workers < 1 or threads < 1:
        raise UserError("--workers and threads per worker must be at least 1")
    if cpus_per_worker <= 0 or gpus_per_worker < 0:
        raise UserError("--cpus-per-worker must be > 0 and --gpus-per-worker >= 0")
    ray = import_ray()
    from ray.exceptions import RayActorError

    report = StageReport(stage=name)
    start = time.perf_counter()
    if not items:
        return report
    started_here = _connect(ray, address)
    bar = tqdm(total=len(items), desc=name, unit="obj", disable=not progress, dynamic_ncols=True)
    actors: dict[int, Any] = {}        # actor number -> handle (live or still starting)
    starting: dict[Any, int] = {}      # ready() ref -> actor number
    running: dict[Any, tuple[int, Any]] = {}  # run() ref -> (actor number, item)
    free: list[int] = []               # one entry per free slot of a ready actor
    dead: set[int] = set()
    deaths: collections.Counter = collections.Counter()  # item -> times its actor died under it
    queue = collections.deque(items)
    next_id = 0

    tally = make_tally(report, bar)

    def spawn() -> None:
        nonlocal next_id
        handle = actor_class.remote(work_ref)
        actors[next_id] = handle
        starting[handle.ready.remote()] = next_id
        next_id += 1

    def bury(number: int) -> None:
        """Forget a dead actor; its other in-flight items report their own errors. The main
        loop starts a replacement while objects are left."""
        if number in dead:
            return
        dead.add(number)
        free[:] = [n for n in free if n != number]
        try:
            ray.kill(actors.pop(number), no_restart=True)
        except Exception:  # already gone
            pass

    def give_up(item: Any, reason: str) -> None:
        ws = getattr(work, "ws", None)
        if isinstance(ws, Workspace):  # a finished record from an earlier run stays
            ws.record_failure(name, item, reason, kind=UNEXPECTED)
        tally(Outcome(FAILED, reason, UNEXPECTED))

    try:
        if started_here and not _fits_somewhere(ray, cpus_per_worker, gpus_per_worker):
            raise UserError(f"the local Ray cluster has no node with {cpus_per_worker:g} CPUs and "
                            f"{gpus_per_worker:g} GPUs for one worker (resources: {ray.cluster_resources()})")
        if not started_here and not _fits_somewhere(ray, cpus_per_worker, gpus_per_worker):
            log.warning("%s: no Ray node has %g CPUs / %g GPUs free yet; waiting for the autoscaler "
                        "(up to %.0f s)", name, cpus_per_worker, gpus_per_worker, startup_timeout)
        work_ref = ray.put(_absolute_workspace(work))
        actor_class = ray.remote(_StageActor).options(
            num_cpus=cpus_per_worker, num_gpus=gpus_per_worker, max_restarts=0, max_task_retries=0,
            max_concurrency=threads)
        target = min(workers, -(-len(items) // threads))
        startup_deaths = 0
        last_progress = time.monotonic()
        while queue or running:
            while queue and len(actors) < target:  # the pool, and replacements for dead actors
                spawn()
            while free and queue:
                number, item = free.pop(), queue.popleft()
                running[actors[number].run.remote(item)] = (number, item)
            pending = list(running) + list(starting)
            ready, _ = ray.wait(pending, num_returns=1, timeout=10.0)
            if not ready:
                if not running and time.monotonic() - last_progress > startup_timeout:
                    raise UserError(f"{name}: no Ray worker could start within {startup_timeout:.0f} s; the "
                                    f"cluster lacks {cpus_per_worker:g} CPUs / {gpus_per_worker:g} GPUs per worker "
                                    f"(resources: {ray.cluster_resources()})")
                continue
            last_progress = time.monotonic()
            ref = ready[0]
            if ref in starting:
                number = starting.pop(ref)
                try:
                    ray.get(ref)
                except RayActorError as exc:
                    if exc.actor_init_failed:
                        raise UserError(f"{name}: the Ray worker could not load the stage: "
                                        f"{_first_line(exc)}") from None
                    startup_deaths += 1
                    if startup_deaths > 3 * target:
                        raise UserError(f"{name}: Ray workers keep dying while starting ({startup_deaths} so far): "
                                        f"{_first_line(exc)}") from None
                    bury(number)  # died while starting (lost node): it is replaced
                    continue
                free.extend([number] * threads)
                continue
            number, item = running.pop(ref)
            try:
                outcome = ray.get(ref)
            except UserError as exc:  # misuse raised inside a worker (Ray's error is also a UserError)
                raise UserError(_first_line(exc)) from None
            except RayActorError as exc:
                if getattr(exc, "actor_init_failed", False):
                    raise UserError(f"{name}: the Ray worker could not load the stage: {_first_line(exc)}") from None
                deaths[item] += 1
                log.warning("%s: Ray worker died while processing %s (%d of %d tries)", name, item,
                            deaths[item], max_actor_restarts + 1)
                if deaths[item] > max_actor_restarts:
                    give_up(item, _death_reason(deaths[item]))
                else:
                    queue.append(item)
                bury(number)
                continue
            tally(outcome)
            if number not in dead:
                free.append(number)
        if starting:
            log.info("%s: %d of %d Ray workers never started (cluster resources)", name, len(starting), len(actors))
    finally:
        bar.close()
        for handle in actors.values():
            try:
                ray.kill(handle, no_restart=True)
            except Exception:
                pass
        if started_here:
            ray.shutdown()
        report.seconds = time.perf_counter() - start
    return report


@dataclass(frozen=True)
class RayExecutor:
    """--executor ray: `workers` actors, each holding the stage (and its model) once."""

    workers: int = 1
    address: str | None = None
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0

    def map(self, name: str, items: list[Any], work: Callable[[Any], Outcome], *, threads: int = 1,
            progress: bool = True) -> StageReport:
        return drive_ray(name, items, work, workers=self.workers, cpus_per_worker=self.cpus_per_worker,
                         gpus_per_worker=self.gpus_per_worker, address=self.address, progress=progress)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    # Ray's message ends with the original exception ("ModuleNotFoundError: ..."): show that.
    return (lines[-1] if lines else type(exc).__name__)[:300]
