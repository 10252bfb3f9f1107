"""Transformer building blocks shared by the DINOv2 patch embed, the aggregator and the coupling.

Attribute names (`norm1`, `attn.qkv`, `attn.q_norm`, `attn.k_norm`, `attn.proj`, `ls1.gamma`,
`norm2`, `mlp.fc1`, `mlp.fc2`, `ls2.gamma`) follow the published VGGT / DINOv2 checkpoints so
their state dicts load with ``strict=True``. The code is written from the architecture
description, not copied.
"""
from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn


class Mlp(nn.Module):
    """Two-layer perceptron with GELU: dim -> hidden -> dim."""

    def __init__(self, *, dim: int, hidden: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class LayerScale(nn.Module):
    """Per-channel residual scale `gamma`, initialised small so deep stacks start near identity."""

    def __init__(self, *, dim: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Attention(nn.Module):
    """Multi-head self-attention with optional per-head QK LayerNorm and rotary positions.

    `rope` is a callable (q_or_k [B, heads, N, head_dim], positions [B, N, 2]) -> same shape;
    it is applied after the QK norm, as in VGGT. `mask` (bool, True = may attend) restricts
    which keys each query sees (StreamVGGT's causal global attention).
    """

    def __init__(self, *, dim: int, num_heads: int, qkv_bias: bool = True, qk_norm: bool = False,
                 rope: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x)).

    `init_values=None` drops the layer scale (used by the small coupling transformer).
    `norm_eps` is that of norm1/norm2: VGGT's frame and global blocks use the PyTorch default
    1e-5, the DINOv2 blocks inside its patch embed 1e-6 (features differ beyond 1e-5 otherwise).
    """

    def __init__(self, *, dim: int, num_heads: int, mlp_ratio: float = 4.0, qkv_bias: bool = True,
                 qk_norm: bool = False, init_values: float | None = None, dropout: float = 0.0,
                 norm_eps: float = 1e-5,
                 rope: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim=dim, num_heads=num_heads, qkv_bias=qkv_bias, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim=dim, init_value=init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim=dim, hidden=int(dim * mlp_ratio), dropout=dropout)
        self.ls2 = LayerScale(dim=dim, init_value=init_values) if init_values else nn.Identity()

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos, mask))
        return x + self.ls2(self.mlp(self.norm2(x)))


def count_parameters(module: nn.Module, *, trainable_only: bool = False) -> int:
    """Number of scalar parameters (works on the meta device: uses shapes only)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
