"""Worker processes that build query panels, so one process can keep a fast server busy.

Reading a view, composing and encoding its panels is CPU work the GIL serialises; with
`--panel-workers N` it runs in N processes while the calling process keeps the requests in
flight (docs/scale.md). One pool per process, made on first use and reused by every
object thread; the stage runner closes it when the stage ends.
"""
from __future__ import annotations

import atexit
import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor

from physlabel.stages.process_threads import exit_with_parent

_POOLS: dict[int, ProcessPoolExecutor] = {}
_LOCK = threading.Lock()


def panel_pool(workers: int) -> ProcessPoolExecutor | None:
    """The process pool of `workers` panel builders, or None (build in the caller) for 0."""
    if workers <= 0:
        return None
    with _LOCK:
        pool = _POOLS.get(workers)
        if pool is None:
            # spawn, not fork: the caller already runs threads (HTTP pool, object threads)
            pool = _POOLS[workers] = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                         initializer=_start_worker, initargs=(os.getpid(),))
        return pool


# Panel building is throughput work; the requests' process is latency work: a thread whose
# answer has arrived must get a core at once, or every slot stays busy longer than the
# server takes. At the lowest priority the workers still get every core nobody else wants
# (benchmarks/bench_query.py: 16 in flight, 0.90 -> 0.92 of the ideal on 2 cores).
WORKER_NICE = 19


def _start_worker(parent: int) -> None:
    """In each worker: the lowest CPU priority, one OpenCV thread (the processes are the
    parallelism; OpenCV's own pool in every worker only added contention), and exit with
    the parent."""
    import cv2

    os.nice(WORKER_NICE)
    cv2.setNumThreads(1)
    exit_with_parent(parent)


def close_panel_pools() -> None:
    with _LOCK:
        pools = list(_POOLS.values())
        _POOLS.clear()
    for pool in pools:
        pool.shutdown(wait=True, cancel_futures=True)


atexit.register(close_panel_pools)
