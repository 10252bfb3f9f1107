"""`train`: the PhysVGGT training loop (single process on CPU, DDP under torchrun, bf16 on GPU).

Per epoch: stream the train split, optimise the trainable modules with AdamW, validate on
the validation split (model and a constant-prediction baseline: the train-split mean of each
normalised target and of ln mass), append a record to RUN/metrics.jsonl, redraw
RUN/curves.png and write a checkpoint (layout: checkpoint.py).
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import torch
import torch.distributed as dist
from tqdm import tqdm

from physlabel.errors import UserError
from physlabel.holdout import read_abo500_test_items, refuse_test_objects
from physlabel.model.physvggt import PROPERTIES, ModelConfig, PhysVGGT
from physlabel.training import cache as fcache
from physlabel.training.checkpoint import (checkpoint_dir, load_backbone_weights, load_training_state,
                                           read_run_config, save_checkpoint, write_run_config)
from physlabel.training.config import TrainConfig
from physlabel.training.data import ShardStream, make_loader, resolve_shard_dir, split_files
from physlabel.training.losses import total_loss, valid_targets
from physlabel.training.plots import plot_curves
from physlabel.training.ranges import training_ranges

log = logging.getLogger(__name__)
# On resume these come from the new invocation; everything else from RUN/config.json.
RESUME_OVERRIDES = ("epochs", "num_workers", "progress", "device", "max_train_batches")


def _dist() -> tuple[int, int, int]:
    """(rank, world size, local rank); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def _device(spec: str, local_rank: int) -> torch.device:
    if spec == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if spec.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {spec}: no CUDA device is available")
    return torch.device(spec)


def _to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """On the device; with view sets ([B, S, ...]) the targets are flattened to one per view,
    [B*S, ...], as the model's outputs are, while the images stay [B, S, 3, H, W] so that the
    backbone sees each set's views together."""
    out = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
    if out["image"].dim() == 5:
        for k in ("target", "fg", "log_mass"):
            out[k] = out[k].flatten(0, 1)
    return out


def param_groups(model: PhysVGGT, cfg: TrainConfig, *, pretrained: bool) -> list[dict[str, Any]]:
    """AdamW groups: backbone parameters that start from pretrained weights (--weights) and are
    trained (--backbone-train global/full) get lr x warm_start_lr_mult (the report's warm-start
    multiplier, 0.1); everything else, the heads and a backbone trained from scratch, gets lr."""
    warm = {id(p) for p in model.backbone.parameters()} if pretrained else set()
    trainable = [p for p in model.parameters() if p.requires_grad]
    groups = [{"params": [p for p in trainable if id(p) not in warm], "lr": cfg.lr},
              {"params": [p for p in trainable if id(p) in warm], "lr": cfg.lr * cfg.warm_start_lr_mult}]
    return [g for g in groups if g["params"]]


class _Runner:
    """Forward pass with optional feature cache and autocast."""

    def __init__(self, model: PhysVGGT, cfg: TrainConfig, device: torch.device,
                 cache: fcache.FeatureCache | None) -> None:
        self.model, self.cfg, self.device, self.cache = model, cfg, device, cache
        use_amp = cfg.amp == "bf16" or (cfg.amp == "auto" and device.type == "cuda")
        self.autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp)

    def __call__(self, net: torch.nn.Module, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        images = batch["image"]
        with self.autocast:
            if self.cache is None:
                return net(images)
            feats = self.cache.get(batch["key"], self.device)
            if feats is None:
                feats = self.model.backbone_features(images)
                self.cache.put(batch["key"], feats)
                # Use what the cache will return later, so epoch 1 sees the same features.
                feats = [f.to(torch.bfloat16).float() for f in feats]
            return net(images, feats=feats)


def _validate(runner: _Runner, loader, baseline: dict[str, float] | None, cfg: TrainConfig,
              norm: dict[str, Any], show: bool) -> dict[str, float]:
    """Per-pixel normalised MAE per property (model and constant baseline), in physical units
    too (friction ADE, Shore ADE in points of the 0-200 axis, ALDE (ln) of E and rho), mass ALDE."""
    model = runner.model
    model.eval()
    n = len(PROPERTIES)
    err, base_err, count = torch.zeros(n), torch.zeros(n), torch.zeros(n)
    m_err = m_base = m_n = 0.0
    loss_sum, batches = 0.0, 0
    gen = torch.Generator(device=runner.device).manual_seed(0)
    const = torch.tensor([baseline[p] for p in PROPERTIES]) if baseline else None
    with torch.no_grad():
        for batch in tqdm(loader, desc="validate", disable=not show, leave=False):
            batch = _to(batch, runner.device)
            out = runner(model, batch)
            loss, _ = total_loss(out, batch, cfg, generator=gen)
            loss_sum, batches = loss_sum + float(loss), batches + 1
            target, valid = valid_targets(batch["target"], batch["fg"], foreground_mask=True)
            v = valid.float().cpu()
            err += ((out["maps"].float().cpu() - target.cpu()).abs() * v).sum(dim=(0, 2, 3))
            if const is not None:
                base_err += ((const[None, :, None, None] - target.cpu()).abs() * v).sum(dim=(0, 2, 3))
            count += v.sum(dim=(0, 2, 3))
            lm = batch["log_mass"].cpu()
            has = torch.isfinite(lm)
            m_err += float((out["log_mass"].float().cpu()[has] - lm[has]).abs().sum())
            if baseline:
                m_base += float((baseline["log_mass"] - lm[has]).abs().sum())
            m_n += int(has.sum())
    if not float(count.sum()):  # no validation row, or none labelled: nothing was measured, never "0.0"
        return {"val_pixels": 0.0}
    res: dict[str, float] = {"val_loss": loss_sum / max(1, batches)}
    scale = {"friction": ("friction_ade", 1.0), "hardness": ("hardness_ade", 1.0),
             "youngs_modulus": ("youngs_modulus_alde", math.log(10)), "density": ("density_alde", math.log(10))}
    for prefix, e in (("val", err), ("baseline", base_err)):
        if prefix == "baseline" and const is None:
            continue
        nmae = (e / count.clamp(min=1)).tolist()
        for p, v in zip(PROPERTIES, nmae):
            name, factor = scale[p]
            res[f"{prefix}_nmae_{p}"] = v
            res[f"{prefix}_{name}"] = v * (norm[p]["hi"] - norm[p]["lo"]) * factor
        res[f"{prefix}_nmae"] = sum(nmae) / n
        if m_n:
            res[f"{prefix}_mass_alde"] = (m_err if prefix == "val" else m_base) / m_n
    res["val_pixels"] = float(count.sum())
    return res


def train(shards: str | Path, out: str | Path, *, model_config: ModelConfig, train_config: TrainConfig,
          weights: str | Path | None = None, resume: bool = False,
          report: Callable[[str], None] = log.info) -> dict[str, Any]:
    """Train PhysVGGT on the shards at `shards`; write the run to `out`. Returns the last epoch's record.

    `weights`: local backbone checkpoint (required for vggt/dinov2; optional for tiny).
    `report`: receives the few lines a person should see (cache size estimate, epoch summary).
    """
    rank, world, local_rank = _dist()
    run = Path(out)
    cfg, mcfg = train_config, model_config
    if resume:
        stored = read_run_config(run)
        mcfg = ModelConfig.from_dict(stored["model"])
        cfg = TrainConfig.from_dict({**stored["train"], **{k: getattr(train_config, k) for k in RESUME_OVERRIDES}})
        weights = weights or stored.get("backbone_weights")
    elif (run / "checkpoints").is_dir() and checkpoint_dir(run) is not None:
        raise UserError(f"{run} already holds a training run; pass --resume or choose another --out")
    device = _device(cfg.device, local_rank)
    torch.manual_seed(cfg.seed)
    data_dir = resolve_shard_dir(shards)
    train_files, val_files = split_files(data_dir, cfg.train_split), split_files(data_dir, cfg.val_split)
    if not train_files:
        raise UserError(f"no {cfg.train_split}-*.parquet shards in {data_dir}")
    if not cfg.allow_test_objects:  # the report's benchmark objects never train (physlabel.holdout)
        refuse_test_objects(train_files + val_files, read_abo500_test_items(cfg.holdout) if cfg.holdout else ())
    if mcfg.name != "tiny" and not weights:
        raise UserError(f"--backbone {mcfg.name} needs --weights PATH (a local checkpoint; nothing is downloaded)")
    if cfg.cache_features and mcfg.backbone_train != "frozen":
        raise UserError("--cache-features needs a frozen backbone (--backbone-train frozen)")

    model = PhysVGGT(config=mcfg)
    if weights:
        load_backbone_weights(model, weights)
    model.to(device)
    norm = cfg.normalisation()
    include_backbone = not (weights and mcfg.backbone_train == "frozen")
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        write_run_config(run, {"model": mcfg.to_dict(), "train": cfg.to_dict(), "normalisation": norm,
                               "backbone_weights": str(Path(weights).resolve()) if weights else None,
                               "backbone_in_checkpoint": bool(include_backbone),
                               "parameter_counts": model.parameter_counts()})
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(param_groups(model, cfg, pretrained=bool(weights)), lr=cfg.lr, betas=cfg.betas,
                            weight_decay=cfg.weight_decay)
    state: dict[str, Any] = {"step": 0, "history": [], "baseline": None, "best_val_loss": None}
    start_epoch = 1
    if resume:
        ck = checkpoint_dir(run, "latest")
        if ck is None:
            raise UserError(f"--resume: no finished epoch under {run / 'checkpoints'}")
        state = load_training_state(model, opt, ck)
        start_epoch = state.pop("epoch") + 1
        report(f"resuming after epoch {start_epoch - 1} from {ck}")
    if not state.get("train_ranges"):  # stored in every checkpoint; the predictor flags what lies outside
        state["train_ranges"] = training_ranges(train_files, cfg.train_split)
    net: torch.nn.Module = model
    if world > 1:
        # A trainable backbone has tokens a single-frame input never uses (the other-frames
        # camera/register tokens, the mask token); DDP must be told, or it waits for them.
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=model.backbone_mode != "frozen")

    train_ds = ShardStream(files=train_files, crop=cfg.crop, norm=norm, split=cfg.train_split, shuffle=True,
                           shuffle_buffer=cfg.shuffle_buffer, seed=cfg.seed, rank=rank, world_size=world,
                           views_per_sample=cfg.views_per_sample)
    # Validation runs on rank 0 over the whole split, so its numbers are never partial; one
    # view at a time, as the model is used (the report infers from a single image).
    val_ds = ShardStream(files=val_files, crop=cfg.crop, norm=norm, split=cfg.val_split,
                         shuffle=False) if val_files and rank == 0 else None
    cache = None
    if cfg.cache_features:
        n_img = train_ds.num_samples * cfg.views_per_sample + (val_ds.num_rows if val_ds else 0)
        est = fcache.estimate_bytes(images=n_img, layers=len(mcfg.dpt_layers), crop=cfg.crop,
                                    patch_size=mcfg.patch_size, token_dim=mcfg.token_dim)
        root = Path(cfg.cache_dir) if cfg.cache_dir else run / "feature_cache"
        report(f"feature cache: {n_img} images, about {est / 2**30:.2f} GiB in {root}")
        cache = fcache.FeatureCache(root, fcache.fingerprint(mcfg.to_dict() | {"layers": mcfg.dpt_layers},
                                                             str(weights) if weights else None, cfg.crop))
    if mcfg.backbone_train == "frozen" and not weights:
        log.warning("training on a frozen randomly initialised backbone")
    runner = _Runner(model, cfg, device, cache)
    show = cfg.progress and rank == 0
    last: dict[str, Any] = {}
    for epoch in range(start_epoch, cfg.epochs + 1):
        torch.manual_seed(cfg.seed + epoch)
        gen = torch.Generator(device=device).manual_seed(cfg.seed * 1000 + epoch)
        train_ds.set_epoch(epoch)
        loader = make_loader(train_ds, batch_size=cfg.batch_size, num_workers=cfg.num_workers, drop_last=True)
        model.train()
        t0, seen, loss_sum, nb = time.perf_counter(), 0, 0.0, 0
        sums = torch.zeros(len(PROPERTIES) + 1, dtype=torch.float64)
        cnts = torch.zeros(len(PROPERTIES) + 1, dtype=torch.float64)
        bar = tqdm(total=train_ds.num_samples // (cfg.batch_size * world), desc=f"epoch {epoch}/{cfg.epochs}",
                   unit="batch", disable=not show)
        it = iter(loader)
        while True:
            batch = next(it, None)
            if world > 1:  # stop together when any rank runs dry (streams are uneven)
                flag = torch.tensor([0 if batch is None else 1], device=device)
                dist.all_reduce(flag, op=dist.ReduceOp.MIN)
                if int(flag) == 0:
                    break
            if batch is None or (cfg.max_train_batches and nb >= cfg.max_train_batches):
                break
            batch = _to(batch, device)
            out = runner(net, batch)
            loss, parts = total_loss(out, batch, cfg, generator=gen)
            if not math.isfinite(parts["loss"]):  # diverged: every later step and checkpoint would be NaN too
                raise UserError(f"training diverged: the loss is {parts['loss']} at epoch {epoch}, step {state['step'] + 1}; "
                                "lower --lr (checkpoints of finished epochs are kept)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            # Train-split means for the constant baseline (exact over the first epoch's pixels).
            tgt, valid = valid_targets(batch["target"], batch["fg"], foreground_mask=True)
            sums[:-1] += (tgt * valid).sum(dim=(0, 2, 3)).double().cpu()
            cnts[:-1] += valid.sum(dim=(0, 2, 3)).double().cpu()
            lm = batch["log_mass"].cpu()
            sums[-1] += float(lm[torch.isfinite(lm)].sum())
            cnts[-1] += int(torch.isfinite(lm).sum())
            nb, seen, loss_sum = nb + 1, seen + batch["target"].shape[0], loss_sum + parts["loss"]
            state["step"] += 1
            bar.update(1)
            bar.set_postfix(loss=f"{parts['loss']:.4f}", img_s=f"{seen * world / (time.perf_counter() - t0):.1f}")
        bar.close()
        if nb == 0:
            unit = "images" if cfg.views_per_sample == 1 else f"view sets of {cfg.views_per_sample}"
            raise UserError(f"the {cfg.train_split} split has fewer than --batch-size {cfg.batch_size} {unit}")
        if world > 1:
            sums, cnts = sums.to(device), cnts.to(device)
            dist.all_reduce(sums)
            dist.all_reduce(cnts)
            sums, cnts = sums.cpu(), cnts.cpu()
        epoch_time = time.perf_counter() - t0
        if state.get("baseline") is None:
            means = (sums / cnts.clamp(min=1)).tolist()
            state["baseline"] = {**dict(zip(PROPERTIES, means[:-1])), "log_mass": means[-1]}
        rec: dict[str, Any] = {"epoch": epoch, "step": state["step"], "train_loss": loss_sum / nb,
                               "epoch_time_s": epoch_time, "train_images_per_s": seen * world / epoch_time}
        if val_ds is not None:
            vloader = make_loader(val_ds, batch_size=cfg.batch_size, num_workers=cfg.num_workers, drop_last=False)
            rec.update(_validate(runner, vloader, state["baseline"], cfg, norm, show))
        if cache is not None:
            rec["cache_hits"], rec["cache_misses"] = cache.hits, cache.misses
        state["history"].append(rec)
        if rank == 0:
            with open(run / "metrics.jsonl", "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            plot_curves(state["history"], run / "curves.png")
            score = rec.get("val_loss", rec["train_loss"])
            is_best = state.get("best_val_loss") is None or score <= state["best_val_loss"]
            if is_best:
                state["best_val_loss"] = score
            save_checkpoint(run, model=model, optimizer=opt, epoch=epoch, state=state,
                            include_backbone=bool(include_backbone), is_best=is_best)
            msg = f"epoch {epoch}: train loss {rec['train_loss']:.4f}, {epoch_time:.1f} s"
            if "val_nmae" in rec:
                msg += f", val nMAE {rec['val_nmae']:.4f} (constant baseline {rec['baseline_nmae']:.4f})"
            elif val_ds is not None:
                msg += f", not validated: the {cfg.val_split} split has no labelled pixel (best checkpoint by train loss)"
            report(msg)
        last = rec
    if world > 1:
        dist.barrier()
    return last
