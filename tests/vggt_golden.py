"""Seeded weights and the tiny configuration behind tests/data/vggt_tiny_golden.safetensors.

The golden file holds outputs of the upstream code (facebookresearch/vggt, wzzheng/StreamVGGT)
computed once, outside this repository, with weights from `seeded_state_dict` (docs/training.md,
"Matching upstream"); the tests rebuild the same weights here, so the file stores no weights.
"""
from __future__ import annotations

import math
from pathlib import Path

import torch

GOLDEN = Path(__file__).parent / "data" / "vggt_tiny_golden.safetensors"

# Aggregator and DPT dimensions of the golden file. Small, but every path of the 1B model is
# there: a DINOv2 patch embed whose pos_embed grid (7x7) is resized, frame and global blocks
# with QK norm and RoPE, camera/register tokens for first and other frames, four DPT levels.
TINY = {"embed_dim": 32, "num_heads": 2, "depth": 4, "patch_embed_depth": 1, "patch_embed_heads": 2,
        "img_size": 98, "dpt_features": 4, "dpt_out_channels": [4, 8, 16, 16], "layers": [0, 1, 2, 3]}


def _scale(name: str, shape: torch.Size) -> tuple[float, float]:
    """(mean, std) of a parameter by its role, so that every term of the forward pass matters."""
    parts = name.split(".")
    if parts[-1] == "gamma":
        return 0.5, 0.2                                  # residual branches contribute visibly
    if len(parts) > 1 and "norm" in parts[-2] and parts[-1] == "weight":
        # The DINOv2 output norm sets the scale of the aggregator's input: small, as real
        # token statistics can be, so that the blocks' LayerNorm epsilon shows in the result.
        return (0.03, 0.005) if name == "patch_embed.norm.weight" else (1.0, 0.1)
    if parts[-1] == "bias":
        return 0.0, 0.05
    if len(shape) >= 2 and "token" not in name and "pos_embed" not in name:
        transposed = name.startswith(("resize_layers.0.", "resize_layers.1."))   # weight [in, out, k, k]
        fan_in = shape[0] * math.prod(shape[2:]) if transposed else math.prod(shape[1:])
        return 0.0, 1.0 / math.sqrt(fan_in)
    return 0.0, 0.5                                      # tokens and position embeddings


def seeded_state_dict(shapes: dict[str, torch.Size], seed: int) -> dict[str, torch.Tensor]:
    """Float32 tensors for the given names and shapes, from one generator in sorted-name order."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name in sorted(shapes):
        mean, std = _scale(name, torch.Size(shapes[name]))
        out[name] = torch.randn(torch.Size(shapes[name]), generator=g, dtype=torch.float32) * std + mean
    return out


def checksum(sd: dict[str, torch.Tensor]) -> list[float]:
    """Sum and sum of squares in float64: detects a generator that no longer gives the same weights."""
    return [sum(float(v.double().sum()) for v in sd.values()),
            sum(float(v.double().square().sum()) for v in sd.values())]
