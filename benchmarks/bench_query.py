"""Query-stage client efficiency and per-part overhead.

    python benchmarks/bench_query.py [--objects 48] [--views 4] [--size 512]

1. Against the loopback mock server (physlabel.vlm.fake_server) answering every request
   after 100 ms, with --concurrency 16: the ideal is 16 / 0.1 s = 160 parts/s; prints the
   throughput reached and its ratio to the ideal (target >= 0.90).
2. With a backend that answers at once (a mock): seconds per part for reading the views,
   composing and encoding the three panels, validation, caching and records (target <= 5 ms).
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


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def build(src: Path, objects: int, views: int, size: int) -> None:
    """The synthetic corpus (`physlabel synth`): product-render-like views, ~9 parts a view."""
    from physlabel.synth import synthesize

    synthesize(src, objects=objects, views=views, size=size, seed=1, progress=False)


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
    ap.add_argument("--objects", type=int, default=48)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--concurrency", type=int, default=16)
    ap.add_argument("--delay", type=float, default=0.1)
    ap.add_argument("--json-out", default=None, help="also write the figures as JSON (benchmarks/run_all.py)")
    args = ap.parse_args()

    from physlabel.ingest import ingest
    from physlabel.query.stage import QueryStage
    from physlabel.stages.runner import run_stage
    from physlabel.vlm.client import VLMClient

    RealPathStage = _real_path_stage()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build(tmp / "src", args.objects, args.views, args.size)
        ingest(tmp / "src", tmp / "template", progress=False)

        ws = fresh_workspace(tmp / "template", tmp / "ws_http")
        # The server runs in its own process, as a real one would, so its CPU is not ours.
        server = subprocess.Popen([sys.executable, "-m", "physlabel.vlm.fake_server", "--delay", str(args.delay), "--model", "bench"],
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
        parts = sum(len(r["answers"]) for _, r in ws.iter_records("query"))
        ideal = args.concurrency / args.delay
        rate = made / seconds
        print(f"http: {made} calls for {parts} parts in {seconds:.2f} s = {rate:.1f} parts/s; "
              f"ideal {ideal:.0f}/s; efficiency {rate / ideal:.3f} (target >= 0.90); done={report.counts['done']}")

        ws = fresh_workspace(tmp / "template", tmp / "ws_fixed")
        stage = RealPathStage(backend="mock")
        stage._client = VLMClient(FixedAnswer(), None, prompt_version=stage.prompt_version)
        t0 = time.perf_counter()
        run_stage(ws, stage, progress=False)
        per_part = (time.perf_counter() - t0) / sum(len(r["answers"]) for _, r in ws.iter_records("query"))
        print(f"overhead: {per_part * 1000:.2f} ms per part for reading views, composing and encoding panels, "
              f"validation, cache and records at {args.size}x{args.size} (target <= 5 ms)")
        if args.json_out:
            Path(args.json_out).write_text(json.dumps({"parts_per_s": rate, "ideal_parts_per_s": ideal,
                                                       "efficiency": rate / ideal, "overhead_ms_per_part": per_part * 1000}))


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
