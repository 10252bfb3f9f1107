"""Training hyperparameters: one frozen dataclass whose defaults are the report's table.

Report (PhysVGGT, Table "Hyperparameters of the deployed PhysVGGT"): AdamW beta (0.9, 0.95),
lr 4e-5 constant, weight decay 1e-4, gradient clip 1.0, batch 4 (per GPU), 8 epochs, seed 42,
centre crop 518; Charbonnier foreground-masked reconstruction, property weights 3/1/1/1,
lambda_rank 0.25, tau 0.1, 2048 pairs per image and property, gamma 0, eps_rank 0.02,
lambda_mass 1 on log mass.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from physlabel.errors import UserError

# Allowed range of each numeric setting: (lowest, highest, lowest itself excluded); None = no
# bound. TrainConfig checks itself against it and `physlabel train` builds its click ranges
# from it, so a library call and the command refuse the same values.
LIMITS: dict[str, tuple[float | None, float | None, bool]] = {
    "lr": (0.0, None, True), "weight_decay": (0.0, None, False), "grad_clip": (0.0, None, False),
    "batch_size": (2, None, False),  # 2: the mass head's batch norm needs two samples a step in training
    "epochs": (1, None, False), "seed": (0, None, False),
    "crop": (14, None, False), "charbonnier_eps": (0.0, None, True), "lambda_rank": (0.0, None, False),
    "rank_pairs": (1, None, False), "rank_tau": (0.0, None, True),
    "rank_eps": (0.0, None, False), "lambda_mass": (0.0, None, False), "num_workers": (0, None, False),
    "shuffle_buffer": (1, None, False), "max_train_batches": (0, None, False),
    "views_per_sample": (1, None, False), "warm_start_lr_mult": (0.0, None, False),
}


def limit_text(name: str) -> str:
    """'>= 1', '> 0', ... for messages and help."""
    lo, hi, open_lo = LIMITS[name]
    parts = ([f"{'>' if open_lo else '>='} {lo:g}"] if lo is not None else []) + ([f"<= {hi:g}"] if hi is not None else [])
    return " and ".join(parts) or "any number"


@dataclass(frozen=True)
class TrainConfig:
    """Everything the trainer needs besides the model architecture (see ModelConfig)."""

    # optimisation
    lr: float = 4e-5
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    batch_size: int = 4                    # per process (per GPU under torchrun)
    epochs: int = 8
    seed: int = 42
    crop: int = 518                        # centre square crop, resized to this side (pixels)
    # loss
    property_weights: tuple[float, float, float, float] = (3.0, 1.0, 1.0, 1.0)  # mu, H, E, rho
    recon: str = "charbonnier"             # charbonnier | l1
    charbonnier_eps: float = 1e-3
    foreground_mask: bool = True           # False: background pixels count too (target 0)
    lambda_rank: float = 0.25              # 0 switches the ranking loss off
    rank_pairs: int = 2048                 # per image and property
    rank_tau: float = 0.1
    rank_gamma: float = 0.0
    rank_eps: float = 0.02                 # keep pairs whose normalised labels differ by more
    lambda_mass: float = 1.0
    # data
    train_split: str = "train"
    val_split: str = "validation"
    num_workers: int = 2
    shuffle_buffer: int = 64               # rows shuffled in memory (bounded, streaming)
    max_train_batches: int = 0             # 0 = whole split; >0 caps an epoch (smoke runs)
    views_per_sample: int = 1              # >1: view sets of one object through the backbone together
    allow_test_objects: bool = False       # True: train even on shards holding ABO-500 test objects
    holdout: str = ""                      # an ABO-500 folder whose test items the shards must not hold
    # lr factor of backbone parameters loaded from --weights when they are trained (the
    # report's "warm-start LR multiplier"; see training.loop.param_groups)
    warm_start_lr_mult: float = 0.1
    # normalisation of the targets (stored in the checkpoint, used by the predictor)
    friction_range: tuple[float, float] = (0.0, 1.0)        # mu, direct
    shore_range: tuple[float, float] = (0.0, 200.0)         # Shore 0-200 axis -> [0, 1]
    log10_e_range: tuple[float, float] = (4.0, 12.0)        # log10 Pa
    log10_density_range: tuple[float, float] = (1.0, 4.5)   # log10 kg/m^3
    # machinery
    cache_features: bool = False
    cache_dir: str = ""                    # default RUN/feature_cache
    device: str = "auto"                   # auto | cpu | cuda | cuda:N
    amp: str = "auto"                      # auto (bf16 on GPU) | bf16 | off
    progress: bool = True

    def __post_init__(self) -> None:
        for name, (lo, hi, open_lo) in LIMITS.items():
            v = getattr(self, name)
            if (lo is not None and (v < lo or (open_lo and v == lo))) or (hi is not None and v > hi):
                raise UserError(f"{name.replace('_', '-')} must be {limit_text(name)}, got {v}")
        if self.crop % 14:
            raise UserError(f"crop {self.crop} must be a multiple of the 14-pixel patch size (e.g. 518, 224, 56)")
        if len(self.property_weights) != 4 or min(self.property_weights) < 0 or not sum(self.property_weights) > 0:
            raise UserError(f"property-weights must be four numbers >= 0, not all 0, got {self.property_weights}")
        if not all(0 <= b < 1 for b in self.betas):
            raise UserError(f"betas must lie in [0, 1), got {self.betas}")

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known})

    def normalisation(self) -> dict[str, dict[str, Any]]:
        """Per-target transform, stored with the checkpoint. value_norm = (t(v) - lo) / (hi - lo)."""
        return {
            "friction": {"source": "friction", "transform": "linear", "lo": self.friction_range[0], "hi": self.friction_range[1], "unit": "1"},
            "hardness": {"source": "shore", "transform": "linear", "lo": self.shore_range[0], "hi": self.shore_range[1], "unit": "Shore 0-200 axis"},
            "youngs_modulus": {"source": "youngs_modulus", "transform": "log10", "lo": self.log10_e_range[0], "hi": self.log10_e_range[1], "unit": "Pa"},
            "density": {"source": "density", "transform": "log10", "lo": self.log10_density_range[0], "hi": self.log10_density_range[1], "unit": "kg/m^3"},
            "mass": {"source": "mass_kg", "transform": "ln", "unit": "kg"},
        }
