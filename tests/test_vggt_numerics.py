"""The aggregator and DPT head compute what upstream VGGT / StreamVGGT compute.

Golden values: tests/data/vggt_tiny_golden.safetensors, outputs of the upstream modules
(source commits, seed and config in its metadata) for the tiny configuration of
tests/vggt_golden.py, made once outside the repository (docs/training.md, "Matching
upstream"). Each known cause of disagreement moves at least one of these tensors by more
than 2e-3 when reverted (measured when the file was made), far above the 1e-5 tolerance:

- DINOv2 pos_embed resize without antialiasing  -> test_pos_embed_resize, the aggregator tests
- LayerNorm eps 1e-6 in the frame/global blocks  -> the aggregator tests
- residual conv unit skipping x instead of relu(x) -> both DPT tests
- no DPT coordinate embedding                     -> test_dpt_head_with_coordinate_embedding
"""
from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open

from physlabel.model.aggregator import Aggregator
from physlabel.model.dpt import DPTFeatureHead
from vggt_golden import GOLDEN, TINY, checksum, seeded_state_dict

TOL = 1e-5


@pytest.fixture(scope="module")
def golden() -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(str(GOLDEN), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def _seeded(module: torch.nn.Module, seed: int, expected_checksum: str) -> torch.nn.Module:
    sd = seeded_state_dict({k: v.shape for k, v in module.state_dict().items()}, seed)
    assert checksum(sd) == pytest.approx(json.loads(expected_checksum), rel=1e-9), \
        "the seeded weights are not those the golden file was made with"
    module.load_state_dict(sd, strict=True)
    return module.eval()


def _aggregator(meta: dict[str, str], attention: str = "full") -> Aggregator:
    c = TINY
    agg = Aggregator(embed_dim=c["embed_dim"], depth=c["depth"], num_heads=c["num_heads"], img_size=c["img_size"],
                     patch_embed_depth=c["patch_embed_depth"], patch_embed_heads=c["patch_embed_heads"],
                     global_attention=attention)
    return _seeded(agg, int(meta["seed"]), meta["aggregator_weights_checksum"])


def _dpt(meta: dict[str, str]) -> DPTFeatureHead:
    dpt = DPTFeatureHead(dim_in=2 * TINY["embed_dim"], features=TINY["dpt_features"],
                         out_channels=TINY["dpt_out_channels"])
    return _seeded(dpt, int(meta["seed"]) + 1, meta["dpt_weights_checksum"])


def _dpt_on_golden_tokens(dpt: DPTFeatureHead, g: dict[str, torch.Tensor], key: str) -> torch.Tensor:
    images = g[f"{key}.images"]
    b, s, _, h, w = images.shape
    feats = [g[f"{key}.layer{i}"][:, :, Aggregator.patch_start_idx:].reshape(b * s, -1, 2 * TINY["embed_dim"])
             for i in TINY["layers"]]
    with torch.no_grad():
        out = dpt(feats, (h // 14, w // 14), (h, w))
    return out.reshape(b, s, *out.shape[1:])


def test_golden_file_names_its_source(golden):
    _, meta = golden
    assert "facebookresearch/vggt" in meta["source"] and "StreamVGGT@" in meta["source"]
    assert json.loads(meta["config"]) == TINY


def test_pos_embed_resize(golden):
    """7x7 trained grid -> 2x3 (a 28x42 image): bicubic with antialiasing, no scale offset."""
    g, meta = golden
    agg = _aggregator(meta)
    with torch.no_grad():
        ours = agg.patch_embed._pos_embed(2, 3)
    assert (ours - g["pos_embed.2x3"]).abs().max() <= TOL


@pytest.mark.parametrize("key, attention", [("single", "full"), ("multi", "full"), ("causal", "causal")])
def test_aggregator_layers(golden, key, attention):
    """single: one 28x42 frame; multi: three 28x28 frames (first-frame camera/register tokens),
    VGGT's full global attention; causal: the same three frames through StreamVGGT's."""
    g, meta = golden
    images = g["single.images" if key == "single" else "multi.images"]
    with torch.no_grad():
        outs = _aggregator(meta, attention)(images, layers=TINY["layers"])
    for i, ours in zip(TINY["layers"], outs):
        assert (ours - g[f"{key}.layer{i}"]).abs().max() <= TOL, f"layer {i}"


def test_causal_and_full_attention_differ_after_the_first_frame(golden):
    g, _ = golden
    full, causal = g["multi.layer3"], g["causal.layer3"]
    assert (full[:, 0] - causal[:, 0]).abs().max() > 1e-2       # frame 0 sees only itself when causal
    assert (full[:, 1:] - causal[:, 1:]).abs().max() > 1e-2


def test_dpt_head_residual_units(golden):
    """Upstream's head with pos_embed=False: only the fusion path, where the skip adds relu(x)."""
    g, meta = golden
    dpt = _dpt(meta)
    dpt.pos_embed = False
    assert (_dpt_on_golden_tokens(dpt, g, "single") - g["single.dpt_no_pos_embed"]).abs().max() <= TOL


@pytest.mark.parametrize("key", ["single", "multi"])
def test_dpt_head_with_coordinate_embedding(golden, key):
    """Feature-only head as upstream builds it by default: coordinate embedding after each
    projection and after the final resize (non-square 28x42 and square 28x28 frames)."""
    g, meta = golden
    assert (_dpt_on_golden_tokens(_dpt(meta), g, key) - g[f"{key}.dpt"]).abs().max() <= TOL
