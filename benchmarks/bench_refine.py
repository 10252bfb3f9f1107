"""What the cross-view vote buys without an oracle: correspondence pair precision / recall
(and by material: pairs whose parts share a ground-truth material), and raw vs vote-only
vs composite-corrected part-material accuracy, per corpus and seed.

    .venv/bin/python benchmarks/bench_refine.py [--seeds 0] [--corpora clean photo] [--noise 0.3]
                                                [--correlations 0 0.5] [--photo-objects 16] [--workers 2]

Per corpus (clean: the default `physlabel synth` corpus, 24 objects x 8 views x 256 px;
photo: `--background photo` with --photo-objects objects) and seed: synth, ingest,
classical segment (defaults), then per mock correlation c: `query --backend mock --noise N`
with the mock's `noise_correlation` c (0: wrong answers independent per view, the vote's
best case; c: that share of answers drawn once per ground-truth part, so the same wrong
material recurs across its views), `refine --no-composite` (the vote alone: the headline)
and `refine` with the mock composite (its corrections are read from ground truth: an
oracle, reported as such), each followed by `score`.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from physlabel.query.stage import QueryStage
from physlabel.refine.stage import RefineStage
from physlabel.score import score_correspondence, score_materials
from physlabel.stages.runner import run_stage
from physlabel.workspace import Workspace


def corpus_figures(corpus: str, seed: int, noise: float, correlations: list[float], photo_objects: int,
                   workers: int) -> dict:
    cli = [sys.executable, "-m", "physlabel.cli.main"]
    synth = ["--background", "photo", "--objects", str(photo_objects)] if corpus == "photo" else []
    out = {}
    with tempfile.TemporaryDirectory(prefix="bench_refine_") as tmp:
        src, ws_dir = str(Path(tmp) / "synth"), str(Path(tmp) / "ws")
        for args in (["synth", src, "--seed", str(seed), "-q", *synth], ["ingest", src, ws_dir, "-q"],
                     ["segment", ws_dir, "-q", "--workers", str(workers)]):
            subprocess.run(cli + args, check=True, stdout=subprocess.DEVNULL)
        ws = Workspace.open(ws_dir)
        for corr in correlations:
            options = {"noise": noise, "noise_correlation": corr, "table": ws.materials}
            run_stage(ws, QueryStage(backend="mock", backend_options=options), force=True, workers=workers,
                      progress=False)
            run_stage(ws, RefineStage(backend="mock", composite=False), force=True, workers=workers, progress=False)
            vote = score_materials(ws)
            tracks = score_correspondence(ws)
            run_stage(ws, RefineStage(backend="mock"), force=True, workers=workers, progress=False)
            oracle = score_materials(ws)
            out[f"correlation {corr}"] = {
                "raw": vote["raw"]["accuracy"], "vote": vote["vote"]["accuracy"],
                "composite_oracle": oracle["refined"]["accuracy"],
                "pair_precision": tracks["pair_precision"], "pair_recall": tracks["pair_recall"],
                "material_pair_precision": tracks["material_pair_precision"]}
    return out


def f3(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"  # no pairs to judge: no figure


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--corpora", nargs="+", default=["clean", "photo"], choices=["clean", "photo"])
    ap.add_argument("--noise", type=float, default=0.3)
    ap.add_argument("--correlations", type=float, nargs="+", default=[0.0, 0.5])
    ap.add_argument("--photo-objects", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args()
    result = {}
    for corpus in a.corpora:
        for seed in a.seeds:
            key = f"{corpus} seed {seed}"
            result[key] = corpus_figures(corpus, seed, a.noise, a.correlations, a.photo_objects, a.workers)
            for mode, r in result[key].items():
                print(f"{key}, mock noise {a.noise} {mode}: pair precision {f3(r['pair_precision'])}, "
                      f"recall {f3(r['pair_recall'])} (by material {f3(r['material_pair_precision'])}); "
                      f"material accuracy raw {r['raw']:.3f}, "
                      f"vote only {r['vote']:.3f}, with the ground-truth-fed mock composite {r['composite_oracle']:.3f}",
                      flush=True)
    if a.json_out:
        Path(a.json_out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
