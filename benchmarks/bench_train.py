"""Epoch time of the tiny configuration with and without --cache-features (CPU).

Writes synthetic shards, trains a frozen-backbone tiny model for a few epochs twice (no
cache; cache) and prints the mean epoch time after the first epoch (the cached run's first
epoch fills the cache) and the ratio.

    .venv/bin/python benchmarks/bench_train.py [--images 64] [--crop 56] [--epochs 3]

`--views-ablation N` instead trains the tiny model (trainable backbone) on multi-view
synthetic shards (`--images` objects x N views each) three times, with the same images per
step: one view per sample (batch 2N), N views per sample with causal (StreamVGGT) and with
full (VGGT) attention across them (batch 2); it prints the single-view validation figures
of the last epoch of each (docs/training.md, "Several views per sample").

    .venv/bin/python benchmarks/bench_train.py --views-ablation 4 --images 48 --crop 42 --epochs 8
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from physlabel.model.physvggt import CONFIGS
from physlabel.training.config import TrainConfig
from physlabel.training.loop import train
from physlabel.training.synthetic import write_synthetic_shards


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=64)
    ap.add_argument("--crop", type=int, default=56)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--depth", type=int, default=CONFIGS["tiny"].depth, help="aggregator depth of the tiny backbone")
    ap.add_argument("--num-workers", type=int, default=0)
    ap.add_argument("--json-out", default=None, help="also write the figures as JSON (benchmarks/run_all.py)")
    ap.add_argument("--views-ablation", type=int, default=0, metavar="N", help="one view vs N views per sample")
    args = ap.parse_args()
    if args.views_ablation:
        return views_ablation(args)
    mcfg = CONFIGS["tiny"].replace(backbone_train="frozen", depth=args.depth)
    with tempfile.TemporaryDirectory() as tmp:
        data = write_synthetic_shards(Path(tmp) / "data", train=args.images, validation=0,
                                      size=args.crop + 8, seed=0)
        results = {}
        for cached in (False, True):
            cfg = TrainConfig(crop=args.crop, epochs=args.epochs, num_workers=args.num_workers, progress=False,
                              cache_features=cached, lr=1e-3)
            run = Path(tmp) / f"run-{int(cached)}"
            t0 = time.perf_counter()
            train(data, run, model_config=mcfg, train_config=cfg, report=lambda s: None)
            recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
            times = [r["epoch_time_s"] for r in recs]
            results[cached] = times
            later = sum(times[1:]) / max(1, len(times) - 1)
            print(f"cache={'on ' if cached else 'off'}  epoch times {['%.2f' % t for t in times]} s  "
                  f"mean after epoch 1 {later:.2f} s  total {time.perf_counter() - t0:.1f} s")
        off = sum(results[False][1:]) / max(1, len(results[False]) - 1)
        on = sum(results[True][1:]) / max(1, len(results[True]) - 1)
        print(f"images {args.images}, crop {args.crop}, tiny depth {args.depth}: "
              f"epoch {off:.2f} s without cache, {on:.2f} s with cache, ratio {off / on:.2f}x "
              f"(cache fill epoch {results[True][0]:.2f} s)")
        if args.json_out:
            Path(args.json_out).write_text(json.dumps({"epoch_s_no_cache": off, "epoch_s_cache": on, "ratio": off / on,
                                                       "crop": args.crop, "depth": args.depth, "images": args.images}))


def views_ablation(args: argparse.Namespace) -> None:
    n = args.views_ablation
    keys = ("val_nmae", "baseline_nmae", "val_friction_ade", "val_hardness_ade", "val_youngs_modulus_alde",
            "val_density_alde", "val_mass_alde")
    with tempfile.TemporaryDirectory() as tmp:
        data = write_synthetic_shards(Path(tmp) / "data", train=args.images, validation=max(4, args.images // 3),
                                      size=args.crop + 6, seed=0, views=n)
        rows = {}
        for label, views, attention in (("1 view", 1, "causal"), (f"{n} views, causal", n, "causal"),
                                        (f"{n} views, full", n, "full")):
            cfg = TrainConfig(crop=args.crop, epochs=args.epochs, num_workers=args.num_workers, progress=False,
                              lr=2e-3, batch_size=2 * n // views, views_per_sample=views)
            t0 = time.perf_counter()
            rec = train(data, Path(tmp) / f"run-{views}-{attention}", train_config=cfg, report=lambda s: None,
                        model_config=CONFIGS["tiny"].replace(global_attention=attention))
            rows[label] = {**{k: rec.get(k) for k in keys}, "s": time.perf_counter() - t0}
            print(label, {k: round(v, 4) for k, v in rows[label].items() if v is not None}, flush=True)
        print(f"\n{args.images} objects x {n} views ({max(4, args.images // 3)} validation objects), crop {args.crop}, "
              f"{args.epochs} epochs, {2 * n} images per step; validation one view at a time")
        print("| run | val nMAE | baseline | friction ADE | Shore ADE | E ALDE | density ALDE | mass ALDE | s |")
        print("|---|---|---|---|---|---|---|---|---|")
        for label, r in rows.items():
            print(f"| {label} | " + " | ".join("-" if r[k] is None else f"{r[k]:.3f}" for k in keys)
                  + f" | {r['s']:.0f} |")
        if args.json_out:
            Path(args.json_out).write_text(json.dumps(rows))


if __name__ == "__main__":
    main()
