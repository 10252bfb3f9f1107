"""UNet encoder over the DPT feature map: four stages of widths (h, 2h, 4h, 8h).

Each stage is two 3x3 conv + BatchNorm + ReLU; between stages a learned 2x2 stride-2 conv
halves the resolution (learned rather than max-pooled: it is what brings the encoder to the
report's 5.1 M parameters at h = 64 with a 128-channel input).
"""
from __future__ import annotations

import torch
from torch import nn


class DoubleConv(nn.Sequential):
    """(3x3 conv, BN, ReLU) x 2, in -> out channels, resolution kept."""

    def __init__(self, *, in_ch: int, out_ch: int) -> None:
        super().__init__(
            nn.Conv2d(in_ch, out_ch, 3, padding=1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True),
            nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True),
        )


class UNetEncoder(nn.Module):
    """features [B, in_ch, H, W] -> (skips [h @ H, 2h @ H/2, 4h @ H/4], bottleneck 8h @ H/8)."""

    def __init__(self, *, in_ch: int, width: int = 64) -> None:
        super().__init__()
        widths = [width, 2 * width, 4 * width, 8 * width]
        self.widths = widths
        self.stages = nn.ModuleList()
        self.downs = nn.ModuleList()
        prev = in_ch
        for i, w in enumerate(widths):
            if i > 0:
                self.downs.append(nn.Conv2d(prev, prev, kernel_size=2, stride=2))
            self.stages.append(DoubleConv(in_ch=prev, out_ch=w))
            prev = w

    def forward(self, x: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        skips = []
        for i, stage in enumerate(self.stages):
            if i > 0:
                skips.append(x)
                # Odd sizes (518 -> 259 -> 129) are floored; the decoder resizes to each skip.
                x = self.downs[i - 1](x)
            x = stage(x)
        return skips, x
