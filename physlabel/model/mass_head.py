"""Global branch: pooled last-layer patch tokens -> log mass (natural log of kg).

BatchNorm (not LayerNorm) on the pooled tokens keeps per-sample magnitude, which the report
finds carries object scale (mass MnRE 0.547 -> 0.605).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


class MassHead(nn.Module):
    """BN -> [Linear -> BN -> GELU -> Dropout] per hidden width -> Linear(., 1).

    At dim_in 2048 and hidden (256, 64): 0.55 M parameters. Input [B, dim_in], output [B].
    """

    def __init__(self, *, dim_in: int, hidden: Sequence[int] = (256, 64), dropout: float = 0.1) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(dim_in)
        layers: list[nn.Module] = []
        prev = dim_in
        for h in hidden:
            layers += [nn.Linear(prev, h), nn.BatchNorm1d(h), nn.GELU(), nn.Dropout(dropout)]
            prev = h
        layers.append(nn.Linear(prev, 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.norm(pooled)).squeeze(-1)


class PooledPropertyHead(nn.Module):
    """Ablation "pooled-token property heads": the same MLP shape predicting the 4 properties
    from pooled tokens; the per-object values are broadcast over the image (no dense trunk).
    Output [B, n_props] in (0, 1)."""

    def __init__(self, *, dim_in: int, hidden: Sequence[int] = (256, 64), n_props: int = 4,
                 dropout: float = 0.1) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim_in)
        layers: list[nn.Module] = []
        prev = dim_in
        for h in hidden:
            layers += [nn.Linear(prev, h), nn.GELU(), nn.Dropout(dropout)]
            prev = h
        layers.append(nn.Linear(prev, n_props))
        self.mlp = nn.Sequential(*layers)

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.mlp(self.norm(pooled)))
