"""Time `physlabel synth` on one core and report seconds per object / per view and peak RSS.

    .venv/bin/python benchmarks/bench_synth.py                 # defaults: 24 x 8 views x 256 px
    .venv/bin/python benchmarks/bench_synth.py --objects 96 --size 512 --background clutter

A script that prints figures, not a test. Each configuration runs in a fresh subprocess so
peak RSS is that run's alone (and shows that memory does not grow with --objects).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import os
import subprocess
import sys
import tempfile

_CHILD = r"""
import json, os, resource, sys, time
from physlabel.synth import synthesize
args = json.loads(sys.argv[1])
t0 = time.perf_counter()
synthesize(args.pop("out"), progress=False, **args)
dt = time.perf_counter() - t0
print(json.dumps({"seconds": dt, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run(objects: int, views: int, size: int, background: str, seed: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as tmp:
        args = {"out": os.path.join(tmp, "corpus"), "objects": objects, "views": views, "size": size,
                "background": background, "seed": seed}
        cmd = [sys.executable, "-c", _CHILD, json.dumps(args)]
        if hasattr(os, "sched_setaffinity"):  # pin to one core: the figure is per core
            cmd = ["taskset", "-c", "0", *cmd] if _has_taskset() else cmd
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        return json.loads(res.stdout.strip().splitlines()[-1])


def _has_taskset() -> bool:
    from shutil import which
    return which("taskset") is not None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, nargs="*", default=[24, 96])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--background", default="plain")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json-out", default=None, help="also write the figures as JSON (benchmarks/run_all.py)")
    a = ap.parse_args()
    figures = []
    print(f"views={a.views} size={a.size}px background={a.background} seed={a.seed} (one core)")
    print(f"{'objects':>8} {'total s':>8} {'s/object':>9} {'ms/view':>8} {'peak RSS MB':>12}")
    for n in a.objects:
        r = run(n, a.views, a.size, a.background, a.seed)
        print(f"{n:>8} {r['seconds']:>8.2f} {r['seconds'] / n:>9.3f} {1000 * r['seconds'] / (n * a.views):>8.1f} "
              f"{r['peak_rss_mb']:>12.0f}")
        figures.append({"objects": n, "views": a.views, **r})
    if a.json_out:
        Path(a.json_out).write_text(json.dumps(figures))


if __name__ == "__main__":
    main()
