"""Query-stage client: our CPU per part, and how close the HTTP client comes to the ideal.

    python benchmarks/bench_query.py [--objects 96] [--views 4] [--size 512] [--in-flight 16 64 256]

Corpus: `physlabel synth` views (--size px), stored as JPEG like ABO's renders and photos
(`--view-format png` keeps synth's PNGs), with the ground-truth part maps as the
segmentation. Every run uses a fresh workspace and cache, and every panel differs, so
each part is one call (the figures say so: calls = parts).

1. CPU per part: the stage in this process (no panel workers) against a backend that
   answers at once (a mock, FixedAnswer): reading the views, composing and encoding the
   three panels, validation, the cache and the records, as process CPU seconds per part
   (one OpenCV thread, as in the panel workers). The median of three passes after a
   first one (which also pays the start, reported apart), each on a fresh workspace and
   cache.
2. Concurrency: against the loopback mock server (physlabel.vlm.fake_server, its own
   process, answering every request after --delay s) with N requests in flight. Offered
   = N / delay parts/s (the ideal); achieved = calls / seconds, over two spans: the whole
   stage (its start and wrap-up included: listing objects, the server check, the first
   panels, the summary, the workers' exit, about 0.2 s per run) and the server's busy span
   (first request in to last answer out, from its /_stats), the rate a long run keeps up;
   efficiency = achieved / offered. The client uses `--panel-workers` as the command's
   default does (the CPUs available), started before the clock (a long run starts them once). CPU use during
   the run of the client (its process and the panel workers, without their start) and of
   the server is reported, so the point where this machine's cores saturate shows, and
   the most requests the server held at once (every request in flight, when it equals N).
3. The HTTP client alone: the same server and in-flight levels, --http-requests distinct
   ready-made images (random bytes of a panel's size with their digest made beforehand,
   as the panel workers hand them over; base64 in the client) sent through the cached
   client without a cache: client and server CPU per request and the efficiency when nothing but requests is
   made. Set beside 2., it shows whether the requests or the panels limit a run.
4. CPU per part with every core busy: 1. in as many processes at once as there are CPUs,
   each on its own copy. The ratio to 1. is how far this machine's cores scale, which
   bounds 2. once the panels fill every core (run right after 1.).
5. The handover from a panel worker: --handover-views messages of three ready-made panels
   (random bytes of a panel's size, as physlabel.vlm.base.EncodedImage) put by a child
   process on the kind of queue ProcessPoolExecutor returns results on, and read here: CPU
   per part of the sender and of the receiver, and the bytes a part takes across.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def build(src: Path, objects: int, views: int, size: int, view_format: str = "jpeg") -> None:
    """The synthetic corpus (`physlabel synth`): product-render-like views, re-saved as
    JPEG (quality 95) for view_format jpeg, as ABO's renders and photos come."""
    import cv2

    from physlabel.synth import synthesize

    synthesize(src, objects=objects, views=views, size=size, seed=1, progress=False)
    if view_format == "jpeg":
        for png in src.glob("*/[0-9]*.png"):  # the views, not gt/ or masks/
            cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 95])
            png.unlink()


def fresh_workspace(template: Path, dest: Path):
    import factories
    from physlabel.workspace import Workspace

    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(template, dest)
    ws = Workspace.open(dest)
    for o in ws.object_ids():
        factories.segment_record(ws, o)
    return ws


def parts_in(ws) -> int:
    return sum(len(r["answers"]) for _, r in ws.iter_records("query"))


def cpu_per_part(template: Path, dest: Path, warm_passes: int = 3) -> dict:
    """A first pass, then `warm_passes` more, each over a fresh copy of the workspace, in
    this process: the first also pays the start (imports, OpenCV's first calls, the
    cache's connection); the median of the others is the rate a long run keeps up (this
    project's shared machines move by a third within minutes: the spread is reported)."""
    from physlabel.stages.runner import run_stage
    from physlabel.vlm.client import VLMClient

    import cv2

    cv2.setNumThreads(1)  # as in the panel workers: our work, not OpenCV's thread pool
    passes = []
    for _ in range(1 + warm_passes):
        ws = fresh_workspace(template, dest)
        stage = _real_path_stage()(backend="mock", panel_workers=0)
        stage._client = VLMClient(FixedAnswer(), None, prompt_version=stage.prompt_version)
        use0, cpu0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.process_time(), time.perf_counter()
        run_stage(ws, stage, progress=False)
        use1 = resource.getrusage(resource.RUSAGE_SELF)
        passes.append((time.process_time() - cpu0, time.perf_counter() - t0, use1.ru_stime - use0.ru_stime,
                       use1.ru_minflt - use0.ru_minflt))
    n = parts_in(ws)
    warm = sorted(passes[1:])
    cpu, wall, kernel, faults = warm[len(warm) // 2]
    return {"parts": n, "cpu_ms_per_part": 1000 * cpu / n, "wall_ms_per_part": 1000 * wall / n,
            # of which the kernel's (file and page work): physlabel/heap.py
            "kernel_ms_per_part": 1000 * kernel / n, "page_faults_per_part": faults / n,
            "warm_cpu_ms_per_part": [1000 * p[0] / n for p in passes[1:]],
            "first_pass_cpu_ms_per_part": 1000 * passes[0][0] / n}


def cpu_per_part_all_cores(template: Path, tmp: Path, processes: int) -> dict:
    """cpu_per_part in `processes` processes at once, each on its own copy: what a part
    costs when every core is busy, as in the concurrency runs (the cores share caches and
    memory bandwidth, and on a VM maybe more). Their ratio to the one-process figure is
    how far this machine's cores scale."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(cpu_per_part, [template] * processes,
                                [tmp / f"ws-core{i}" for i in range(processes)], [1] * processes))
    each = [r["cpu_ms_per_part"] for r in results]
    return {"processes": processes, "cpu_ms_per_part": each, "mean_cpu_ms_per_part": sum(each) / len(each)}


def _process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _handover_sender(queue, views: int, image_bytes: int) -> None:
    """In a child process: put `views` results of three panels, then its CPU seconds."""
    from physlabel.vlm.base import EncodedImage

    view = [({"view": "000", "part": p}, EncodedImage.of(os.urandom(image_bytes)), "image/jpeg", {})
            for p in range(1, 4)]
    cpu0 = time.process_time()
    for _ in range(views):
        queue.put((view, None))
    queue.put(None)
    queue.put(time.process_time() - cpu0)


def handover(views: int, image_bytes: int = 60_000) -> dict:
    """CPU per part of handing panels from a panel worker to the requests' process."""
    import pickle

    if views < 2:
        raise SystemExit("--handover-views must be 0 (skip) or at least 2 (the first view is not counted)")

    from physlabel.vlm.base import EncodedImage

    ctx = multiprocessing.get_context("spawn")
    queue = ctx.SimpleQueue()
    child = ctx.Process(target=_handover_sender, args=(queue, views, image_bytes))
    child.start()
    queue.get()  # the first view waits for the child's start (imports): not counted
    cpu0 = time.process_time()
    while queue.get() is not None:
        pass
    received = time.process_time() - cpu0
    sent = queue.get()
    child.join()
    parts = 3 * (views - 1)
    per_part = len(pickle.dumps(EncodedImage.of(bytes(image_bytes))))
    return {"parts": parts, "sender_cpu_ms": 1000 * sent / (3 * views), "receiver_cpu_ms": 1000 * received / parts,
            "bytes_per_part": per_part}


def _warm_worker(_: int) -> None:
    """In a panel worker: import the stage, and stay busy a moment so each worker gets one."""
    import physlabel.query.stage  # noqa: F401

    time.sleep(0.5)


@contextlib.contextmanager
def mock_server(delay: float):
    """(process, URL) of the loopback mock server answering `delay` s after each request
    arrives; in its own process, as a real server would be, so its CPU is counted apart."""
    server = subprocess.Popen([sys.executable, "-m", "physlabel.vlm.fake_server", "--delay", str(delay),
                               "--model", "bench"], stdout=subprocess.PIPE, text=True)
    try:
        yield server, server.stdout.readline().strip()
    finally:
        server.kill()
        server.wait()


def concurrency_run(template: Path, dest: Path, in_flight: int, delay: float) -> dict:
    from physlabel.query.panel_pool import panel_pool
    from physlabel.stages.executors import usable_cpus
    from physlabel.stages.runner import run_stage
    from physlabel.vlm.transport import Transport

    ws = fresh_workspace(template, dest)
    workers = usable_cpus()
    pool = panel_pool(workers)  # started and imported before the clock: a long run pays this once
    list(pool.map(_warm_worker, range(workers)))
    with mock_server(delay) as (server, url):
        stage = _real_path_stage()(backend="http", panel_workers=workers,
                                   backend_options={"url": url, "model": "bench", "concurrency": in_flight})
        server_cpu0 = _process_cpu_s(server.pid)
        # the workers' start (imports) is not the run's: their CPU so far is left out
        workers_cpu0 = sum(_process_cpu_s(p.pid) for p in multiprocessing.active_children())
        self0, kids0 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        report = run_stage(ws, stage, progress=False)  # the panel workers exit at its end
        seconds = time.perf_counter() - t0
        self1, kids1 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        server_cpu = _process_cpu_s(server.pid) - server_cpu0
        stats = json.loads(Transport(connect_timeout=5, read_timeout=5).request("GET", url + "/_stats", headers={}).data)
        server_span = stats["span_s"]  # the server's busy span: first request to last answer
    client_cpu = sum(getattr(b, k) - getattr(a, k) for a, b in ((self0, self1), (kids0, kids1))
                     for k in ("ru_utime", "ru_stime")) - workers_cpu0
    made, parts = ws.read_report("query")["calls_made"], parts_in(ws)
    offered = in_flight / delay
    return {"in_flight": in_flight, "parts": parts, "calls": made, "seconds": seconds,
            "offered_parts_per_s": offered, "achieved_parts_per_s": made / seconds,
            "efficiency": made / seconds / offered, "server_span_s": server_span,
            "steady_parts_per_s": made / server_span, "steady_efficiency": made / server_span / offered,
            "client_cores": client_cpu / seconds, "server_most_in_flight": stats["most_in_flight"],
            "server_cores": server_cpu / seconds, "done": report.counts["done"]}


def http_only_run(in_flight: int, delay: float, requests: int, image_bytes: int = 60_000) -> dict:
    """Requests alone: distinct ready-made images through VLMClient + HttpBackend (no cache)."""
    import numpy as np

    from physlabel.vlm.base import EncodedImage, VLMRequest
    from physlabel.vlm.client import VLMClient
    from physlabel.vlm.http import HttpBackend
    from physlabel.vlm.prompts import render
    from physlabel.vlm.schema import part_schema

    vocabulary = ["plastic", "metal", "wood"]
    prompt = render("query_v1", vocabulary="\n".join(f"- {m}" for m in vocabulary))
    rng = np.random.default_rng(0)
    images = [EncodedImage.of(rng.bytes(image_bytes)) for _ in range(requests)]
    with mock_server(delay) as (server, url):
        client = VLMClient(HttpBackend(url=url, model="bench", concurrency=in_flight), None, prompt_version="query_v1")
        schema = part_schema(vocabulary)
        server_cpu0, cpu0, t0 = _process_cpu_s(server.pid), time.process_time(), time.perf_counter()
        futures = [client.submit(VLMRequest(images=[image], prompt=prompt, schema=schema, task="query"))
                   for image in images]
        failed = sum(f.result().text is None for f in futures)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        server_cpu = _process_cpu_s(server.pid) - server_cpu0
    return {"in_flight": in_flight, "requests": requests, "failed": failed, "seconds": seconds,
            "efficiency": requests / seconds / (in_flight / delay), "client_cpu_ms": 1000 * cpu / requests,
            "server_cpu_ms": 1000 * server_cpu / requests}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=96)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--in-flight", type=int, nargs="+", default=[16, 64, 256])
    ap.add_argument("--delay", type=float, default=0.1, help="the server's answer time, seconds")
    ap.add_argument("--view-format", choices=["jpeg", "png"], default="jpeg",
                    help="how the views are stored: jpeg (as ABO renders and photos) or png (synth's own)")
    ap.add_argument("--http-requests", type=int, default=2000,
                    help="requests per in-flight level of the HTTP-client-alone run (0: skip it)")
    ap.add_argument("--handover-views", type=int, default=1000,
                    help="views of three panels in the panel-worker handover measurement (0: skip it)")
    ap.add_argument("--json-out", default=None, help="also write the figures as JSON (benchmarks/run_all.py)")
    args = ap.parse_args()

    from physlabel.ingest import ingest
    from physlabel.stages.executors import usable_cpus

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build(tmp / "src", args.objects, args.views, args.size, args.view_format)
        ingest(tmp / "src", tmp / "template", progress=False)
        cpu = cpu_per_part(tmp / "template", tmp / "ws")
        print(f"our CPU per part: {cpu['cpu_ms_per_part']:.2f} ms ({cpu['wall_ms_per_part']:.2f} ms wall) over "
              f"{cpu['parts']} parts: views, panels, encoding, validation, cache, records at "
              f"{args.size}x{args.size}, {args.view_format} views (target <= 2 ms): the median of "
              f"{len(cpu['warm_cpu_ms_per_part'])} passes ({', '.join(f'{v:.2f}' for v in cpu['warm_cpu_ms_per_part'])}"
              f" ms) after a first one, the start included ({cpu['first_pass_cpu_ms_per_part']:.2f} ms); "
              f"in the kernel {cpu['kernel_ms_per_part']:.2f} ms, {cpu['page_faults_per_part']:.1f} page faults a part")
        all_cores = cpu_per_part_all_cores(tmp / "template", tmp, usable_cpus())
        all_cores["ratio_to_one_process"] = all_cores["mean_cpu_ms_per_part"] / cpu["cpu_ms_per_part"]
        print(f"our CPU per part with all {all_cores['processes']} cores busy (as many processes at once): "
              f"{', '.join(f'{v:.2f}' for v in all_cores['cpu_ms_per_part'])} ms, "
              f"{all_cores['ratio_to_one_process']:.2f}x the one-process figure")
        runs = [concurrency_run(tmp / "template", tmp / "ws", n, args.delay) for n in args.in_flight]
    print(f"{'in flight':>9} {'offered/s':>10} {'achieved/s':>11} {'efficiency':>10} {'steady/s':>9} {'steady eff':>10} "
          f"{'client cores':>12} {'server cores':>12} {'most held':>9} {'calls':>6} {'parts':>6}")
    for r in runs:
        print(f"{r['in_flight']:>9} {r['offered_parts_per_s']:>10.0f} {r['achieved_parts_per_s']:>11.1f} "
              f"{r['efficiency']:>10.3f} {r['steady_parts_per_s']:>9.1f} {r['steady_efficiency']:>10.3f} "
              f"{r['client_cores']:>12.2f} {r['server_cores']:>12.2f} {r['server_most_in_flight']:>9} {r['calls']:>6} {r['parts']:>6}")
    print("(achieved/efficiency: over the whole stage; steady: over the server's busy span, first request to last answer;"
          " most held: the most requests the server held at once)")
    best = max(runs, key=lambda r: r["achieved_parts_per_s"])
    print(f"saturation: at most {best['achieved_parts_per_s']:.0f} parts/s here ({best['in_flight']} in flight; "
          f"client {best['client_cores']:.2f} + server {best['server_cores']:.2f} of {os.cpu_count()} cores)")
    http_only = [http_only_run(n, args.delay, args.http_requests) for n in args.in_flight] if args.http_requests else []
    for r in http_only:
        print(f"HTTP client alone, {r['in_flight']:>3} in flight: efficiency {r['efficiency']:.3f}, client "
              f"{r['client_cpu_ms']:.2f} ms and server {r['server_cpu_ms']:.2f} ms CPU per request "
              f"({r['requests']} requests, {r['failed']} failed)")
    handed = handover(args.handover_views) if args.handover_views else None
    if handed:
        print(f"handover from a panel worker ({handed['bytes_per_part'] / 1000:.0f} kB a part): "
              f"{handed['sender_cpu_ms']:.3f} ms in the worker + {handed['receiver_cpu_ms']:.3f} ms in the requests' "
              f"process per part ({handed['parts']} parts)")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps({"cpu": cpu, "all_cores": all_cores, "runs": runs, "cpus": os.cpu_count(),
                                                   "view_format": args.view_format, "http_only": http_only,
                                                   "handover": handed}))


def _real_path_stage():
    from physlabel.query.stage import QueryStage

    class RealPath(QueryStage):
        """The path a real model's queries take: no ground-truth hints (only the mock reads them)."""
        is_mock = False

    return RealPath


class FixedAnswer:
    """A mock backend for this benchmark: answers at once, so only our own work is timed."""

    name, model, concurrency = "fixed-answer-mock", "none", 1

    def params(self):
        return {}

    def complete(self, request):
        from physlabel.vlm.base import Completion

        return Completion(text=json.dumps({"material": "wood", "shore_scale": "D", "shore_min": 40,
                                           "shore_max": 60, "confidence": 0.9}), mock=True)


if __name__ == "__main__":
    main()
