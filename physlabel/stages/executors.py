"""Where the items of a stage run: this machine (in order, in processes or in threads) or
a Ray cluster. Both take `work(item) -> Outcome` and return the same StageReport, so the
stages never know which one ran them."""
from __future__ import annotations

import collections
import os
import time
from concurrent.futures import Executor as FutureExecutor, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Protocol, TypeVar

from tqdm import tqdm

from physlabel.stages.process_threads import map_on_process_threads
from physlabel.stages.report import Outcome, StageReport, make_tally

Work = Callable[[Any], Outcome]
T = TypeVar("T")
R = TypeVar("R")


class Executor(Protocol):
    workers: int

    def map(self, name: str, items: list[Any], work: Work, *, threads: int = 1,
            progress: bool = True) -> StageReport: ...


@dataclass(frozen=True)
class LocalExecutor:
    """Sequential, `workers` processes (CPU-bound stages), `threads` threads (stages that
    wait on a server), or both: `workers` processes of `threads` threads each
    (stages/process_threads.py)."""

    workers: int = 1

    def map(self, name: str, items: list[Any], work: Work, *, threads: int = 1, progress: bool = True) -> StageReport:
        report = StageReport(stage=name)
        start = time.perf_counter()
        bar = tqdm(total=len(items), desc=name, unit="obj", disable=not progress, dynamic_ncols=True)
        tally = make_tally(report, bar)
        try:
            if (self.workers <= 1 and threads <= 1) or len(items) <= 1:
                for item in items:
                    tally(work(item))
            elif self.workers > 1 and threads > 1:
                map_on_process_threads(items, work, processes=self.workers, threads=threads, tally=tally)
            else:
                pool_type = ProcessPoolExecutor if self.workers > 1 else ThreadPoolExecutor
                with pool_type(max_workers=max(self.workers, threads)) as pool:
                    futures = [pool.submit(work, item) for item in items]
                    try:
                        for future in as_completed(futures):
                            tally(future.result())
                    except BaseException:  # a stop (misuse, full disk): do not start the rest
                        for future in futures:
                            future.cancel()
                        raise
        finally:
            bar.close()
            report.seconds = time.perf_counter() - start
        return report


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def make_executor(executor: str = "local", *, workers: int = 1, ray_address: str | None = None,
                  cpus_per_worker: float = 1.0, gpus_per_worker: float = 0.0) -> Executor:
    if executor == "ray":
        from physlabel.stages.ray_executor import RayExecutor  # Ray is optional: imported only here

        return RayExecutor(workers=workers, address=ray_address, cpus_per_worker=cpus_per_worker,
                           gpus_per_worker=gpus_per_worker)
    return LocalExecutor(workers=workers)


def map_ordered(pool: FutureExecutor | None, fn: Callable[[T], R], items: Iterable[T], *, ahead: int) -> Iterator[R]:
    """fn over items on `pool`, results in input order, at most `ahead` items submitted and
    not yet consumed (memory stays bounded by them); in this thread when pool is None."""
    if pool is None:
        yield from map(fn, items)
        return
    window: collections.deque = collections.deque()
    try:
        for item in items:
            window.append(pool.submit(fn, item))
            if len(window) >= ahead:
                yield window.popleft().result()
        while window:
            yield window.popleft().result()
    finally:  # a consumer that stops early (an error downstream) leaves nothing queued
        for future in window:
            future.cancel()
