"""Worker processes that each keep several items in flight on threads.

A stage that waits on a server (query, refine) runs its objects on threads, so that its
requests stay in flight between objects. Past one process (its GIL, about one core of
HTTP and bookkeeping), `--workers N` starts N processes; each runs the stage's
`object_threads` objects at once, so the server sees N times one process's requests in
flight. (A plain process pool runs one object per process: at most one object's parts in
flight each.) Items go out from one queue, so a slow object holds one thread, not a
share of the items.
"""
from __future__ import annotations

import multiprocessing
import os
import pickle
import queue
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable

from physlabel.stages.report import Outcome

_OK, _RAISED, _CANCELLED = "ok", "raised", "cancelled"
_POLL_S = 1.0  # how often the driver looks for a worker that died while it waits


def exit_with_parent(parent: int) -> None:
    """In a worker: exit when the process that started it is gone (killed, say), instead of
    waiting forever on a queue nobody writes to."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def map_on_process_threads(items: list[Any], work: Callable[[Any], Outcome], *, processes: int, threads: int,
                           tally: Callable[[Outcome], None]) -> None:
    """work(item) over items on `processes` spawned processes of `threads` threads each;
    `tally` gets every outcome here, as it comes. An exception from work (a stop: misuse,
    a full disk) lets the running items finish, starts no more, and is raised here; a
    worker that dies (killed, out of memory) raises BrokenProcessPool. Finished items keep
    their records either way, so a rerun goes on from there."""
    ctx = multiprocessing.get_context("spawn")  # the caller may run threads already
    tasks, results, stop = ctx.Queue(), ctx.Queue(), ctx.Event()
    procs: list = []
    pending, error, clean = len(items), None, False
    try:
        for i in range(processes):
            # not daemonic, so a stage may start processes of its own (query's panel workers);
            # the finally below and exit_with_parent end them
            proc = ctx.Process(target=_serve, args=(work, threads, tasks, results, stop, os.getpid()),
                               name=f"physlabel-worker-{i}")
            proc.start()  # pickles the work: a stage that does not pickle stops here
            procs.append(proc)
        for item in items:
            tasks.put((item,))
        for _ in range(processes * threads):
            tasks.put(None)  # one per thread: no more items
        while pending:
            try:
                kind, value = results.get(timeout=_POLL_S)
            except queue.Empty:
                if any(p.exitcode not in (None, 0) for p in procs):
                    raise BrokenProcessPool("a worker process ended abruptly (killed, or out of memory); "
                                            "finished objects are kept: rerun to go on") from None
                continue
            pending -= 1
            if kind == _OK:
                tally(value)
            elif kind == _RAISED and error is None:
                error = value
                stop.set()  # the items not started come back cancelled
        clean = True
    finally:
        stop.set()
        for proc in procs:
            if clean:
                proc.join()
            else:  # interrupted, or a worker died: the others stop now
                proc.terminate()
                proc.join()
        tasks.cancel_join_thread()  # items never taken must not hold this process's exit
        for q in (tasks, results):
            q.close()
    if error is not None:
        raise error


def _serve(work: Callable[[Any], Outcome], threads: int, tasks, results, stop, parent: int) -> None:
    exit_with_parent(parent)

    def loop() -> None:
        while (task := tasks.get()) is not None:
            if stop.is_set():
                results.put((_CANCELLED, None))
                continue
            try:
                results.put((_OK, work(task[0])))
            except BaseException as exc:  # noqa: BLE001 - the driver decides; it must hear of every item
                results.put((_RAISED, _picklable(exc)))

    pool = [threading.Thread(target=loop, name=f"item-{i}") for i in range(threads)]
    try:
        for thread in pool:
            thread.start()
        for thread in pool:
            thread.join()
    finally:
        # what the work started in this process (query's panel workers) ends with it: a
        # multiprocessing child joins its own children before it exits
        close = getattr(work, "close", None)
        if close is not None:
            close()


def _picklable(exc: BaseException) -> BaseException:
    """The exception itself where it survives the trip to the driver, else its type and
    message (a queue that cannot pickle an item drops it, and the driver would wait)."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(exc).__name__}: {exc}")
