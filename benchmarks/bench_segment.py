"""Seconds per view of the classical segmenter (foreground + backend + post-processing),
and with --quality its foreground IoU, mean best-match IoU and predicted parts per
ground-truth part on synthetic corpora, clean and photo-like.

    .venv/bin/python benchmarks/bench_segment.py [--size 512] [--views 8] [CORPUS]
    .venv/bin/python benchmarks/bench_segment.py --quality [--seeds 0 7 3] [--corpora clean photo] [--workers 2]

Without CORPUS it renders `physlabel synth` views of the given size into a temp folder.
Speed runs on one core (cv2.setNumThreads(1), torch not imported); depth and K from the
corpus (depth/<view>.npy, cameras.json) when present. Pin it too: `taskset -c 0 ...`.
Quality runs the CLI per corpus and seed: `physlabel synth` (clean: the default 24 objects
x 8 views x 256 px, so seed 0 is the default corpus; photo: `--background photo`,
--photo-objects objects), `ingest`, `segment` (classical defaults; `--no-depth` too with
--no-depth) and `score`.
"""
from __future__ import annotations

import argparse
import glob
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from physlabel.imageio import load_image
from physlabel.segment.classical import segment_classical
from physlabel.segment.postprocess import PostConfig, clean_part_map


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("corpus", nargs="?")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--json-out", default=None, help="also write the figures as JSON (benchmarks/run_all.py)")
    ap.add_argument("--quality", action="store_true", help="also score segmentation on synthetic corpora")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="--quality: corpus seeds (0 = default corpus)")
    ap.add_argument("--workers", type=int, default=2, help="--quality: segment --workers")
    ap.add_argument("--corpora", nargs="+", default=["clean", "photo"], choices=["clean", "photo"],
                    help="--quality: synth corpora (photo = --background photo)")
    ap.add_argument("--photo-objects", type=int, default=16, help="--quality: objects of a photo corpus")
    ap.add_argument("--no-depth", action="store_true", help="--quality: also segment with --no-depth")
    a = ap.parse_args()
    quality = None
    if a.quality:
        quality = {}
        for corpus in a.corpora:
            for seed in a.seeds:
                for depth in (True, False) if a.no_depth else (True,):
                    key = f"{corpus} seed {seed}" + ("" if depth else " --no-depth")
                    quality[key] = segmentation_quality(seed, a.workers, corpus, a.photo_objects, depth)
                    print(_line(key, quality[key]), flush=True)
    cv2.setNumThreads(1)
    corpus = a.corpus
    if corpus is None:
        corpus = tempfile.mkdtemp(prefix="bench_segment_")
        subprocess.run([sys.executable, "-m", "physlabel.cli.main", "synth", corpus, "--objects", "4",
                        "--views", str(max(1, a.views // 4)), "--size", str(a.size)], check=True,
                       stdout=subprocess.DEVNULL)
    files = sorted(glob.glob(str(Path(corpus) / "*" / "*.png")))[: a.views]
    times = []
    for p in files:
        img = load_image(p)
        fg = img.alpha > 0 if img.alpha is not None else np.ones(img.rgb.shape[:2], bool)
        name = Path(p).stem
        dpath = Path(p).parent / "depth" / f"{name}.npy"
        depth = np.load(dpath) if dpath.is_file() else None
        cams = Path(p).parent / "cameras.json"
        K = json.loads(cams.read_text())["views"].get(name, {}).get("K") if cams.is_file() else None
        t0 = time.perf_counter()
        raw, scores = segment_classical(img.rgb, fg, depth, K=K)
        clean_part_map(raw, fg, PostConfig().for_backend("classical"), scores=scores)
        times.append(time.perf_counter() - t0)
    print(f"classical: {np.mean(times):.3f} s/view (median {np.median(times):.3f}, max {np.max(times):.3f}) "
          f"over {len(times)} views of {a.size}x{a.size}, 1 thread")
    out = {"s_per_view": float(np.mean(times)), "views": len(times), "size": a.size}
    if quality:
        for key, q in quality.items():
            print(_line(key, q))
        out["quality"] = quality
    if a.json_out:
        Path(a.json_out).write_text(json.dumps(out))


def _line(key: str, q: dict) -> str:
    return (f"{key}: foreground IoU {q['foreground_iou']:.4f} ({q['failed_views']} views failed), "
            f"mean best-match IoU {q['mean_best_iou']:.4f}, parts per gt part {q['parts_per_gt_part']:.3f}, "
            f"material purity {q['material_purity']:.4f}, "
            f"found at 0.5 {q['found_at_iou_0.5']:.3f}, over-segmented gt parts {q['over_segmented_gt_parts']}, "
            f"under-segmented parts {q['under_segmented_pred_parts']} ({q['gt_parts']} gt parts, {q['views']} views)")


def segmentation_quality(seed: int, workers: int, corpus: str = "clean", photo_objects: int = 16,
                         depth: bool = True) -> dict:
    """`score`'s segmentation section for the synth corpus of this kind and seed."""
    cli = [sys.executable, "-m", "physlabel.cli.main"]
    synth = ["--background", "photo", "--objects", str(photo_objects)] if corpus == "photo" else []
    with tempfile.TemporaryDirectory(prefix="bench_segment_q_") as tmp:
        src, ws = str(Path(tmp) / "synth"), str(Path(tmp) / "ws")
        for args in (["synth", src, "--seed", str(seed), "-q", *synth], ["ingest", src, ws, "-q"],
                     ["segment", ws, "-q", "--workers", str(workers), *([] if depth else ["--no-depth"])]):
            subprocess.run(cli + args, check=True, stdout=subprocess.DEVNULL)
        report = subprocess.run(cli + ["score", ws, "--json"], check=True, capture_output=True, text=True).stdout
    return json.loads(report)["segmentation"]


if __name__ == "__main__":
    main()
