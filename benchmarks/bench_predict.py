"""Predictor latency: the tiny model end to end on CPU, the full-size head alone at 518 px
on CPU, and (when a GPU is present) the VGGT-1B backbone plus head against the report's
0.13 s per image.

    python benchmarks/bench_predict.py [--images 16] [--crop 112] [--repeats 3] [--json-out F]

The tiny run trains nothing: a randomly initialised tiny model is saved as a run and
loaded by the real predictor (`physlabel.predict.Predictor`); what is timed is the
forward pass plus resizing and un-padding the maps to the input size. The full-size head
runs on random backbone features of the 1B shape ([1, 1374, 2048] x 4 layers).
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def tiny_run(tmp: Path, crop: int) -> Path:
    from physlabel.model.physvggt import CONFIGS
    from physlabel.training.config import TrainConfig
    from physlabel.training.loop import train
    from physlabel.training.synthetic import write_synthetic_shards

    data = write_synthetic_shards(tmp / "data", train=4, validation=4, size=crop, seed=0)
    run = tmp / "run"
    train(data, run, model_config=CONFIGS["tiny"], train_config=TrainConfig(epochs=1, crop=crop, num_workers=0,
                                                                         progress=False, batch_size=4),
          report=lambda _: None)
    return run


def time_tiny(run: Path, images: int, repeats: int) -> dict:
    from physlabel.predict import Predictor

    predictor = Predictor(run, device="cpu")
    rng = np.random.default_rng(0)
    rgbs = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(images)]
    masks = [np.ones((480, 640), bool) for _ in range(images)]
    predictor.predict(rgbs[:1], masks[:1])  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(0, images, 8):
            predictor.predict(rgbs[i:i + 8], masks[i:i + 8])
        best = min(best, (time.perf_counter() - t0) / images)
    return {"tiny_s_per_image": best, "tiny_input": "640x480", "tiny_crop": predictor.side}


def time_full_head(repeats: int) -> dict:
    from physlabel.model.physvggt import CONFIGS, PhysVGGT

    cfg = CONFIGS["vggt-1b"]
    model = PhysVGGT(config=cfg, backbone=torch.nn.Identity()).eval()  # the heads at 1B dims, no backbone
    n = 5 + (518 // 14) ** 2
    feats = [torch.randn(1, n - 5, cfg.token_dim) for _ in cfg.dpt_layers]
    with torch.inference_mode():
        model.forward_heads(feats, (518, 518))
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.forward_heads(feats, (518, 518))
            best = min(best, time.perf_counter() - t0)
    return {"head_518_cpu_s": best, "head_params_m": sum(p.numel() for p in model.parameters()) / 1e6,
            "cpu_threads": torch.get_num_threads()}


def time_gpu(repeats: int) -> dict:
    if not torch.cuda.is_available():
        return {"gpu": None}
    from physlabel.model.physvggt import CONFIGS, build_model

    model = build_model(CONFIGS["vggt-1b"], device="cuda").eval()  # random weights: latency only
    x = torch.rand(1, 3, 518, 518, device="cuda")
    with torch.inference_mode(), torch.autocast("cuda", dtype=torch.bfloat16):
        for _ in range(3):
            model(x)
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(repeats * 10):
            model(x)
        torch.cuda.synchronize()
    return {"gpu": torch.cuda.get_device_name(), "gpu_1b_s_per_image": (time.perf_counter() - t0) / (repeats * 10),
            "report_s_per_image": 0.13}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=16)
    ap.add_argument("--crop", type=int, default=112)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        figures = time_tiny(tiny_run(Path(tmp), args.crop), args.images, args.repeats)
    figures |= time_full_head(args.repeats)
    figures |= time_gpu(args.repeats)
    print(f"tiny model, CPU, {figures['tiny_input']} input at {figures['tiny_crop']} px: "
          f"{figures['tiny_s_per_image'] * 1000:.1f} ms per image")
    print(f"full-size head ({figures['head_params_m']:.1f} M parameters) at 518x518 on CPU "
          f"({figures['cpu_threads']} threads): {figures['head_518_cpu_s']:.2f} s per image")
    if figures["gpu"]:
        print(f"VGGT-1B + head on {figures['gpu']} (bf16): {figures['gpu_1b_s_per_image']:.3f} s per image "
              f"(report: 0.13 s)")
    else:
        print("no GPU here: the 1B backbone + head latency (report: 0.13 s per image) is not measured")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(figures))


if __name__ == "__main__":
    main()
