"""How to write id maps as PNG: size, encode and decode time of the candidate settings.

    python benchmarks/bench_label_png.py [--objects 12] [--views 4] [--size 512] [--background photo]

Id maps (part maps, foreground masks, the shards' index maps) are written once and read by
query, refine, rasterize and every training epoch. The maps here are `physlabel synth`'s
ground-truth part maps and, separately, what `physlabel segment` (the classical segmenter)
makes of the same views: its part maps and foreground masks. Each setting must decode to
the same array. Times are process CPU per map, the best of several passes over all maps,
one OpenCV thread; ratios are against the setting `write_label_png` uses.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from physlabel.imageio import _LABEL_PNG, read_label_png

OURS = "ours: unfiltered, deflate level 3"
SETTINGS = {  # name -> cv2.imencode params
    OURS: _LABEL_PNG,
    "unfiltered, deflate level 1": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER,
                                    cv2.IMWRITE_PNG_FILTER_NONE, cv2.IMWRITE_PNG_STRATEGY,
                                    cv2.IMWRITE_PNG_STRATEGY_DEFAULT],
    "unfiltered, run-length level 1": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER,
                                       cv2.IMWRITE_PNG_FILTER_NONE, cv2.IMWRITE_PNG_STRATEGY,
                                       cv2.IMWRITE_PNG_STRATEGY_RLE],
    "OpenCV's default (adaptive filters)": [],
}


def best_ms(fn, items, passes: int) -> float:
    best = float("inf")
    for _ in range(passes):
        t0 = time.process_time()
        for item in items:
            fn(item)
        best = min(best, (time.process_time() - t0) / len(items))
    return 1000 * best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=12)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--background", default="plain")
    ap.add_argument("--passes", type=int, default=7)
    args = ap.parse_args()

    from physlabel.synth import synthesize

    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        src, ws = Path(tmp) / "src", Path(tmp) / "ws"
        synthesize(src, objects=args.objects, views=args.views, size=args.size, seed=0,
                   background=args.background, progress=False)
        gt = [read_label_png(p, stored_dtype=True) for p in sorted(src.glob("*/gt/parts/*.png"))]
        cli = [sys.executable, "-m", "physlabel.cli.main"]
        subprocess.run(cli + ["ingest", str(src), str(ws)], check=True, capture_output=True)
        subprocess.run(cli + ["segment", str(ws), "--workers", "2"], check=True, capture_output=True)
        segmented = [read_label_png(p, stored_dtype=True) for p in sorted(ws.glob("objects/*/segment/*.png"))]
    for title, maps in ((f"{len(gt)} ground-truth part maps and their silhouettes", gt + [np.where(p > 0, 255, 0).astype(np.uint8) for p in gt]),
                        (f"{len(segmented)} maps from segment (part maps and foreground masks)", segmented)):
        print(f"{title}, {args.size}x{args.size}")
        table(maps, args.passes)


def table(maps: list[np.ndarray], passes: int) -> None:
    rows = {}
    for name, params in SETTINGS.items():
        data = [cv2.imencode(".png", m, params)[1].tobytes() for m in maps]
        if not all(np.array_equal(cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_UNCHANGED), m)
                   for d, m in zip(data, maps)):
            raise SystemExit(f"{name}: does not decode to the map it encoded")
        rows[name] = (np.mean([len(d) for d in data]),
                      best_ms(lambda m: cv2.imencode(".png", m, params), maps, passes),
                      best_ms(lambda d: cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_UNCHANGED), data, passes))
    ours = rows[OURS]
    print(f"  {'setting':38s} {'bytes':>7} {'encode ms':>9} {'decode ms':>9} {'decode / ours':>13}")
    for name, (size, enc, dec) in rows.items():
        print(f"  {name:38s} {size:7.0f} {enc:9.3f} {dec:9.3f} {dec / ours[2]:13.2f}")


if __name__ == "__main__":
    main()
