"""Every stage's benchmark in one run, as one table of figures, targets and ratios.

    python benchmarks/run_all.py [--quick] [--only synth,query,...]

Each benchmark runs in its own process (so peak memory is its own) with `--json-out`;
this script collects the figures and prints them next to the targets of the issues, so a
regression is visible at a glance. `--quick` uses smaller sizes (a smoke run, minutes).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# name -> (script, full args, quick args)
BENCHMARKS = {
    "synth": ("bench_synth.py", ["--objects", "24", "96"], ["--objects", "6", "24"]),
    "segment": ("bench_segment.py", ["--size", "512", "--views", "16", "--quality", "--seeds", "0", "7", "3"],
                ["--size", "512", "--views", "4"]),
    "query": ("bench_query.py", ["--objects", "48"], ["--objects", "12"]),
    "rasterize": ("bench_rasterize.py", ["--views", "200", "800"], ["--views", "100", "400"]),
    "train": ("bench_train.py", ["--crop", "112", "--depth", "8", "--epochs", "3"], ["--crop", "56", "--epochs", "2"]),
    "predict": ("bench_predict.py", [], ["--images", "4", "--repeats", "1"]),
}


def rows(name: str, f) -> list[tuple[str, str, str, str]]:
    """(figure, value, target, verdict) rows of one benchmark's JSON."""
    def check(ok: bool) -> str:
        return "ok" if ok else "MISSED"
    if name == "synth":
        first, last = f[0], f[-1]
        ms = 1000 * last["seconds"] / (last["objects"] * last["views"])
        return [(f"ms per view ({last['objects']} objects, 1 core)", f"{ms:.1f}", "24x8 @256 px << 60 s",
                 check(first["seconds"] * 24 / first["objects"] < 60)),
                (f"peak RSS ratio {last['objects']}/{first['objects']} objects",
                 f"{last['peak_rss_mb'] / first['peak_rss_mb']:.2f}", "~1 (flat)", check(last["peak_rss_mb"] / first["peak_rss_mb"] < 1.3))]
    if name == "segment":
        out = [("classical s per 512x512 view (1 core)", f"{f['s_per_view']:.3f}", "<= 0.2", check(f["s_per_view"] <= 0.2))]
        for key, q in (f.get("quality") or {}).items():  # "clean seed 0", "photo seed 7", ...
            iou_target = 0.70 if key.startswith("photo") else 0.75
            out.append((f"classical mean best-match IoU, {key}", f"{q['mean_best_iou']:.4f}", f">= {iou_target}",
                        check(q["mean_best_iou"] >= iou_target)))
            out.append((f"predicted parts per gt part, {key}", f"{q['parts_per_gt_part']:.3f}", "<= 1.5",
                        check(q["parts_per_gt_part"] <= 1.5)))
            if key.startswith("photo"):
                out.append((f"foreground IoU (estimated), {key}", f"{q['foreground_iou']:.4f}", ">= 0.90",
                            check(q["foreground_iou"] >= 0.90)))
        return out
    if name == "query":
        return [("HTTP efficiency vs ideal (100 ms server, 16 in flight)", f"{f['efficiency']:.3f}", ">= 0.90", check(f["efficiency"] >= 0.9)),
                ("overhead ms per part", f"{f['overhead_ms_per_part']:.2f}", "<= 5", check(f["overhead_ms_per_part"] <= 5))]
    if name == "rasterize":
        first, last = f[0], f[-1]
        worst = min(r["views_per_s"] for r in f)
        return [("views/s at 512x512 (1 core, worst size)", f"{worst:.1f}", ">= 100", check(worst >= 100)),
                (f"peak RSS ratio {last['views']}/{first['views']} views", f"{last['peak_rss_mb'] / first['peak_rss_mb']:.2f}",
                 "~1 (flat)", check(last["peak_rss_mb"] / first["peak_rss_mb"] < 1.3))]
    if name == "train":
        return [(f"epoch s without / with feature cache (tiny, crop {f['crop']})",
                 f"{f['epoch_s_no_cache']:.2f} / {f['epoch_s_cache']:.2f}", "reported", f"ratio {f['ratio']:.2f}x")]
    if name == "predict":
        out = [("tiny predictor ms per image (CPU)", f"{1000 * f['tiny_s_per_image']:.1f}", "reported", ""),
               ("full-size head s per 518x518 image (CPU)", f"{f['head_518_cpu_s']:.2f}", "reported", "")]
        if f.get("gpu"):
            out.append((f"1B + head s per image ({f['gpu']})", f"{f['gpu_1b_s_per_image']:.3f}", "0.13 (report)",
                        f"ratio {f['gpu_1b_s_per_image'] / 0.13:.2f}x"))
        else:
            out.append(("1B + head s per image (GPU)", "no GPU", "0.13 (report)", "not measured"))
        return out
    raise KeyError(name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    ap.add_argument("--only", default=",".join(BENCHMARKS), help="comma-separated subset")
    args = ap.parse_args()
    table: list[tuple[str, str, str, str, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only.split(","):
            script, full, quick = BENCHMARKS[name]
            out = Path(tmp) / f"{name}.json"
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, str(HERE / script), *(quick if args.quick else full),
                                   "--json-out", str(out)], capture_output=True, text=True)
            seconds = time.perf_counter() - t0
            if proc.returncode != 0 or not out.is_file():
                table.append((name, "benchmark failed", proc.stderr.strip().splitlines()[-1:][0] if proc.stderr.strip() else "", "", "FAILED"))
                continue
            for figure, value, target, verdict in rows(name, json.loads(out.read_text())):
                table.append((name, figure, value, target, verdict))
            print(f"{name}: {seconds:.0f} s", file=sys.stderr)
    widths = [max(len(r[i]) for r in table + [("stage", "figure", "value", "target", "verdict")]) for i in range(5)]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths))
    print(line(("stage", "figure", "value", "target", "verdict")))
    print("  ".join("-" * w for w in widths))
    for r in table:
        print(line(r))


if __name__ == "__main__":
    main()
