"""Decoders: bilinear upsampling + skip fusion back to input resolution, then per-property heads.

`SharedDecoder` is the report's default: one trunk (weights shared by the four properties)
decodes each property's coupled bottleneck, followed by a 3x3 conv + sigmoid per property.
`IndependentDecoders` is the ablation with four full decoders (about 4x the parameters).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from physlabel.model.unet import DoubleConv


class UpStage(nn.Module):
    """Upsample to the skip's size (bilinear, so any input size works), concat, double conv."""

    def __init__(self, *, in_ch: int, skip_ch: int, out_ch: int, dropout: float) -> None:
        super().__init__()
        self.conv = DoubleConv(in_ch=in_ch + skip_ch, out_ch=out_ch)
        self.drop = nn.Dropout2d(dropout)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.drop(self.conv(torch.cat([x, skip], dim=1)))


class DecoderTrunk(nn.Module):
    """Bottleneck 8h + skips (h, 2h, 4h) -> features [*, h, H, W]."""

    def __init__(self, *, width: int, dropout: float) -> None:
        super().__init__()
        h = width
        self.ups = nn.ModuleList([
            UpStage(in_ch=8 * h, skip_ch=4 * h, out_ch=4 * h, dropout=dropout),
            UpStage(in_ch=4 * h, skip_ch=2 * h, out_ch=2 * h, dropout=dropout),
            UpStage(in_ch=2 * h, skip_ch=h, out_ch=h, dropout=dropout),
        ])

    def forward(self, bottleneck: torch.Tensor, skips: Sequence[torch.Tensor]) -> torch.Tensor:
        x = bottleneck
        for up, skip in zip(self.ups, reversed(list(skips))):
            x = up(x, skip)
        return x


class SharedDecoder(nn.Module):
    """One trunk for all properties + a 3x3 head per property; output [B, n_props, H, W] in (0, 1).

    When all bottlenecks are the same tensor (no coupling) the trunk runs once.
    """

    def __init__(self, *, width: int, n_props: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        self.n_props = n_props
        self.trunk = DecoderTrunk(width=width, dropout=dropout)
        self.heads = nn.ModuleList(nn.Conv2d(width, 1, 3, padding=1) for _ in range(n_props))

    def forward(self, bottlenecks: Sequence[torch.Tensor], skips: Sequence[torch.Tensor]) -> torch.Tensor:
        b = bottlenecks[0].shape[0]
        if all(t is bottlenecks[0] for t in bottlenecks):
            feats = [self.trunk(bottlenecks[0], skips)] * self.n_props
        else:
            # Decode the properties as one batch: same weights, 4x the batch.
            stacked = torch.cat(list(bottlenecks), dim=0)
            rep = [s.repeat(self.n_props, 1, 1, 1) for s in skips]
            feats = self.trunk(stacked, rep).split(b, dim=0)
        return torch.sigmoid(torch.cat([head(f) for head, f in zip(self.heads, feats)], dim=1))


class IndependentDecoders(nn.Module):
    """Ablation: a full trunk + head per property."""

    def __init__(self, *, width: int, n_props: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        self.trunks = nn.ModuleList(DecoderTrunk(width=width, dropout=dropout) for _ in range(n_props))
        self.heads = nn.ModuleList(nn.Conv2d(width, 1, 3, padding=1) for _ in range(n_props))

    def forward(self, bottlenecks: Sequence[torch.Tensor], skips: Sequence[torch.Tensor]) -> torch.Tensor:
        outs = [head(trunk(bn, skips)) for trunk, head, bn in zip(self.trunks, self.heads, bottlenecks)]
        return torch.sigmoid(torch.cat(outs, dim=1))
