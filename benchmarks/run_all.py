"""Every stage's benchmark in one run, as one table of figures, targets and ratios.

    python benchmarks/run_all.py [--quick] [--only synth,query,...] [--update-readme]

Each benchmark runs in its own process (so peak memory is its own) with `--json-out`;
this script collects the figures and prints them next to the targets of the issues, so a
regression is visible at a glance. `--quick` uses smaller sizes (a smoke run, minutes).
`--update-readme` stores the figures of the stages it ran in benchmarks/results.json
(with the machine and the date) and rewrites the README's benchmark table from that
file, so the table is never typed by hand.
"""
from __future__ import annotations

import argparse
import json
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results.json"
README = HERE.parent / "README.md"
TABLE_START, TABLE_END = "<!-- benchmarks:start -->", "<!-- benchmarks:end -->"

# name -> (script, full args, quick args)
BENCHMARKS = {
    "synth": ("bench_synth.py", ["--objects", "24", "96"], ["--objects", "6", "24"]),
    "segment": ("bench_segment.py", ["--size", "512", "--views", "16", "--quality", "--seeds", "0", "7", "3", "13", "21", "29"],
                ["--size", "512", "--views", "4"]),
    # refine: the correspondence was tuned on seeds 0, 7 and 3; 29 and 45 were drawn after
    "refine": ("bench_refine.py", ["--seeds", "0", "7", "3", "29", "45", "--photo-objects", "12"],
               ["--seeds", "0", "--corpora", "clean"]),
    "query": ("bench_query.py", ["--objects", "96"], ["--objects", "24", "--in-flight", "16", "64"]),
    "rasterize": ("bench_rasterize.py", ["--views", "400", "1600"], ["--views", "100", "400"]),
    "pipeline": ("bench_pipeline.py", ["--objects", "48"], ["--objects", "8"]),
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
    if name == "refine":
        out = []
        for key, modes in f.items():  # "clean seed 0": {"correlation 0.0": {...}, "correlation 0.5": {...}}
            clean = key.startswith("clean")
            first = next(iter(modes.values()))
            out.append((f"correspondence pair precision / recall, {key}",
                        f"{first['pair_precision']:.3f} / {first['pair_recall']:.3f}",
                        ">= 0.90 / >= 0.70" if clean else "reported",
                        check(first["pair_precision"] >= 0.9 and first["pair_recall"] >= 0.7) if clean else ""))
            if first.get("material_pair_precision") is not None:
                out.append((f"the same pairs by material (members' ground-truth materials agree), {key}",
                            f"{first['material_pair_precision']:.3f}", "reported", ""))
            for mode, r in modes.items():
                independent = mode.endswith(" 0.0")
                target = clean and independent
                out.append((f"vote-only material accuracy from mock noise 0.3 ({mode}), {key}; raw answers",
                            f"{r['vote']:.3f}; {r['raw']:.3f}", ">= 0.95" if target else "reported",
                            check(r["vote"] >= 0.95) if target else ""))
            out.append((f"with the mock composite, which reads ground truth (an oracle), {key}",
                        f"{first['composite_oracle']:.3f}", "reported", ""))
        return out
    if name == "query":
        runs = {r["in_flight"]: r for r in f["runs"]}
        warm = f["cpu"].get("warm_cpu_ms_per_part", [])
        spread = f" ({min(warm):.2f}-{max(warm):.2f})" if len(warm) > 1 else ""
        out = [(f"our CPU per part ({f['view_format']} views, 1 process; median of {len(warm) or 1} passes after a first)",
                f"{f['cpu']['cpu_ms_per_part']:.2f} ms{spread}", "<= 2 ms", check(f["cpu"]["cpu_ms_per_part"] <= 2))]
        if "kernel_ms_per_part" in f["cpu"]:
            out.append(("of which in the kernel (files, page faults); page faults a part",
                        f"{f['cpu']['kernel_ms_per_part']:.2f} ms; {f['cpu']['page_faults_per_part']:.1f}", "reported", ""))
        if "all_cores" in f:  # how far the cores scale: what bounds the runs with many in flight
            cores = f["all_cores"]
            out.append((f"our CPU per part with all {cores['processes']} cores busy (1 process each)",
                        f"{cores['mean_cpu_ms_per_part']:.2f} ms ({cores['ratio_to_one_process']:.2f}x)", "reported", ""))
        if "first_pass_cpu_ms_per_part" in f["cpu"]:
            out.append(("our CPU per part of a first pass, start included", f"{f['cpu']['first_pass_cpu_ms_per_part']:.2f} ms",
                        "reported", ""))
        for n, r in runs.items():
            target = {16: 0.95, 64: 0.90}.get(n)
            # judged over the server's busy span (what a long run keeps up); the whole stage's
            # figure beside it also pays the run's fixed start and wrap-up
            out.append((f"HTTP efficiency, {n} in flight (100 ms server; {r['offered_parts_per_s']:.0f} parts/s offered): "
                        "server's busy span; whole stage",
                        f"{r['steady_efficiency']:.3f} ({r['steady_parts_per_s']:.0f}/s); {r['efficiency']:.3f}",
                        f">= {target}" if target else "reported", check(r["steady_efficiency"] >= target) if target else ""))
        best = max(runs.values(), key=lambda r: r["achieved_parts_per_s"])
        out.append(("saturation: most parts/s achieved (client + server cores busy)",
                    f"{best['achieved_parts_per_s']:.0f} ({best['client_cores']:.2f} + {best['server_cores']:.2f})",
                    "reported", f"{f['cpus']} cores"))
        handed = f.get("handover")
        if handed:  # what moving a panel from a worker to the requests' process costs
            out.append((f"handover from a panel worker ({handed['bytes_per_part'] / 1000:.0f} kB a part): worker + "
                        "requests' process CPU per part",
                        f"{handed['sender_cpu_ms']:.3f} + {handed['receiver_cpu_ms']:.3f} ms", "reported", ""))
        for r in f.get("http_only", []):  # the requests alone: do they or the panels limit a run?
            out.append((f"HTTP client alone (ready-made images), {r['in_flight']} in flight: efficiency; "
                        "client / server CPU per request",
                        f"{r['efficiency']:.3f}; {r['client_cpu_ms']:.2f} / {r['server_cpu_ms']:.2f} ms", "reported", ""))
        return out
    if name == "rasterize":
        threaded = [r for r in f if r["threads"] > 1] or f
        single = [r for r in f if r["threads"] == 1]
        first, last = threaded[0], threaded[-1]
        worst = min(r["views_per_s"] for r in threaded)
        out = [(f"views/s at 512x512 ({first['threads']} threads, worst size; second pass)", f"{worst:.1f}", ">= 300",
                check(worst >= 300))]
        if "first_pass_views_per_s" in first:
            out.append((f"views/s of a first pass, start included ({first['views']} views, {first['threads']} threads)",
                        f"{first['first_pass_views_per_s']:.1f}", "reported", ""))
        if single and single is not threaded:
            out.append(("views/s at 512x512 (1 thread)", f"{min(r['views_per_s'] for r in single):.1f}", "reported", ""))
        out.append((f"peak RSS ratio {last['views']}/{first['views']} views", f"{last['peak_rss_mb'] / first['peak_rss_mb']:.2f}",
                    "~1 (flat)", check(last["peak_rss_mb"] / first["peak_rss_mb"] < 1.3)))
        return out
    if name == "pipeline":
        total = sum(f["seconds"].values())
        shares = ", ".join(f"{k} {v / total:.0%}" for k, v in f["seconds"].items())
        return [(f"objects/hour, whole run ({f['objects']} objects x {f['views']} views, {f['size']} px, "
                 f"{f['concurrency']} in flight)", f"{f['objects_per_hour']:.0f}", "reported", ""),
                ("share of the time per stage", shares, "reported", ""),
                ("query parts/s within the run", f"{f['query_parts_per_s']:.0f}", "reported", "")]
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


def machine() -> str:
    """This machine in a few words: CPU model, cores, memory (Linux /proc)."""
    cpu = platform.processor() or platform.machine()
    try:
        found = re.search(r"model name\s*:\s*(.+)", Path("/proc/cpuinfo").read_text())
        cpu = found.group(1).strip() if found else cpu
        mem_kb = int(re.search(r"MemTotal:\s*(\d+)", Path("/proc/meminfo").read_text()).group(1))
        memory = f", {mem_kb / 2 ** 20:.0f} GiB"
    except (OSError, AttributeError):
        memory = ""
    from physlabel.stages.executors import usable_cpus

    cores = usable_cpus()
    return f"{cpu}, {cores} cores{memory}, {'an NVIDIA GPU' if shutil.which('nvidia-smi') else 'no GPU'}"


def readme_table(results: dict) -> str:
    """The README's table: every stored stage's rows, each group naming where and when."""
    lines = [TABLE_START, "| stage | figure | value | target | verdict |", "|---|---|---|---|---|"]
    sources = []
    for name in BENCHMARKS:
        entry = results.get(name)
        if entry is None:
            continue
        source = f"{entry['machine']}, {entry['date']}{' (--quick)' if entry.get('quick') else ''}"
        if source not in sources:
            sources.append(source)
        mark = "" if len(sources) == 1 else f" [{sources.index(source) + 1}]"
        for figure, value, target, verdict in rows(name, entry["figures"]):
            lines.append(f"| {name}{mark} | {figure} | {value} | {target} | {verdict} |")
    notes = [f"Measured on {sources[0]}."] if len(sources) == 1 else \
        [f"[{i}] measured on {s}." for i, s in enumerate(sources, 1)]
    return "\n".join(lines + [""] + notes + [TABLE_END])


def update_readme(ran: dict, quick: bool) -> None:
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    stamp = {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "quick": quick}
    results.update({name: {**stamp, "figures": figures} for name, figures in ran.items()})
    RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    text = README.read_text()
    if TABLE_START not in text or TABLE_END not in text:
        raise SystemExit(f"{README} has no {TABLE_START} ... {TABLE_END} block to rewrite")
    head, rest = text.split(TABLE_START, 1)
    README.write_text(head + readme_table(results) + rest.split(TABLE_END, 1)[1])
    print(f"wrote {RESULTS.name} and the README table", file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    ap.add_argument("--only", default=",".join(BENCHMARKS), help="comma-separated subset")
    ap.add_argument("--update-readme", action="store_true",
                    help="store the figures in benchmarks/results.json and rewrite the README's table")
    args = ap.parse_args()
    table: list[tuple[str, str, str, str, str]] = []
    ran: dict[str, object] = {}
    print(f"machine: {machine()}", file=sys.stderr)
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
            ran[name] = json.loads(out.read_text())
            for figure, value, target, verdict in rows(name, ran[name]):
                table.append((name, figure, value, target, verdict))
            print(f"{name}: {seconds:.0f} s", file=sys.stderr)
    widths = [max(len(r[i]) for r in table + [("stage", "figure", "value", "target", "verdict")]) for i in range(5)]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths))
    print(line(("stage", "figure", "value", "target", "verdict")))
    print("  ".join("-" * w for w in widths))
    for r in table:
        print(line(r))
    if args.update_readme and ran:
        update_readme(ran, args.quick)


if __name__ == "__main__":
    main()
