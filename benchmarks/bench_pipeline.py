"""One throughput figure for the whole labelling run, to size a cluster from.

    python benchmarks/bench_pipeline.py [--objects 24] [--views 4] [--size 512]
                                        [--delay 0.1] [--concurrency 64] [--workers N]

Runs the commands a user runs, each as its own process, on a `physlabel synth` corpus:
ingest -> segment (classical, --workers processes) -> query over HTTP (panels in worker
processes) -> refine over HTTP (--workers processes, the requests in flight shared out
among them) -> rasterize, against the loopback mock server (physlabel.vlm.fake_server, its own
process, answering every request after --delay s, as a GPU server under load would).
Prints seconds, share of the time and objects/hour per stage, objects/hour for the whole
run, and the query stage's parts/s: what docs/scale.md turns into client machines per
GPU server.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=24)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--delay", type=float, default=0.1, help="the server's answer time, seconds")
    ap.add_argument("--concurrency", type=int, default=64, help="requests in flight (query and refine)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="segment and refine worker processes")
    ap.add_argument("--json-out", default=None, help="also write the figures as JSON (benchmarks/run_all.py)")
    args = ap.parse_args()

    cli = [sys.executable, "-m", "physlabel.cli.main"]
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        src, ws = str(Path(tmp, "src")), str(Path(tmp, "ws"))
        subprocess.run(cli + ["synth", src, "--objects", str(args.objects), "--views", str(args.views),
                              "--size", str(args.size), "--seed", "5", "-q"], check=True, capture_output=True)
        server = subprocess.Popen([sys.executable, "-m", "physlabel.vlm.fake_server", "--delay", str(args.delay),
                                   "--model", "bench"], stdout=subprocess.PIPE, text=True)
        try:
            url = server.stdout.readline().strip()
            http = ["--backend", "http", "--url", url, "--model", "bench", "--dialect", "vllm"]
            # refine's correspondence is CPU work: one process per worker, the requests in
            # flight shared out among them (query builds its panels in worker processes)
            per_worker = str(max(1, args.concurrency // args.workers))
            stages = {"ingest": ["ingest", src, ws, "-q"],
                      "segment": ["segment", ws, "--workers", str(args.workers), "-q"],
                      "query": ["query", ws, *http, "--concurrency", str(args.concurrency), "-q"],
                      "refine": ["refine", ws, *http, "--workers", str(args.workers), "--concurrency", per_worker, "-q"],
                      "rasterize": ["rasterize", ws, "-q"]}
            seconds = {}
            for name, command in stages.items():
                t0 = time.perf_counter()
                proc = subprocess.run(cli + command, capture_output=True, text=True)
                seconds[name] = time.perf_counter() - t0
                if proc.returncode != 0:
                    raise SystemExit(f"{name} failed (exit {proc.returncode}): {proc.stderr.strip()[-500:]}")
        finally:
            server.kill()
            server.wait()
        query = json.loads(Path(ws, "reports", "query.json").read_text()) if Path(ws, "reports", "query.json").is_file() \
            else {}
        parts = sum(query.get("answers", {}).values())
    total = sum(seconds.values())
    print(f"{args.objects} objects x {args.views} views at {args.size} px, server answering in {args.delay:g} s, "
          f"{args.concurrency} in flight, {os.cpu_count()} cores")
    print(f"{'stage':>10} {'seconds':>8} {'share':>6} {'objects/h':>10}")
    for name, s in seconds.items():
        print(f"{name:>10} {s:>8.1f} {s / total:>6.1%} {args.objects * 3600 / s:>10.0f}")
    print(f"{'all':>10} {total:>8.1f} {1:>6.0%} {args.objects * 3600 / total:>10.0f}")
    print(f"query: {parts} parts in {seconds['query']:.1f} s = {parts / seconds['query']:.0f} parts/s "
          f"({parts / args.objects:.1f} parts per object)")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps({
            "objects": args.objects, "views": args.views, "size": args.size, "delay": args.delay,
            "concurrency": args.concurrency, "cpus": os.cpu_count(), "seconds": seconds,
            "objects_per_hour": args.objects * 3600 / total, "query_parts": parts,
            "query_parts_per_s": parts / seconds["query"]}))


if __name__ == "__main__":
    main()
