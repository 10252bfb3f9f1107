"""DPT feature head: four backbone layers -> one dense feature map at input resolution.

Per layer: LayerNorm, drop the special tokens, 1x1 projection to `out_channels[i]`, resize to
4x, 2x, 1x and 1/2x the patch grid (transposed convs 4x4/s4 and 2x2/s2, identity, 3x3/s2
conv), 3x3 conv to `features` channels; then top-down fusion with residual conv units and a
final 3x3 conv (feature-only mode, no prediction conv). At dim_in 2048, features 128 and
out_channels (256, 512, 1024, 1024) it has 22.83 M parameters, the report's DPT extractor.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class ResidualConvUnit(nn.Module):
    """x + conv(relu(conv(relu(x)))) with 3x3 convs at constant width."""

    def __init__(self, *, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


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
    """Tokens of 4 layers [B, N, dim_in] on a (gh, gw) patch grid -> features [B, F, H, W]."""

    def __init__(self, *, dim_in: int, features: int = 128,
                 out_channels: Sequence[int] = (256, 512, 1024, 1024)) -> None:
        super().__init__()
        if len(out_channels) != 4:
            raise ValueError("the DPT head reads exactly 4 layers")
        self.features = features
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
        levels = []
        for i, tokens in enumerate(layers):
            x = self.norm(tokens).transpose(1, 2).reshape(tokens.shape[0], -1, gh, gw)
            x = self.resize_layers[i](self.projects[i](x))
            levels.append(getattr(self.scratch, f"layer{i + 1}_rn")(x))
        l1, l2, l3, l4 = levels
        s = self.scratch
        path = s.refinenet4(l4, size=l3.shape[-2:])
        path = s.refinenet3(path, l3, size=l2.shape[-2:])
        path = s.refinenet2(path, l2, size=l1.shape[-2:])
        path = s.refinenet1(path, l1)
        out = s.output_conv1(path)
        # Bilinear to the exact input size: the grid at 4x is not always the image size / 3.5.
        return F.interpolate(out, size=image_size, mode="bilinear", align_corners=True)
