"""DPT feature head: four backbone layers -> one dense feature map at input resolution.

Per layer: LayerNorm, drop the special tokens, 1x1 projection to `out_channels[i]`, plus the
pixel-coordinate embedding (below), resize to 4x, 2x, 1x and 1/2x the patch grid (transposed
convs 4x4/s4 and 2x2/s2, identity, 3x3/s2 conv), 3x3 conv to `features` channels; then
top-down fusion with residual conv units, a final 3x3 conv (feature-only mode, no prediction
conv), a bilinear resize to the image and the coordinate embedding once more. At dim_in 2048,
features 128 and out_channels (256, 512, 1024, 1024) it has 22.83 M parameters, the report's
DPT extractor. This is what VGGT's DPT head computes in feature-only mode with its default
`pos_embed=True` (docs/training.md, "Matching upstream").
"""
from __future__ import annotations

from typing import Sequence

import math

import torch
import torch.nn.functional as F
from torch import nn

POS_EMBED_SCALE = 0.1      # weight of the coordinate embedding added to the features
POS_EMBED_BASE = 100.0     # frequencies base ** (-k / (C/4)), k = 0 .. C/4 - 1


def coordinate_embedding(height: int, width: int, channels: int, *, aspect: float,
                         dtype: torch.dtype, device: torch.device | None = None) -> torch.Tensor:
    """Sine/cosine embedding [channels, height, width] of normalised pixel-centre coordinates.

    u spans the width and v the height of a plane whose diagonal has length 2 and whose
    width/height ratio is `aspect` (the image's, at every level, so coarse and fine maps see
    the same coordinates); the cell centres of a `width` x `height` grid lie at
    +-span * (n - 1) / n. Channels: sin(u f), cos(u f), sin(v f), cos(v f) for C/4
    frequencies each. Angles are taken in float64 and the result rounded to float32, which is
    where VGGT's head computes them.
    """
    if channels % 4:
        raise ValueError(f"the coordinate embedding needs channels divisible by 4, got {channels}")
    diag = math.sqrt(aspect * aspect + 1.0)
    span_u, span_v = aspect / diag, 1.0 / diag
    u = torch.linspace(-span_u * (width - 1) / width, span_u * (width - 1) / width, width, dtype=dtype, device=device)
    v = torch.linspace(-span_v * (height - 1) / height, span_v * (height - 1) / height, height, dtype=dtype,
                       device=device)
    quarter = channels // 4
    freqs = 1.0 / POS_EMBED_BASE ** (torch.arange(quarter, dtype=torch.float64, device=device) / quarter)

    def waves(coord: torch.Tensor) -> torch.Tensor:              # [n] -> [n, C/2]
        ang = coord.double()[:, None] * freqs[None]
        return torch.cat([ang.sin(), ang.cos()], dim=1).float()

    wu, wv = waves(u), waves(v)                                  # [W, C/2], [H, C/2]
    emb = torch.cat([wu[None].expand(height, -1, -1), wv[:, None].expand(-1, width, -1)], dim=-1)
    return emb.permute(2, 0, 1)


def add_coordinate_embedding(x: torch.Tensor, aspect: float) -> torch.Tensor:
    """x [B, C, h, w] + POS_EMBED_SCALE x coordinate_embedding (see above)."""
    emb = coordinate_embedding(x.shape[-2], x.shape[-1], x.shape[1], aspect=aspect, dtype=x.dtype, device=x.device)
    return x + (emb * POS_EMBED_SCALE).to(x.dtype)[None]


class ResidualConvUnit(nn.Module):
    """r + conv(relu(conv(r))) with r = relu(x), 3x3 convs at constant width.

    The skip carries relu(x), not x: the DPT reference applies one in-place ReLU to its input
    first, so its identity path sees the rectified tensor (and outputs differ otherwise).
    """

    def __init__(self, *, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        r = F.relu(x)
        return r + self.conv2(F.relu(self.conv1(r)))


class FusionBlock(nn.Module):
    """Fuse the coarser path with this level's features, refine, upsample, 1x1 mix.

    The coarsest level has nothing to fuse (`has_residual=False`) and so no first unit.
    """

    def __init__(self, *, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features=features) if has_residual else None
        self.resConfUnit2 = ResidualConvUnit(features=features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None,
                size: tuple[int, int] | None = None) -> torch.Tensor:
        if skip is not None and self.resConfUnit1 is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        size = size or (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Scratch(nn.Module):
    """Per-level 3x3 convs to the common width, the fusion blocks and the output conv."""

    def __init__(self, *, out_channels: Sequence[int], features: int) -> None:
        super().__init__()
        for i, ch in enumerate(out_channels, start=1):
            setattr(self, f"layer{i}_rn", nn.Conv2d(ch, features, 3, padding=1, bias=False))
        self.refinenet1 = FusionBlock(features=features)
        self.refinenet2 = FusionBlock(features=features)
        self.refinenet3 = FusionBlock(features=features)
        self.refinenet4 = FusionBlock(features=features, has_residual=False)
        self.output_conv1 = nn.Conv2d(features, features, 3, padding=1)


class DPTFeatureHead(nn.Module):
    """Tokens of 4 layers [B, N, dim_in] on a (gh, gw) patch grid -> features [B, F, H, W].

    `pos_embed=False` drops the coordinate embedding (VGGT's `pos_embed` switch)."""

    def __init__(self, *, dim_in: int, features: int = 128,
                 out_channels: Sequence[int] = (256, 512, 1024, 1024), pos_embed: bool = True) -> None:
        super().__init__()
        if len(out_channels) != 4:
            raise ValueError("the DPT head reads exactly 4 layers")
        self.features, self.pos_embed = features, pos_embed
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, ch, 1) for ch in out_channels)
        c = out_channels
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(c[0], c[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(c[1], c[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(c[3], c[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = Scratch(out_channels=out_channels, features=features)

    def forward(self, layers: Sequence[torch.Tensor], grid: tuple[int, int],
                image_size: tuple[int, int]) -> torch.Tensor:
        """layers: 4 patch-token tensors [B, gh*gw, dim_in] (special tokens already dropped)."""
        gh, gw = grid
        aspect = image_size[1] / image_size[0]
        levels = []
        for i, tokens in enumerate(layers):
            x = self.norm(tokens).transpose(1, 2).reshape(tokens.shape[0], -1, gh, gw)
            x = self.projects[i](x)
            if self.pos_embed:
                x = add_coordinate_embedding(x, aspect)
            x = self.resize_layers[i](x)
            levels.append(getattr(self.scratch, f"layer{i + 1}_rn")(x))
        l1, l2, l3, l4 = levels
        s = self.scratch
        path = s.refinenet4(l4, size=l3.shape[-2:])
        path = s.refinenet3(path, l3, size=l2.shape[-2:])
        path = s.refinenet2(path, l2, size=l1.shape[-2:])
        path = s.refinenet1(path, l1)
        out = s.output_conv1(path)
        # Bilinear to the exact input size: the grid at 4x is not always the image size / 3.5.
        out = F.interpolate(out, size=image_size, mode="bilinear", align_corners=True)
        return add_coordinate_embedding(out, aspect) if self.pos_embed else out
