"""Feature cache: the frozen backbone runs once per image, later epochs read its tokens.

One safetensors file per sample — one image, or one fixed view set of an object with
--views-per-sample (its views' features depend on each other) — holding the DPT layers'
patch tokens [S, N, C] in bfloat16 (bf16 keeps the range of large activations that fp16
could overflow), named by a hash of the sample key ("object/view" or "object/v1+v2+...")
and a fingerprint of everything that changes the features (backbone config, attention
mode, weights file, crop). View sets are fixed per object and seed (training.data), so the
cache holds about one entry per image whatever the number of epochs.
Disk: images x 4 layers x patches x token_dim x 2 bytes — 22.5 MB per 518 px image for
VGGT-1B; `estimate_bytes` reports it before the first epoch.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Sequence

import torch
from safetensors.torch import load_file, save_file


def fingerprint(model_config: dict[str, Any], weights: str | None, crop: int) -> str:
    """Changes whenever cached features would differ."""
    keys = ("backbone", "embed_dim", "depth", "num_heads", "patch_embed_depth", "patch_size", "layers", "timm_name",
            "global_attention")
    info: dict[str, Any] = {k: model_config.get(k) for k in keys}
    info["crop"] = crop
    if weights:
        st = os.stat(weights)
        info["weights"] = [str(Path(weights).resolve()), st.st_size, int(st.st_mtime)]
    return hashlib.sha1(json.dumps(info, sort_keys=True, default=str).encode()).hexdigest()[:16]


def estimate_bytes(*, images: int, layers: int, crop: int, patch_size: int, token_dim: int) -> int:
    return images * layers * (crop // patch_size) ** 2 * token_dim * 2


class FeatureCache:
    """get/put of per-sample backbone features [S, N, token_dim] x layers (S views a sample)."""

    def __init__(self, root: str | Path, fp: str) -> None:
        self.root = Path(root) / fp
        self.root.mkdir(parents=True, exist_ok=True)
        self.hits = self.misses = 0

    def _path(self, key: str) -> Path:
        h = hashlib.sha1(key.encode()).hexdigest()
        return self.root / h[:2] / f"{h}.safetensors"

    def get(self, keys: Sequence[str], device: torch.device) -> list[torch.Tensor] | None:
        """Batched features [B*S, N, C] per layer (samples in order, views within), or None
        unless every key is cached."""
        paths = [self._path(k) for k in keys]
        if not all(p.is_file() for p in paths):
            self.misses += len(keys)
            return None
        loaded = [load_file(str(p)) for p in paths]
        self.hits += len(keys)
        n = len(loaded[0])
        return [torch.cat([d[f"layer{i}"] for d in loaded]).to(device=device, dtype=torch.float32)
                for i in range(n)]

    def put(self, keys: Sequence[str], feats: Sequence[torch.Tensor]) -> None:
        """feats: [B*S, N, C] per layer for the B samples named by `keys`."""
        s = feats[0].shape[0] // len(keys)
        for b, key in enumerate(keys):
            p = self._path(key)
            p.parent.mkdir(exist_ok=True)
            tmp = p.with_suffix(".tmp")
            save_file({f"layer{i}": f[b * s:(b + 1) * s].detach().to(torch.bfloat16).contiguous().cpu()
                       for i, f in enumerate(feats)}, str(tmp))
            os.replace(tmp, p)  # atomic: a killed run never leaves a truncated entry

    def disk_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.rglob("*.safetensors"))
