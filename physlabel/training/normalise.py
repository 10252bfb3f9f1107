"""Target normalisation: physical units <-> the (0, 1) space the sigmoid heads predict in.

friction: direct (mu / 1); hardness: Shore 0-200 axis / 200; Young's modulus and density:
log10, then min-max to the stored range; mass: natural log (the mass head predicts ln kg).
The dict comes from TrainConfig.normalisation() and is stored in RUN/config.json.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import torch

from physlabel.model.physvggt import PROPERTIES


def normalise_value(x: np.ndarray, spec: Mapping[str, Any]) -> np.ndarray:
    """Physical values (NaN allowed, stays NaN; non-positive log inputs become NaN) -> normalised."""
    x = np.asarray(x, dtype=np.float64)
    if spec["transform"] == "log10":
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(x > 0, np.log10(np.where(x > 0, x, 1.0)), np.nan)
    out = (x - spec["lo"]) / (spec["hi"] - spec["lo"])
    return out.astype(np.float32)


def denormalise_value(y: np.ndarray | torch.Tensor, spec: Mapping[str, Any]) -> np.ndarray | torch.Tensor:
    """Normalised predictions -> physical units (inverse of normalise_value)."""
    x = y * (spec["hi"] - spec["lo"]) + spec["lo"]
    if spec["transform"] == "log10":
        return 10.0 ** x
    return x


def normalise_maps(maps: Mapping[str, np.ndarray], norm: Mapping[str, Mapping[str, Any]]) -> np.ndarray:
    """decode_row output -> [4, H, W] float32 targets in PROPERTIES order (NaN = invalid)."""
    return np.stack([normalise_value(maps[norm[p]["source"]], norm[p]) for p in PROPERTIES])


def denormalise_maps(pred: torch.Tensor, norm: Mapping[str, Mapping[str, Any]]) -> dict[str, torch.Tensor]:
    """[..., 4, H, W] predictions -> {friction, shore (0-200 axis), youngs_modulus Pa, density kg/m^3}."""
    names = {"friction": "friction", "hardness": "shore", "youngs_modulus": "youngs_modulus", "density": "density"}
    return {names[p]: denormalise_value(pred[..., i, :, :], norm[p]) for i, p in enumerate(PROPERTIES)}


def log_mass(mass_kg: float | None) -> float:
    """ln(mass) or NaN when the sample has no (positive, finite) mass."""
    if mass_kg is None or not math.isfinite(mass_kg) or mass_kg <= 0:
        return math.nan
    return math.log(mass_kg)
