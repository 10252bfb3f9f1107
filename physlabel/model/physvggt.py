"""PhysVGGT assembly: backbone -> (DPT -> UNet encoder -> coupling -> decoder) + mass head.

`CONFIGS` is the registry of named model configurations:
- `vggt-1b`: the report's model; VGGT-1B / StreamVGGT aggregator (frozen, loaded from a local
  checkpoint), 32.4 M trainable parameters on top.
- `tiny`: the same classes at small width/depth, backbone trainable; for CPU runs and tests.
- `dinov2`: a DINOv2 ViT-L/14 reg4 through timm (optional dependency) from a local file.

Inputs are images [B, 3, H, W] in [0, 1] with H, W multiples of 14; outputs are the four
normalised property maps [B, 4, H, W] in (0, 1) (order: friction, hardness, E, density) and
log mass [B] (natural log of kilograms). Training may pass several views of one object,
[B, S, 3, H, W]: the backbone attends across the S views (VGGT's full or StreamVGGT's causal
global attention, `global_attention`), the heads see each view alone, and the outputs are
per view, [B*S, 4, H, W] and [B*S].
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Sequence

import torch
from torch import nn

from physlabel.errors import UserError
from physlabel.model.aggregator import Aggregator
from physlabel.model.coupling import build_coupling
from physlabel.model.decoder import IndependentDecoders, SharedDecoder
from physlabel.model.dpt import DPTFeatureHead
from physlabel.model.layers import count_parameters
from physlabel.model.mass_head import MassHead, PooledPropertyHead
from physlabel.model.unet import UNetEncoder

PROPERTIES = ("friction", "hardness", "youngs_modulus", "density")


def scaled_layers(depth: int) -> tuple[int, ...]:
    """The report's DPT layers [4, 11, 17, 23] of 24, scaled to `depth` (always ends at depth-1)."""
    idx = [max(0, round((i + 1) * depth / 24) - 1) for i in (4, 11, 17, 23)]
    for k in range(1, 4):  # keep them strictly increasing for shallow backbones
        idx[k] = max(idx[k], min(idx[k - 1] + 1, depth - 1))
    return tuple(idx)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture and ablation switches. Widths in channels; sizes in pixels."""

    name: str = "vggt-1b"
    backbone: str = "vggt"                 # vggt | dinov2
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    patch_embed_depth: int = 24
    patch_embed_heads: int = 16
    patch_size: int = 14
    pos_embed_size: int = 518              # image side the DINOv2 pos_embed was trained for
    timm_name: str = "vit_large_patch14_reg4_dinov2"
    dpt_features: int = 128
    unet_width: int = 64                   # h: encoder widths (h, 2h, 4h, 8h)
    coupling: str = "attention"            # attention | cross-stitch | film | none
    coupling_layers: int = 2
    coupling_dim: int = 128
    coupling_heads: int = 4
    decoder: str = "shared"                # shared | independent
    decoder_dropout: float = 0.1
    head: str = "dense"                    # dense | pooled (pooled-token property heads)
    mass_hidden: tuple[int, ...] = (256, 64)
    mass_dropout: float = 0.1
    backbone_train: str = "frozen"         # frozen | global (global-attention blocks) | full
    # Across the views of one sample: causal (StreamVGGT, the report's backbone: view i sees
    # views <= i) or full (VGGT-1B). One view computes the same either way.
    global_attention: str = "causal"
    layers: tuple[int, ...] = field(default=())  # empty: scaled_layers(depth)

    @property
    def dpt_layers(self) -> tuple[int, ...]:
        return tuple(self.layers) or scaled_layers(self.depth)

    @property
    def token_dim(self) -> int:
        """Channels of a backbone layer: frame+global concatenated for VGGT."""
        return 2 * self.embed_dim if self.backbone == "vggt" else self.embed_dim

    def replace(self, **changes: Any) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        known = {f.name: f for f in dataclasses.fields(cls)}
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known}
        return cls(**kw)


CONFIGS: dict[str, ModelConfig] = {
    "vggt-1b": ModelConfig(),
    "tiny": ModelConfig(name="tiny", embed_dim=64, depth=4, num_heads=4, patch_embed_depth=2,
                        patch_embed_heads=4, pos_embed_size=224, dpt_features=32, unet_width=16,
                        coupling_dim=32, coupling_heads=4, mass_hidden=(64, 32), backbone_train="full"),
    "dinov2": ModelConfig(name="dinov2", backbone="dinov2", embed_dim=1024, depth=24),
}
BACKBONE_TO_CONFIG = {"vggt": "vggt-1b", "tiny": "tiny", "dinov2": "dinov2"}


class VGGTBackbone(nn.Module):
    """Wraps the aggregator: images [B, 3, H, W] (or S views [B, S, 3, H, W], attended jointly)
    -> patch tokens [B*S, N, 2C] of the chosen layers."""

    def __init__(self, *, config: ModelConfig) -> None:
        super().__init__()
        c = config
        self.aggregator = Aggregator(embed_dim=c.embed_dim, depth=c.depth, num_heads=c.num_heads,
                                     patch_size=c.patch_size, img_size=c.pos_embed_size,
                                     patch_embed_depth=c.patch_embed_depth, patch_embed_heads=c.patch_embed_heads,
                                     global_attention=c.global_attention)

    def forward(self, images: torch.Tensor, layers: Sequence[int]) -> list[torch.Tensor]:
        outs = self.aggregator(images if images.dim() == 5 else images[:, None], layers=layers)
        start = self.aggregator.patch_start_idx
        return [o[:, :, start:].flatten(0, 1) for o in outs]


class TimmDinoBackbone(nn.Module):
    """DINOv2 ViT via timm (optional). Weights come only from a local file (see checkpoint.py)."""

    def __init__(self, *, config: ModelConfig) -> None:
        super().__init__()
        try:
            import timm
        except ImportError:  # optional extra: pip install 'physlabel[timm]'
            raise UserError("the dinov2 backbone needs timm: pip install 'physlabel[timm]'") from None
        # pretrained=False: never download; weights are loaded from --weights afterwards.
        self.vit = timm.create_model(config.timm_name, pretrained=False, num_classes=0,
                                     img_size=config.pos_embed_size, dynamic_img_size=True)
        mean = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
        self.register_buffer("_mean", mean, persistent=False)
        self.register_buffer("_std", torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor, layers: Sequence[int]) -> list[torch.Tensor]:
        images = images.flatten(0, 1) if images.dim() == 5 else images   # no cross-view attention here
        x = (images - self._mean) / self._std
        outs = self.vit.get_intermediate_layers(x, n=list(layers), norm=True, reshape=False)
        return list(outs)


class PhysVGGT(nn.Module):
    """The full model. Build at 1B dims on the meta device to count parameters for free."""

    def __init__(self, *, config: ModelConfig, backbone: nn.Module | None = None) -> None:
        super().__init__()
        c = self.config = config
        if backbone is None:
            backbone = VGGTBackbone(config=c) if c.backbone == "vggt" else TimmDinoBackbone(config=c)
        self.backbone = backbone
        self.layers = c.dpt_layers
        self.mass_head = MassHead(dim_in=c.token_dim, hidden=c.mass_hidden, dropout=c.mass_dropout)
        n = len(PROPERTIES)
        if c.head == "dense":
            f = c.dpt_features
            self.dpt = DPTFeatureHead(dim_in=c.token_dim, features=f, out_channels=(2 * f, 4 * f, 8 * f, 8 * f))
            self.encoder = UNetEncoder(in_ch=f, width=c.unet_width)
            self.coupling = build_coupling(c.coupling, channels=8 * c.unet_width, dim=c.coupling_dim, n_props=n,
                                           layers=c.coupling_layers, num_heads=c.coupling_heads)
            dec = SharedDecoder if c.decoder == "shared" else IndependentDecoders
            if c.decoder not in ("shared", "independent"):
                raise ValueError(f"unknown decoder {c.decoder!r} (shared, independent)")
            self.decoder = dec(width=c.unet_width, n_props=n, dropout=c.decoder_dropout)
        elif c.head == "pooled":
            self.property_head = PooledPropertyHead(dim_in=c.token_dim, hidden=c.mass_hidden, n_props=n,
                                                    dropout=c.mass_dropout)
        else:
            raise ValueError(f"unknown head {c.head!r} (dense, pooled)")
        self.set_backbone_trainable(c.backbone_train)

    def set_backbone_trainable(self, mode: str) -> None:
        """frozen: no backbone gradient; global: only aggregator global-attention blocks; full: all."""
        if mode not in ("frozen", "global", "full"):
            raise ValueError(f"unknown backbone_train {mode!r} (frozen, global, full)")
        for p in self.backbone.parameters():
            p.requires_grad_(mode == "full")
        if mode == "global":
            blocks = getattr(getattr(self.backbone, "aggregator", None), "global_blocks", None)
            if blocks is None:
                raise ValueError("backbone_train=global needs the VGGT aggregator")
            for p in blocks.parameters():
                p.requires_grad_(True)
        self.backbone_mode = mode

    def train(self, mode: bool = True) -> "PhysVGGT":
        super().train(mode)
        if self.backbone_mode == "frozen":
            self.backbone.eval()  # a frozen backbone never changes behaviour with the mode
        return self

    def backbone_features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Patch tokens [B*S, N, token_dim] of the DPT layers (the last one also feeds the mass head)."""
        if self.backbone_mode == "frozen":
            with torch.no_grad():
                return self.backbone(images, self.layers)
        return self.backbone(images, self.layers)

    def forward_heads(self, feats: Sequence[torch.Tensor], image_size: tuple[int, int]) -> dict[str, torch.Tensor]:
        """From backbone features (live or cached) to {'maps': [B, 4, H, W], 'log_mass': [B]}."""
        h, w = image_size
        grid = (h // self.config.patch_size, w // self.config.patch_size)
        pooled = feats[-1].mean(dim=1)
        out = {"log_mass": self.mass_head(pooled)}
        if self.config.head == "pooled":
            vals = self.property_head(pooled)
            out["maps"] = vals[:, :, None, None].expand(-1, -1, h, w)
            return out
        dense = self.dpt(feats, grid, (h, w))
        skips, bottleneck = self.encoder(dense)
        out["maps"] = self.decoder(self.coupling(bottleneck), skips)
        return out

    def forward(self, images: torch.Tensor, feats: Sequence[torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """images [B, 3, H, W] or [B, S, 3, H, W]; `feats`: precomputed backbone features (feature
        cache); the backbone is then skipped. Going through forward (not forward_heads) keeps
        DDP's gradient hooks in play."""
        if feats is None:
            feats = self.backbone_features(images)
        return self.forward_heads(feats, (images.shape[-2], images.shape[-1]))

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per module (backbone and the trainable heads) and the trainable total."""
        counts = {"backbone": count_parameters(self.backbone)}
        for name in ("dpt", "encoder", "coupling", "decoder", "property_head", "mass_head"):
            if hasattr(self, name):
                counts[name] = count_parameters(getattr(self, name))
        counts["heads_total"] = sum(v for k, v in counts.items() if k != "backbone")
        counts["trainable"] = count_parameters(self, trainable_only=True)
        return counts


def build_model(config: ModelConfig | str, *, device: torch.device | str | None = None) -> PhysVGGT:
    """Build from a config or registry name; `device='meta'` allocates nothing."""
    cfg = CONFIGS[config] if isinstance(config, str) else config
    if device is None:
        return PhysVGGT(config=cfg)
    with torch.device(device):
        return PhysVGGT(config=cfg)
