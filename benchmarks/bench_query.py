"""Query-stage client efficiency and per-part overhead.

    python benchmarks/bench_query.py [--objects 40] [--views 4] [--size 512]

1. Against the loopback mock server (physlabel.vlm.fake_server) answering every request
   after 100 ms, with --concurrency 16: the ideal is 16 / 0.1 s = 160 parts/s; prints the
   throughput reached and its ratio to the ideal (target >= 0.90).
2. With the mock backend (no latency): seconds per part for composing the three panels,
   encoding, validation, caching and records (target <= 5 ms per part).
Each run uses a fresh workspace and cache, so every call is made.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def build(src: Path, objects: int, views: int, size: int) -> None:
    rng = np.random.default_rng(0)
    parts_json = {"parts": {"1": {"material": "wood", "shore_scale": "D", "shore": 60.0},
                            "2": {"material": "rubber", "shore_scale": "A", "shore": 50.0}}}
    for o in range(objects):
        root = src / f"obj{o:04d}"
        (root / "gt" / "parts").mkdir(parents=True)
        for v in range(views):
            parts = np.zeros((size, size), np.uint8)
            a, b = size // 6, size - size // 6
            parts[a:b, a:b] = 1
            parts[a:b, size // 2 + int(rng.integers(-size // 10, size // 10)):b] = 2
            rgb = (rng.integers(60, 200, (3, 3))[parts] + rng.normal(0, 6, (size, size, 3))).clip(0, 255).astype(np.uint8)
            rgb[parts == 0] = 240
            bgra = np.dstack([rgb[:, :, ::-1], np.where(parts > 0, 255, 0).astype(np.uint8)])
            cv2.imwrite(str(root / f"{v:03d}.png"), bgra)
            cv2.imwrite(str(root / "gt" / "parts" / f"{v:03d}.png"), parts)
        (root / "gt" / "parts.json").write_text(json.dumps(parts_json))


def fresh_workspace(template: Path, dest: Path):
    import factories
    from physlabel.workspace import Workspace

    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(template, dest)
    ws = Workspace.open(dest)
    for o in ws.object_ids():
        factories.segment_record(ws, o)
    return ws


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=40)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--concurrency", type=int, default=16)
    ap.add_argument("--delay", type=float, default=0.1)
    args = ap.parse_args()

    from physlabel.ingest import ingest
    from physlabel.query.stage import QueryStage
    from physlabel.stages.runner import run_stage

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build(tmp / "src", args.objects, args.views, args.size)
        ingest(tmp / "src", tmp / "template", progress=False)
        parts = args.objects * args.views * 2

        ws = fresh_workspace(tmp / "template", tmp / "ws_http")
        # The server runs in its own process, as a real one would, so its CPU is not ours.
        server = subprocess.Popen([sys.executable, "-m", "physlabel.vlm.fake_server", "--delay", str(args.delay)],
                                  stdout=subprocess.PIPE, text=True)
        try:
            url = server.stdout.readline().strip()
            stage = QueryStage(backend="http", backend_options={"url": url, "model": "bench",
                                                                  "concurrency": args.concurrency})
            t0 = time.perf_counter()
            report = run_stage(ws, stage, progress=False)
            seconds = time.perf_counter() - t0
        finally:
            server.kill()
        made = ws.read_report("query")["calls_made"]
        ideal = args.concurrency / args.delay
        rate = made / seconds
        print(f"http: {made} calls for {parts} parts in {seconds:.2f} s = {rate:.1f} parts/s; "
              f"ideal {ideal:.0f}/s; efficiency {rate / ideal:.3f} (target >= 0.90); done={report.counts['done']}")

        ws = fresh_workspace(tmp / "template", tmp / "ws_mock")
        t0 = time.perf_counter()
        run_stage(ws, QueryStage(backend="mock"), progress=False)
        per_part = (time.perf_counter() - t0) / parts
        print(f"mock: {per_part * 1000:.2f} ms per part of panels, encoding, validation, cache and records "
              f"at {args.size}x{args.size} (target <= 5 ms)")


if __name__ == "__main__":
    main()
