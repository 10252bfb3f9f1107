"""Cross-property coupling at the UNet bottleneck (the report's CPC module) and its ablations.

All variants map a bottleneck B [N, C, h, w] to one bottleneck per property B_c, and all start
as the identity (B_c = B) so that training begins from the uncoupled model:

- `AttentionCoupling` (default, 2 layers): a `dim`-d token per property per location,
  z_c = A_c(B) + e_c, two pre-norm transformer blocks attending across the 4 properties
  (never across locations, so cost is linear in resolution), B_c = B + O_c(z_c) with O_c
  zero-initialised. 0.92 M parameters at C 512, dim 128.
- `CrossStitchCoupling`: the same property tokens mixed by a learned 4x4 matrix (identity init).
- `FiLMCoupling`: B_c = B * (1 + gamma_c) + beta_c, gamma/beta from the pooled bottleneck
  (zero init).
- `NoCoupling`: B_c = B (the very same tensor, so the shared decoder runs once).
"""
from __future__ import annotations

import torch
from torch import nn

from physlabel.model.layers import Block


class _PropertyTokens(nn.Module):
    """A_c projections (as one Linear to n_props*dim) and zero-initialised O_c back-projections."""

    def __init__(self, *, channels: int, dim: int, n_props: int) -> None:
        super().__init__()
        self.n_props, self.dim = n_props, dim
        self.inp = nn.Linear(channels, n_props * dim)
        self.out_weight = nn.Parameter(torch.zeros(n_props, dim, channels))
        self.out_bias = nn.Parameter(torch.zeros(n_props, channels))

    def tokens(self, b: torch.Tensor) -> torch.Tensor:
        """[N, C, h, w] -> [N*h*w, n_props, dim]."""
        flat = b.permute(0, 2, 3, 1).reshape(-1, b.shape[1])
        return self.inp(flat).reshape(-1, self.n_props, self.dim)

    def back(self, z: torch.Tensor, b: torch.Tensor) -> list[torch.Tensor]:
        """[N*h*w, n_props, dim] -> n_props tensors B + O_c(z_c), each [N, C, h, w]."""
        n, c, h, w = b.shape
        delta = torch.einsum("lpd,pdc->lpc", z, self.out_weight) + self.out_bias
        delta = delta.reshape(n, h, w, self.n_props, c).permute(3, 0, 4, 1, 2)
        return [b + delta[i] for i in range(self.n_props)]


class AttentionCoupling(nn.Module):
    """Transformer across property tokens at each bottleneck location."""

    def __init__(self, *, channels: int, dim: int = 128, n_props: int = 4, layers: int = 2,
                 num_heads: int = 4, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.proj = _PropertyTokens(channels=channels, dim=dim, n_props=n_props)
        self.embed = nn.Parameter(torch.zeros(1, n_props, dim))
        if not self.embed.is_meta:
            nn.init.normal_(self.embed, std=0.02)
        self.blocks = nn.ModuleList(Block(dim=dim, num_heads=num_heads, mlp_ratio=mlp_ratio, norm_eps=1e-6)
                                    for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, b: torch.Tensor) -> list[torch.Tensor]:
        z = self.proj.tokens(b) + self.embed
        for blk in self.blocks:
            z = blk(z)
        return self.proj.back(self.norm(z), b)


class CrossStitchCoupling(nn.Module):
    """Linear mixing of property tokens by a learned n_props x n_props matrix."""

    def __init__(self, *, channels: int, dim: int = 128, n_props: int = 4) -> None:
        super().__init__()
        self.proj = _PropertyTokens(channels=channels, dim=dim, n_props=n_props)
        self.mix = nn.Parameter(torch.eye(n_props))

    def forward(self, b: torch.Tensor) -> list[torch.Tensor]:
        z = torch.einsum("pq,lqd->lpd", self.mix, self.proj.tokens(b))
        return self.proj.back(z, b)


class FiLMCoupling(nn.Module):
    """Per-property feature-wise affine modulation conditioned on the pooled bottleneck."""

    def __init__(self, *, channels: int, n_props: int = 4) -> None:
        super().__init__()
        self.n_props = n_props
        self.film = nn.Linear(channels, n_props * 2 * channels)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(self, b: torch.Tensor) -> list[torch.Tensor]:
        n, c = b.shape[:2]
        gb = self.film(b.mean(dim=(2, 3))).reshape(n, self.n_props, 2, c, 1, 1)
        return [b * (1 + gb[:, i, 0]) + gb[:, i, 1] for i in range(self.n_props)]


class NoCoupling(nn.Module):
    """Ablation "coupling off": every property decodes the same bottleneck."""

    def __init__(self, *, n_props: int = 4) -> None:
        super().__init__()
        self.n_props = n_props

    def forward(self, b: torch.Tensor) -> list[torch.Tensor]:
        return [b] * self.n_props


def build_coupling(kind: str, *, channels: int, dim: int, n_props: int, layers: int, num_heads: int) -> nn.Module:
    """kind: 'attention' | 'cross-stitch' | 'film' | 'none'."""
    if kind == "attention":
        return AttentionCoupling(channels=channels, dim=dim, n_props=n_props, layers=layers, num_heads=num_heads)
    if kind == "cross-stitch":
        return CrossStitchCoupling(channels=channels, dim=dim, n_props=n_props)
    if kind == "film":
        return FiLMCoupling(channels=channels, n_props=n_props)
    if kind == "none":
        return NoCoupling(n_props=n_props)
    raise ValueError(f"unknown coupling {kind!r} (attention, cross-stitch, film, none)")
