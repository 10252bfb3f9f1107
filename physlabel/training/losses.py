"""The report's objective: masked Charbonnier + pairwise ranking per property, L1 on log mass.

L = sum_c lambda_c (L_rec_c + lambda_rank L_rank_c) + lambda_mass |l_hat - ln M|.
All dense terms work in the normalised (0, 1) target space. Invalid pixels (NaN targets,
unlabelled foreground) never contribute; with the foreground mask off the background counts
with target 0; samples without a mass contribute only to the dense terms.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from physlabel.training.config import TrainConfig


def valid_targets(target: torch.Tensor, fg: torch.Tensor, *, foreground_mask: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(targets with NaN replaced, valid mask), both [B, 4, H, W]. fg: [B, H, W] bool."""
    fg4 = fg[:, None].expand_as(target)
    if not foreground_mask:
        target = torch.where(fg4, target, torch.zeros_like(target))  # background: target 0
    valid = torch.isfinite(target)
    if foreground_mask:
        valid = valid & fg4
    return torch.where(valid, target, torch.zeros_like(target)), valid


def reconstruction_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, *,
                        kind: str = "charbonnier", eps: float = 1e-3) -> torch.Tensor:
    """Mean penalty over the valid pixels of the batch, per property -> [4]."""
    diff = pred.float() - target
    if kind == "charbonnier":
        pen = torch.sqrt(diff * diff + eps * eps)
    elif kind == "l1":
        pen = diff.abs()
    else:
        raise ValueError(f"unknown reconstruction loss {kind!r} (charbonnier, l1)")
    w = valid.float()
    return (pen * w).sum(dim=(0, 2, 3)) / w.sum(dim=(0, 2, 3)).clamp(min=1.0)


def ranking_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, *, pairs: int = 2048,
                 tau: float = 0.1, gamma: float = 0.0, eps: float = 0.02,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """Pairwise ranking over `pairs` random valid pixel pairs per image and property -> [4].

    Pairs with |y_i - y_j| <= eps are dropped (ambiguous); the rest give
    softplus(-(s_ij (p_i - p_j) - gamma) / tau), averaged over the retained pairs of the batch.
    A property with no retained pair contributes 0.
    """
    b, c, h, w = pred.shape
    p = pred.float().reshape(b, c, h * w)
    y = target.reshape(b, c, h * w)
    v = valid.reshape(b, c, h * w)
    n = v.sum(-1, keepdim=True)                                        # [B, C, 1]
    # Valid pixel indices first (stable sort of "is invalid"), then sample ranks below n.
    order = torch.argsort((~v).to(torch.int8), dim=-1, stable=True)
    u = torch.rand((2, b, c, pairs), device=pred.device, generator=generator)
    ranks = (u * n[None]).long().clamp(max=h * w - 1)
    idx_i, idx_j = order.gather(-1, ranks[0]), order.gather(-1, ranks[1])
    yi, yj = y.gather(-1, idx_i), y.gather(-1, idx_j)
    pi, pj = p.gather(-1, idx_i), p.gather(-1, idx_j)
    keep = ((yi - yj).abs() > eps) & (n > 1)
    s = torch.sign(yi - yj)
    loss = F.softplus(-(s * (pi - pj) - gamma) / tau)
    kf = keep.float()
    return (loss * kf).sum(dim=(0, 2)) / kf.sum(dim=(0, 2)).clamp(min=1.0)


def mass_loss(pred_log_mass: torch.Tensor, log_mass: torch.Tensor) -> torch.Tensor:
    """L1 on ln mass over the samples that have one (NaN = none); 0 when none has."""
    has = torch.isfinite(log_mass)
    if not bool(has.any()):
        return pred_log_mass.sum() * 0.0  # keeps the graph (DDP needs every head used)
    return (pred_log_mass.float()[has] - log_mass[has]).abs().mean()


def total_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], cfg: TrainConfig,
               generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The training objective and its parts (for the log)."""
    target, valid = valid_targets(batch["target"], batch["fg"], foreground_mask=cfg.foreground_mask)
    pred = out["maps"]
    rec = reconstruction_loss(pred, target, valid, kind=cfg.recon, eps=cfg.charbonnier_eps)
    weights = torch.tensor(cfg.property_weights, device=pred.device, dtype=torch.float32)
    dense = (weights * rec).sum()
    parts = {"rec": float(rec.detach().sum())}
    if cfg.lambda_rank > 0:
        rank = ranking_loss(pred, target, valid, pairs=cfg.rank_pairs, tau=cfg.rank_tau, gamma=cfg.rank_gamma,
                            eps=cfg.rank_eps, generator=generator)
        dense = dense + cfg.lambda_rank * (weights * rank).sum()
        parts["rank"] = float(rank.detach().sum())
    mass = mass_loss(out["log_mass"], batch["log_mass"])
    parts["mass"] = float(mass.detach())
    loss = dense + cfg.lambda_mass * mass
    parts["dense"] = float(dense.detach())
    parts["loss"] = float(loss.detach())
    return loss, parts
