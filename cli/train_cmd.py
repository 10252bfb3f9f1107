"""`physlabel train`: parse options and call physlabel.training.loop.train."""
from __future__ import annotations

from typing import Any

import click

from physlabel.cli.common import FiniteFloatRange, device_option, quiet_option

from physlabel.errors import UserError
from physlabel.training.config import LIMITS

_C = click.Choice


def _int(name: str) -> click.IntRange:
    """The click range of an integer TrainConfig setting (its limits live in training.config)."""
    lo, hi, open_lo = LIMITS[name]
    return click.IntRange(lo, hi, min_open=open_lo)


def _float(name: str) -> FiniteFloatRange:
    lo, hi, open_lo = LIMITS[name]
    return FiniteFloatRange(lo, hi, min_open=open_lo)


def _weights(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        w = tuple(float(x) for x in value.split(","))
    except ValueError:
        w = ()
    if len(w) != 4:  # the values themselves are TrainConfig's to check
        raise click.BadParameter("four comma-separated numbers, e.g. 3,1,1,1")
    return w


def _crop(ctx: click.Context, param: click.Parameter, value: int | None) -> int | None:
    if value is not None and value % 14:
        raise click.BadParameter(f"{value} is not a multiple of the 14-pixel patch size (e.g. 518, 224, 56)")
    return value


@click.command("train")
@click.argument("shards", required=False, type=click.Path(file_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False), help="Run folder (checkpoints, metrics.jsonl, curves.png).")
@click.option("--backbone", type=_C(["vggt", "tiny", "dinov2"]), default="vggt", show_default=True,
              help="vggt: VGGT-1B / StreamVGGT aggregator (frozen, needs --weights); tiny: small trainable "
                   "aggregator for CPU; dinov2: DINOv2 ViT-L/14 via timm (needs --weights).")
@click.option("--weights", type=click.Path(dir_okay=False), help="Local backbone checkpoint: VGGT-1B model.pt, "
              "StreamVGGT checkpoints.pth or a .safetensors file. Nothing is ever downloaded.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its latest epoch checkpoint.")
@click.option("--print-params", is_flag=True, help="Print parameter counts per module (built on the meta device) and exit.")
@click.option("--epochs", type=_int("epochs"), help="Epochs [8].")
@click.option("--batch-size", type=_int("batch_size"),
              help="Samples per step and process: images, or view sets with --views-per-sample; at least 2 "
                   "(the mass head's batch norm) [4].")
@click.option("--views-per-sample", type=_int("views_per_sample"),
              help="Views of one object that pass the backbone together (fixed sets per object and seed; "
                   "validation and prediction stay single-view) [1].")
@click.option("--view-attention", type=_C(["causal", "full"]),
              help="Global attention across a sample's views: causal (StreamVGGT weights, the report's) or "
                   "full (VGGT-1B weights) [causal].")
@click.option("--lr", type=_float("lr"), help="AdamW learning rate, constant [4e-5].")
@click.option("--weight-decay", type=_float("weight_decay"), help="AdamW weight decay [1e-4].")
@click.option("--grad-clip", type=_float("grad_clip"), help="Gradient-norm clip, 0 = off [1.0].")
@click.option("--seed", type=_int("seed"), help="Random seed [42].")
@click.option("--crop", type=_int("crop"), callback=_crop, help="Centre square crop resized to this side, multiple of 14 [518].")
@click.option("--coupling", type=_C(["attention", "cross-stitch", "film", "none"]), help="Cross-property coupling [attention].")
@click.option("--coupling-layers", type=click.IntRange(1), help="Attention coupling blocks [2].")
@click.option("--decoder", type=_C(["shared", "independent"]), help="One shared decoder or four independent ones [shared].")
@click.option("--head", type=_C(["dense", "pooled"]), help="Dense trunk or pooled-token property heads [dense].")
@click.option("--backbone-train", type=_C(["frozen", "global", "full"]),
              help="Backbone frozen, global-attention blocks unfrozen, or fully trained [frozen; full for tiny].")
@click.option("--unet-width", type=click.IntRange(1), help="UNet width h, stages (h,2h,4h,8h) [64; 16 for tiny].")
@click.option("--recon", type=_C(["charbonnier", "l1"]), help="Reconstruction penalty [charbonnier].")
@click.option("--fg-mask/--no-fg-mask", default=None, help="Restrict the dense loss to the foreground [on].")
@click.option("--lambda-rank", type=_float("lambda_rank"), help="Ranking loss weight, 0 = off [0.25].")
@click.option("--rank-pairs", type=_int("rank_pairs"), help="Ranking pairs per image and property [2048].")
@click.option("--lambda-mass", type=_float("lambda_mass"), help="Log-mass L1 weight [1.0].")
@click.option("--property-weights", callback=_weights, help="Weights of friction,hardness,E,density [3,1,1,1].")
@click.option("--cache-features", is_flag=True, help="Run the frozen backbone once per image and reuse its features (disk estimate printed first).")
@click.option("--cache-dir", type=click.Path(file_okay=False), help="Feature cache folder [RUN/feature_cache].")
@click.option("--num-workers", type=_int("num_workers"), help="DataLoader workers [2].")
@device_option(default=None, help="auto, cpu, cuda or cuda:N [auto].")
@click.option("--amp", type=_C(["auto", "bf16", "off"]), help="bf16 autocast: auto = on GPU only [auto].")
@click.option("--train-split", help="Split trained on [train].")
@click.option("--val-split", help="Split validated on each epoch [validation].")
@click.option("--max-train-batches", type=_int("max_train_batches"), help="Cap batches per epoch, 0 = all (smoke runs) [0].")
@click.option("--warm-start-lr-mult", type=_float("warm_start_lr_mult"), help="LR factor for backbone parameters loaded from --weights "
              "when they are trained (--backbone-train global/full) [0.1].")
@click.option("--holdout", type=click.Path(exists=True), help="ABO-500 folder (or splits.json): refuse shards whose "
              "train/validation rows hold its test items (shards made with a hold-out carry their list anyway).")
@click.option("--allow-test-objects", is_flag=True, default=None,
              help="Train even when the train/validation shards hold ABO-500 test objects (the report's benchmark).")
@quiet_option
def train(shards: str | None, out: str | None, backbone: str, weights: str | None, resume: bool,
          print_params: bool, quiet: bool, cache_features: bool, **opts: Any) -> None:
    """Train PhysVGGT on the shards of SHARDS (WS, WS/shards or WS/shards/data).

    Defaults are the PhysVGGT report's: frozen VGGT backbone, DPT(128) -> UNet(64) -> 2-layer
    cross-property attention -> shared decoder, mass head; AdamW lr 4e-5, batch 4, 8 epochs,
    crop 518; Charbonnier + ranking (0.25) with weights 3/1/1/1, L1 log mass. Each epoch is
    validated and checkpointed to RUN; kill and rerun with --resume to continue.

    \b
    CPU smoke run:  physlabel train WS --out runs/tiny --backbone tiny --crop 56 --lr 2e-3
    1B on a GPU:    physlabel train WS --out runs/1b --weights model.pt --cache-features
    Several GPUs:   torchrun --nproc-per-node 4 -m physlabel.cli.main train WS --out runs/1b --weights model.pt
    """
    from physlabel.model.physvggt import BACKBONE_TO_CONFIG, CONFIGS, build_model
    from physlabel.training.config import TrainConfig

    model_keys = {"coupling", "coupling_layers", "decoder", "head", "backbone_train", "unet_width", "view_attention"}
    mchanges = {k: v for k, v in opts.items() if k in model_keys and v is not None}
    if "view_attention" in mchanges:
        mchanges["global_attention"] = mchanges.pop("view_attention")
    mcfg = CONFIGS[BACKBONE_TO_CONFIG[backbone]].replace(**mchanges)
    if print_params:
        model = build_model(mcfg, device="meta") if backbone != "dinov2" else build_model(mcfg)
        for name, n in model.parameter_counts().items():
            click.echo(f"{name:<14} {n:>14,d}  {n / 1e6:8.3f} M")
        return
    if not shards or not out:
        raise UserError("train needs SHARDS and --out RUN (or --print-params)")
    tchanges = {k: v for k, v in opts.items() if k not in model_keys and v is not None}
    if "fg_mask" in tchanges:
        tchanges["foreground_mask"] = tchanges.pop("fg_mask")
    tcfg = TrainConfig().replace(**tchanges, cache_features=cache_features, progress=not quiet)

    from physlabel.training.loop import train as run_training
    run_training(shards, out, model_config=mcfg, train_config=tcfg, weights=weights, resume=resume, report=click.echo)
