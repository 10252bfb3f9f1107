"""Rasterize + write throughput for 512x512 views, and peak memory vs views.

    python benchmarks/bench_rasterize.py [--views 200 400 800] [--threads N]

Builds a workspace of synthetic 512x512 objects (4 views, 5 parts each, ground-truth
labels, JPEG views as ABO's renders) in a temporary folder, then times `rasterize` alone
in a fresh process per size, with one thread and with --threads (default: the command's,
the CPUs available), and reports views/s and peak RSS. Each process rasterizes twice:
views/s is the second pass (what a long run keeps up), "first pass" includes the start
(imports, thread pool, Parquet's codecs). Peak memory should not grow with the number of
views.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

SIZE = 512


def build_source(src: Path, objects: int) -> None:
    rng = np.random.default_rng(0)
    parts_json = {"parts": {str(i): {"material": m, "shore_scale": "D", "shore": 50.0}
                            for i, m in enumerate(["wood", "steel", "plastic", "glass", "paper"], 1)}}
    for o in range(objects):
        root = src / f"obj{o:05d}"
        (root / "gt" / "parts").mkdir(parents=True, exist_ok=True)
        (root / "masks").mkdir(parents=True, exist_ok=True)
        for v in range(4):
            parts = np.zeros((SIZE, SIZE), np.uint8)
            for i in range(1, 6):
                y0, x0 = rng.integers(0, SIZE - 200, 2)
                parts[y0:y0 + 200, x0:x0 + 200] = i
            # A product-render-like JPEG (ABO renders are 512x512 JPEGs): shaded parts on white.
            shade = np.linspace(0.7, 1.0, SIZE)[None, :, None]
            colours = rng.integers(40, 220, (6, 3))
            colours[0] = 245
            rgb = (colours[parts] * shade + rng.normal(0, 4, (SIZE, SIZE, 3))).clip(0, 255).astype(np.uint8)
            cv2.imwrite(str(root / f"{v:03d}.jpg"), rgb, [cv2.IMWRITE_JPEG_QUALITY, 90])
            cv2.imwrite(str(root / "masks" / f"{v:03d}.png"), np.where(parts > 0, 255, 0).astype(np.uint8))
            cv2.imwrite(str(root / "gt" / "parts" / f"{v:03d}.png"), parts)
        (root / "gt" / "parts.json").write_text(json.dumps(parts_json))


def child(ws: str, threads: int) -> None:
    """Two passes in one process: the first pays the start (imports, the thread pool,
    Parquet's codecs), the second is the rate a long run keeps up."""
    import time

    os.environ["OMP_NUM_THREADS"] = "1"
    from physlabel.stages.rasterize import RasterizeConfig, default_threads, rasterize
    from physlabel.workspace import Workspace

    threads = threads or default_threads()
    seconds = []
    for _ in range(2):
        t0 = time.perf_counter()
        report = rasterize(Workspace.open(ws), RasterizeConfig(labels="gt", shard_size=500), force=True,
                           progress=False, threads=threads)
        seconds.append(time.perf_counter() - t0)
    views = sum(1 for _ in Path(ws, "objects").glob("*/views/*.gt_parts.png"))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"views": views, "threads": threads, "seconds": seconds[1], "views_per_s": views / seconds[1],
                      "first_pass_views_per_s": views / seconds[0], "peak_rss_mb": peak_mb,
                      "done": report.counts["done"]}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, nargs="+", default=[200, 400, 800])
    ap.add_argument("--threads", type=int, default=0, help="rasterize --threads (0: its default)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--json-out", default=None, help="also write the figures as JSON (benchmarks/run_all.py)")
    args = ap.parse_args()
    if args.child:
        return child(args.child, args.threads)
    from physlabel.ingest import ingest

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.views:
            src, ws = Path(tmp, f"src{n}"), Path(tmp, f"ws{n}")
            build_source(src, n // 4)
            ingest(src, ws, progress=False)
            for threads in (1, args.threads):
                out = subprocess.run([sys.executable, __file__, "--child", str(ws), "--threads", str(threads)],
                                     capture_output=True, text=True, check=True)
                results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"{'views':>6} {'threads':>7} {'seconds':>8} {'views/s':>8} {'first pass':>10} {'peak RSS MB':>12}")
    for r in results:
        print(f"{r['views']:>6} {r['threads']:>7} {r['seconds']:>8.2f} {r['views_per_s']:>8.1f} "
              f"{r['first_pass_views_per_s']:>10.1f} {r['peak_rss_mb']:>12.1f}")
    threaded = [r for r in results if r["threads"] == results[1]["threads"]]
    for r in threaded[1:]:
        print(f"peak memory ratio {r['views']}/{threaded[0]['views']} views: "
              f"{r['peak_rss_mb'] / threaded[0]['peak_rss_mb']:.3f}")
    worst = min(r["views_per_s"] for r in threaded)
    print(f"target: >= 300 views/s with {threaded[0]['threads']} threads -> {'met' if worst >= 300 else 'NOT met'} "
          f"(worst {worst:.0f})")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(results))


if __name__ == "__main__":
    main()
