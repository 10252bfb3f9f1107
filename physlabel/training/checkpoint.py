"""Checkpoints (safetensors + JSON), backbone weight loading, and `load_model` for the predictor.

Run folder layout (RUN = --out):

    RUN/config.json                       model + train config, normalisation, backbone source
    RUN/checkpoints/epoch-0003/model.safetensors   model weights (see below)
    RUN/checkpoints/epoch-0003/optimizer.pt        AdamW state (torch.save; loaded weights_only)
    RUN/checkpoints/epoch-0003/state.json          epoch, step, metrics, baseline constants
    RUN/checkpoints/latest                         text: name of the newest epoch folder
    RUN/checkpoints/best                           text: epoch folder with the lowest val loss
    RUN/metrics.jsonl, RUN/curves.png, RUN/feature_cache/ (with --cache-features)

An epoch folder is written under a temporary name and renamed, then `latest` is replaced
atomically, so a run killed at any moment resumes from a complete epoch. Only `latest` and
`best` are kept. model.safetensors omits the backbone when it was frozen and loaded from
--weights (3.6 GB for VGGT-1B): config.json names that file and load_model reads it again.
"""
from __future__ import annotations

import json
import logging
import os
import pickle
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from physlabel.errors import UserError
from physlabel.model.physvggt import ModelConfig, PhysVGGT

log = logging.getLogger(__name__)
FORMAT = "physlabel-physvggt/1"


def _load_safetensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path))
    except Exception as exc:  # safetensors' own SafetensorError on a cut-off or foreign file
        raise UserError(f"{path} cannot be read ({type(exc).__name__}: {exc}); retrain or restore the file") from None


def _load_torch(path: Path, *, mmap: bool = False) -> Any:
    """torch.load with weights_only=True; a file it refuses (a pickle of code, a cut-off
    archive) is one line naming the file, never loaded another way."""
    try:
        try:
            return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
        except RuntimeError:
            if not mmap:
                raise
            return torch.load(path, map_location="cpu", weights_only=True)  # old non-zip format cannot be memory-mapped
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise UserError(f"{path} cannot be loaded as plain tensors ({first}); retrain or restore the file") from None


def read_state_json(ck_dir: Path) -> dict[str, Any]:
    """An epoch folder's state.json: {epoch, step, history, ...}."""
    path = ck_dir / "state.json"
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path} cannot be read ({exc}); retrain or restore the file") from None
    if not isinstance(state, dict) or not isinstance(state.get("epoch"), int):
        raise UserError(f"{path} is not an epoch's state (no epoch number); retrain or restore the file")
    return state


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """safetensors or a torch pickle read with weights_only=True (never arbitrary objects)."""
    if not path.is_file():
        raise UserError(f"weights file not found: {path}")
    if path.suffix == ".safetensors":
        return _load_safetensors(path)
    obj = _load_torch(path, mmap=True)
    for key in ("model", "state_dict", "module"):  # common wrappers around a state dict
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise UserError(f"{path} does not hold a state dict")
    return obj


def extract_aggregator_state(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The `aggregator.` sub-dict of a full VGGT/StreamVGGT state dict (or the dict itself when
    it already is an aggregator state dict); a DDP `module.` prefix is dropped."""
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}
    sub = {k[len("aggregator."):]: v for k, v in sd.items() if k.startswith("aggregator.")}
    return sub or sd


def load_backbone_weights(model: PhysVGGT, path: str | Path) -> None:
    """Load a local backbone checkpoint into model.backbone with strict=True.

    vggt: VGGT-1B `model.pt` or StreamVGGT `checkpoints.pth` (or a safetensors copy);
    dinov2: a timm DINOv2 state dict. Mismatches are a UserError listing a few names.
    """
    path = Path(path)
    sd = _read_state_dict(path)
    if model.config.backbone == "vggt":
        target: nn.Module = model.backbone.aggregator
        sd = extract_aggregator_state(sd)
    else:
        target = model.backbone.vit
        sd = {(k[len("model."):] if k.startswith("model.") else k): v for k, v in sd.items()}
    try:
        target.load_state_dict(sd, strict=True)
    except RuntimeError as exc:
        own = set(target.state_dict())
        missing, unexpected = sorted(own - set(sd)), sorted(set(sd) - own)
        raise UserError(f"{path} does not fit the {model.config.name} backbone: {len(missing)} missing "
                        f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]}); "
                        f"{str(exc).splitlines()[0][:120]}") from None
    log.info("loaded %d backbone tensors from %s", len(sd), path)


def write_run_config(run_dir: Path, config: dict[str, Any]) -> None:
    tmp = run_dir / "config.json.tmp"
    tmp.write_text(json.dumps({"format": FORMAT, **config}, indent=2))
    os.replace(tmp, run_dir / "config.json")


def read_run_config(run_dir: str | Path) -> dict[str, Any]:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise UserError(f"not a training run (no config.json): {run_dir}")
    try:
        cfg = json.loads(path.read_text())
    except ValueError as exc:
        raise UserError(f"{path} is not JSON ({exc}); retrain or restore the file") from None
    if not isinstance(cfg, dict):
        raise UserError(f"{path} holds a JSON {type(cfg).__name__}, not a training run's settings")
    if cfg.get("format") != FORMAT:
        raise UserError(f"{path}: unknown checkpoint format {cfg.get('format')!r}")
    missing = [k for k in ("model", "train", "normalisation") if not isinstance(cfg.get(k), dict)]
    if missing:
        raise UserError(f"{path} has no {missing[0]} settings; retrain or restore the file")
    return cfg


def _state_for_checkpoint(model: PhysVGGT, *, include_backbone: bool) -> dict[str, torch.Tensor]:
    sd = model.state_dict()
    if not include_backbone:
        sd = {k: v for k, v in sd.items() if not k.startswith("backbone.")}
    return {k: v.detach().contiguous().cpu() for k, v in sd.items()}


def save_checkpoint(run_dir: Path, *, model: PhysVGGT, optimizer: torch.optim.Optimizer, epoch: int,
                    state: dict[str, Any], include_backbone: bool, is_best: bool) -> Path:
    """Write RUN/checkpoints/epoch-NNNN atomically, point `latest` (and `best`) at it, prune."""
    ck = run_dir / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    name = f"epoch-{epoch:04d}"
    tmp, final = ck / f".{name}.tmp", ck / name
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    save_file(_state_for_checkpoint(model, include_backbone=include_backbone), str(tmp / "model.safetensors"))
    torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
    (tmp / "state.json").write_text(json.dumps({"epoch": epoch, **state}, indent=2))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    for pointer in (["latest", "best"] if is_best else ["latest"]):
        (ck / f"{pointer}.tmp").write_text(name)
        os.replace(ck / f"{pointer}.tmp", ck / pointer)
    keep = {_pointer(ck, "latest"), _pointer(ck, "best")}
    for d in ck.glob("epoch-*"):
        if d.name not in keep:
            shutil.rmtree(d, ignore_errors=True)
    return final


def _pointer(ck: Path, which: str) -> str | None:
    p = ck / which
    return p.read_text().strip() if p.is_file() else None


def checkpoint_dir(run_dir: str | Path, which: str = "latest") -> Path | None:
    """The epoch folder `latest` or `best` points at (falls back to latest), or None."""
    ck = Path(run_dir) / "checkpoints"
    name = _pointer(ck, which) or _pointer(ck, "latest")
    return ck / name if name and (ck / name / "state.json").is_file() else None


def load_training_state(model: PhysVGGT, optimizer: torch.optim.Optimizer | None, ck_dir: Path) -> dict[str, Any]:
    """Restore weights (+ optimizer) from an epoch folder; returns its state.json."""
    sd = _load_safetensors(ck_dir / "model.safetensors")
    missing, unexpected = model.load_state_dict(sd, strict=False)
    # Only a backbone that was left out on purpose may be missing.
    bad = [k for k in missing if not k.startswith("backbone.")] + list(unexpected)
    if bad:
        raise UserError(f"{ck_dir}: checkpoint does not match the model ({bad[:3]} ...)")
    if optimizer is not None:
        optimizer.load_state_dict(_load_torch(ck_dir / "optimizer.pt"))
    return read_state_json(ck_dir)


def load_model(run_dir: str | Path, device: str | torch.device = "cpu", *, which: str = "best",
               weights: str | Path | None = None) -> tuple[PhysVGGT, dict[str, Any], dict[str, Any]]:
    """(model in eval mode on `device`, RUN/config.json as a dict, normalisation dict).

    `which`: 'best' (lowest validation loss; falls back to latest) or 'latest'. `weights`
    overrides the backbone file recorded at training time (when it was not checkpointed).
    Predictions: model(images [B,3,H,W] in [0,1]) -> maps in (0,1), see normalise.denormalise_maps.
    """
    cfg = read_run_config(run_dir)
    ck = checkpoint_dir(run_dir, which)
    if ck is None:
        raise UserError(f"no finished epoch checkpoint under {Path(run_dir) / 'checkpoints'}")
    model = PhysVGGT(config=ModelConfig.from_dict(cfg["model"]))
    if not cfg.get("backbone_in_checkpoint", True):
        src = weights or cfg.get("backbone_weights")
        if not src:
            raise UserError("the checkpoint has no backbone and no backbone weights file is recorded; pass weights=")
        load_backbone_weights(model, src)
    load_training_state(model, None, ck)
    return model.to(device).eval(), cfg, cfg["normalisation"]
