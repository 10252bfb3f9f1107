"""One run on a GPU machine: VGGT-1B + PhysVGGT latency, training step rates, peak memory.

Measures, with random weights (timing does not depend on them):
1. latency per 518x518 image of the whole predictor (VGGT-1B aggregator + PhysVGGT heads) in
   bf16 autocast, batch 1, and the aggregator alone (the report: 0.13 s per image on a
   ~140 GB data-centre GPU);
2. training steps per second (batch 4, the report's, frozen backbone, AdamW on the 32.4 M head
   parameters) without the feature cache and with it (features read back from
   safetensors files on local disk, as `--cache-features` does after its first epoch);
3. peak GPU memory of each phase (torch.cuda.max_memory_allocated).

    .venv/bin/python benchmarks/bench_gpu.py                  # on a GPU: ~2-4 min, < 8 min
    .venv/bin/python benchmarks/bench_gpu.py --json-out gpu.json --views 4   # + 4-view samples
    .venv/bin/python benchmarks/bench_gpu.py --small          # CPU smoke mode (tiny, crop 56)

Nothing is downloaded. `--small` runs the same code on the tiny configuration on the CPU in
seconds (tests/test_bench_gpu.py); its figures mean nothing for the GPU.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import torch

from physlabel.model.physvggt import CONFIGS, PhysVGGT
from physlabel.training import cache as fcache
from physlabel.training.config import TrainConfig
from physlabel.training.loop import _Runner
from physlabel.training.losses import total_loss


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn: Callable[[], Any], device: torch.device, *, warmup: int, iters: int) -> float:
    """Mean seconds per call after `warmup` calls (synchronised on the GPU)."""
    for _ in range(warmup):
        fn()
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    _sync(device)
    return (time.perf_counter() - t0) / iters


def _peak_reset(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak_gib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None


def _batch(b: int, views: int, crop: int, device: torch.device, step: int) -> dict[str, Any]:
    """A batch as the trainer holds it on the device: images [B(, S), 3, H, W], targets per view."""
    g = torch.Generator().manual_seed(step)
    shape = (b, views) if views > 1 else (b,)
    n = b * views
    fg = torch.zeros(n, crop, crop, dtype=torch.bool)
    fg[:, crop // 4:3 * crop // 4, crop // 4:3 * crop // 4] = True
    return {"image": torch.rand(*shape, 3, crop, crop, generator=g).to(device),
            "target": torch.rand(n, 4, crop, crop, generator=g).to(device), "fg": fg.to(device),
            "log_mass": torch.randn(n, generator=g).to(device),
            "key": [f"obj{step % 4}/{'+'.join(f'v{v}' for v in range(views))}#{i}" for i in range(b)]}


def run(*, small: bool = False, device: str = "auto", crop: int | None = None, iters: int | None = None,
        steps: int | None = None, batch_size: int = 4, views: int = 1,
        report: Callable[[str], None] = print) -> dict[str, Any]:
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    mcfg = CONFIGS["tiny"].replace(backbone_train="frozen") if small else CONFIGS["vggt-1b"]
    crop = crop or (56 if small else 518)
    iters = iters or (2 if small else 20)
    steps = steps or (2 if small else 20)
    amp = "bf16" if dev.type == "cuda" else "off"
    tcfg = TrainConfig(crop=crop, batch_size=batch_size, amp=amp, progress=False, views_per_sample=views)
    res: dict[str, Any] = {"device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
                           "config": mcfg.name, "crop": crop, "amp": amp, "batch_size": batch_size, "views": views}
    report(f"device {res['device']}, {mcfg.name}, crop {crop}, autocast {amp}")
    t0 = time.perf_counter()
    torch.manual_seed(0)
    with torch.device(dev):
        model = PhysVGGT(config=mcfg)                        # random weights: timing only
    res["build_s"] = time.perf_counter() - t0
    res["parameters"] = model.parameter_counts()
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp == "bf16")

    # 1. Latency per image (batch 1), whole predictor and aggregator alone.
    model.eval()
    img = torch.rand(1, 3, crop, crop, device=dev)
    _peak_reset(dev)
    with torch.no_grad(), autocast:
        res["latency_s"] = _timed(lambda: model(img), dev, warmup=3 if not small else 1, iters=iters)
        res["aggregator_latency_s"] = _timed(lambda: model.backbone_features(img), dev, warmup=1, iters=iters)
    res["latency_peak_gib"] = _peak_gib(dev)
    report(f"latency per {crop}x{crop} image: {res['latency_s']:.4f} s (aggregator alone "
           f"{res['aggregator_latency_s']:.4f} s; report 0.13 s), peak {res['latency_peak_gib']} GiB")

    # 2. Training steps, without and with the feature cache (same code path as the trainer).
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tcfg.lr, betas=tcfg.betas, weight_decay=tcfg.weight_decay)
    gen = torch.Generator(device=dev).manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        cache = fcache.FeatureCache(tmp, "bench")
        for label, runner in (("no_cache", _Runner(model, tcfg, dev, None)), ("cache", _Runner(model, tcfg, dev, cache))):
            counter = iter(range(10**9))

            def step() -> None:
                i = next(counter)
                batch = _batch(batch_size, views, crop, dev, i % 4)    # 4 distinct batches: the cache fills, then hits
                model.train()
                out = runner(model, batch)
                loss, _ = total_loss(out, batch, tcfg, generator=gen)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, tcfg.grad_clip)
                opt.step()
            _peak_reset(dev)
            sec = _timed(step, dev, warmup=4, iters=steps)     # warm-up covers the cache fill
            res[f"train_steps_per_s_{label}"] = 1.0 / sec
            res[f"train_images_per_s_{label}"] = batch_size * views / sec
            res[f"train_peak_gib_{label}"] = _peak_gib(dev)
            report(f"training, {label.replace('_', ' ')}: {1.0 / sec:.2f} steps/s ({batch_size * views / sec:.1f} "
                   f"images/s, batch {batch_size} x {views} view(s)), peak {res[f'train_peak_gib_{label}']} GiB")
        res["cache_bytes_per_image"] = cache.disk_bytes() / max(1, 4 * batch_size * views)
    res["total_s"] = time.perf_counter() - t0
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="tiny configuration at crop 56 (a CPU smoke run)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--crop", type=int, default=None, help="image side [518; 56 with --small]")
    ap.add_argument("--iters", type=int, default=None, help="timed forward passes [20]")
    ap.add_argument("--steps", type=int, default=None, help="timed training steps per mode [20]")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--views", type=int, default=1, help="views per training sample (joint backbone pass)")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args()
    if args.device == "auto" and not torch.cuda.is_available() and not args.small:
        print("no CUDA device: this benchmark is meant for a GPU; --small runs its CPU smoke mode")
        raise SystemExit(1)
    res = run(small=args.small, device=args.device, crop=args.crop, iters=args.iters, steps=args.steps,
              batch_size=args.batch_size, views=args.views)
    print(json.dumps({k: v for k, v in res.items() if k != "parameters"}, indent=1))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
