"""VGGT-architecture aggregator (frame/global alternating attention over DINOv2 patch tokens).

Written from the architecture description in the VGGT paper; only the parameter *names* and
shapes follow the published checkpoints, so the `aggregator.` sub-dict of the official
VGGT-1B `model.pt` or of StreamVGGT `checkpoints.pth` (1210 tensors) loads with
``strict=True``. The two differ only in global attention: VGGT's is full (every frame sees
every frame), StreamVGGT's is causal (frame i sees frames <= i); `global_attention` picks one.
For a single frame both compute the same function.

Numerics follow upstream to float32 rounding (checked against facebookresearch/vggt and
wzzheng/StreamVGGT, docs/training.md "Matching upstream"; pinned by tests/test_vggt_numerics.py).

Shapes: images [B, S, 3, H, W] in [0, 1], H and W multiples of `patch_size` (pixels).
Output: one tensor [B, S, P, 2*embed_dim] per depth, P = 5 + (H/14)(W/14) special+patch tokens.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from physlabel.model.layers import Block

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PatchEmbed(nn.Module):
    """Non-overlapping patch projection: [B, 3, H, W] -> [B, (H/p)(W/p), dim]."""

    def __init__(self, *, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2(nn.Module):
    """DINOv2-style ViT with register tokens (ViT-L/14 reg4 at the 1B defaults).

    Parameter names: cls_token, pos_embed, register_tokens, mask_token,
    patch_embed.proj.*, blocks.N.*, norm.* — those of DINOv2 as embedded in VGGT.
    `pos_embed` covers a square grid of `img_size / patch_size` patches plus the class token
    and is resized bicubically, with antialiasing, straight to other grids (no scale-factor
    offset): the resize DINOv2 was used with in VGGT; without antialiasing a grid smaller than
    the trained one gets other position embeddings.
    """

    def __init__(self, *, dim: int, depth: int, num_heads: int, patch_size: int = 14,
                 img_size: int = 518, num_register_tokens: int = 4, mlp_ratio: float = 4.0,
                 init_values: float = 1e-5) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        n_patches = (img_size // patch_size) ** 2
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, n_patches + 1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, dim))
        # Unused at inference (masked-image pretraining token) but part of the checkpoint.
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.patch_embed = PatchEmbed(patch_size=patch_size, dim=dim)
        self.blocks = nn.ModuleList(
            Block(dim=dim, num_heads=num_heads, mlp_ratio=mlp_ratio, init_values=init_values, norm_eps=1e-6)
            for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        if not self.pos_embed.is_meta:
            nn.init.trunc_normal_(self.pos_embed, std=0.02)
            nn.init.normal_(self.cls_token, std=1e-6)
            nn.init.normal_(self.register_tokens, std=1e-6)

    def _pos_embed(self, gh: int, gw: int) -> torch.Tensor:
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        side = int(math.isqrt(patch_pos.shape[1]))
        if (gh, gw) == (side, side):
            return self.pos_embed
        grid = patch_pos.reshape(1, side, side, -1).permute(0, 3, 1, 2).float()
        grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", align_corners=False, antialias=True)
        grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1).to(patch_pos.dtype)
        return torch.cat([cls_pos, grid], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised patch tokens [B, (H/p)(W/p), dim] of ImageNet-normalised images [B, 3, H, W]."""
        b, _, h, w = x.shape
        gh, gw = h // self.patch_size, w // self.patch_size
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1) + self._pos_embed(gh, gw)
        tokens = torch.cat([tokens[:, :1], self.register_tokens.expand(b, -1, -1), tokens[:, 1:]], dim=1)
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.norm(tokens)[:, 1 + self.num_register_tokens:]


class Rope2D(nn.Module):
    """2-D rotary embedding: first half of each head's channels rotates with the row, second half
    with the column; frequencies `base ** (-2i/d)`. Holds no parameters."""

    def __init__(self, *, base: float = 100.0) -> None:
        super().__init__()
        self.base = base

    def _rotate(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        d = x.shape[-1]
        inv = 1.0 / (self.base ** (torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d))
        ang = pos.float()[:, None, :, None] * inv            # [B, 1, N, d/2]
        ang = torch.cat([ang, ang], dim=-1)
        x1, x2 = x.chunk(2, dim=-1)
        rot = torch.cat([-x2, x1], dim=-1)
        return (x.float() * ang.cos() + rot.float() * ang.sin()).to(x.dtype)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """x [B, heads, N, head_dim], pos [B, N, 2] (row, col) integer positions."""
        xy, xx = x.chunk(2, dim=-1)
        return torch.cat([self._rotate(xy, pos[..., 0]), self._rotate(xx, pos[..., 1])], dim=-1)


class Aggregator(nn.Module):
    """Alternating frame / global attention over per-frame DINOv2 patch tokens.

    Defaults are VGGT-1B: embed_dim 1024, depth 24, 16 heads, a ViT-L/14 reg4 patch embed.
    The same class at small width/depth is the project's CPU `tiny` backbone.
    `global_attention`: "full" (VGGT) or "causal" (StreamVGGT: frame i attends to frames <= i).
    """

    GLOBAL_ATTENTION = ("full", "causal")

    patch_start_idx = 5  # 1 camera + 4 register tokens precede the patch tokens of every frame

    def __init__(self, *, embed_dim: int = 1024, depth: int = 24, num_heads: int = 16,
                 mlp_ratio: float = 4.0, patch_size: int = 14, img_size: int = 518,
                 patch_embed_depth: int = 24, patch_embed_heads: int = 16,
                 num_register_tokens: int = 4, rope_freq: float = 100.0,
                 init_values: float = 0.01, global_attention: str = "full") -> None:
        super().__init__()
        if num_register_tokens + 1 != self.patch_start_idx:
            raise ValueError("the VGGT token layout needs exactly 4 register tokens")
        if global_attention not in self.GLOBAL_ATTENTION:
            raise ValueError(f"unknown global_attention {global_attention!r} (full, causal)")
        self.global_attention = global_attention
        self.embed_dim, self.depth, self.patch_size = embed_dim, depth, patch_size
        self.patch_embed = DinoV2(dim=embed_dim, depth=patch_embed_depth, num_heads=patch_embed_heads,
                                  patch_size=patch_size, img_size=img_size, mlp_ratio=mlp_ratio,
                                  num_register_tokens=num_register_tokens)
        self.rope = Rope2D(base=rope_freq)

        def make() -> nn.ModuleList:
            return nn.ModuleList(
                Block(dim=embed_dim, num_heads=num_heads, mlp_ratio=mlp_ratio, qk_norm=True,
                      init_values=init_values, rope=self.rope) for _ in range(depth))
        self.frame_blocks = make()
        self.global_blocks = make()
        # Index 0: the first frame (the reference view); index 1: every other frame.
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, embed_dim))
        self.register_token = nn.Parameter(torch.zeros(1, 2, num_register_tokens, embed_dim))
        if not self.camera_token.is_meta:
            nn.init.normal_(self.camera_token, std=1e-6)
            nn.init.normal_(self.register_token, std=1e-6)

    @property
    def out_dim(self) -> int:
        """Channels of each output layer: frame and global outputs concatenated."""
        return 2 * self.embed_dim

    def _special(self, token: torch.Tensor, b: int, s: int) -> torch.Tensor:
        first = token[:, :1].expand(b, 1, -1, -1)
        rest = token[:, 1:].expand(b, s - 1, -1, -1)
        return torch.cat([first, rest], dim=1).reshape(b * s, token.shape[2], -1)

    def forward(self, images: torch.Tensor, *, layers: Sequence[int] | None = None) -> list[torch.Tensor]:
        """Aggregated tokens [B, S, P, 2*embed_dim] for each requested depth index (all by default).

        Stops after the deepest requested layer, so asking for early layers saves compute.
        """
        if images.dim() == 4:
            images = images[:, None]
        b, s, _, h, w = images.shape
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {self.patch_size}")
        wanted = list(range(self.depth)) if layers is None else sorted(set(int(i) for i in layers))
        # Constants built here, not buffers: the checkpoints carry none, and a model built on
        # the meta device and filled with load_state_dict(assign=True) would keep meta buffers.
        mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        x = (images.reshape(b * s, 3, h, w) - mean) / std
        patches = self.patch_embed(x)                                     # [B*S, N, C]
        tokens = torch.cat([self._special(self.camera_token, b, s),
                            self._special(self.register_token, b, s), patches], dim=1)
        p, c = tokens.shape[1], tokens.shape[2]
        gh, gw = h // self.patch_size, w // self.patch_size
        rows = torch.arange(gh, device=images.device).repeat_interleave(gw)
        cols = torch.arange(gw, device=images.device).repeat(gh)
        pos = torch.stack([rows, cols], dim=-1) + 1                       # patch positions start at 1
        pos = torch.cat([torch.zeros(self.patch_start_idx, 2, dtype=pos.dtype, device=pos.device), pos])
        frame_pos = pos[None].expand(b * s, -1, -1)
        global_pos = pos[None].expand(b, -1, -1).reshape(b, 1, p, 2).expand(b, s, p, 2).reshape(b, s * p, 2)
        mask = None
        if self.global_attention == "causal" and s > 1:
            frame = torch.arange(s, device=images.device).repeat_interleave(p)
            mask = frame[:, None] >= frame[None, :]                        # query frame >= key frame
        outputs: list[torch.Tensor] = []
        for i in range(wanted[-1] + 1):
            tokens = self.frame_blocks[i](tokens.reshape(b * s, p, c), frame_pos)
            frame_out = tokens.reshape(b, s, p, c)
            tokens = self.global_blocks[i](tokens.reshape(b, s * p, c), global_pos, mask)
            global_out = tokens.reshape(b, s, p, c)
            if i in wanted:
                outputs.append(torch.cat([frame_out, global_out], dim=-1))
        return outputs
