"""Shore hardness -> Young's modulus, elastic constants, and per-part physical values.

Facts and anchors: Gent 1958 (type A), the BS 903 erf relation (soft end), Qi, Joyce &
Boyce 2003 (type D), stitched into one continuous, strictly increasing map on a shared
hardness axis h (h = S_A on scale A, h = S_D + 50 on scale D; S_A ~ S_D + 50 in the
A70-95 / D20-45 overlap). See docs/physics.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from physlabel.material_table import Material

NU_MAX = 0.49  # lambda and K diverge as nu -> 0.5
NU_MIN = -0.99
_H_MAX = 145.0  # D95: Qi's relation is fitted up to about D95 (~12 GPa)
_MPA = 1e6
# How part_physics derives E: "report" (Shore -> E, clipped, every material) or "table"
# (each material's e_from: the table's typical E where it says "table").
YOUNGS_MODES = ("report", "table")


def hardness_axis(value, scale: str):
    """Reading on the 0-200 evaluation axis (A: 0-100, D: 100-200), as NeRF2Physics scores it."""
    return np.asarray(value, dtype=np.float64) + (100.0 if _scale(scale) == "D" else 0.0)


def _scale(scale: str) -> str:
    s = str(scale).upper()
    if s not in ("A", "D"):
        raise ValueError(f"Shore scale must be 'A' or 'D', not {scale!r}")
    return s


def _gent_mpa(s: float) -> float:
    return 0.0981 * (56 + 7.62336 * s) / (0.137505 * (254 - 2.54 * s))


def _erfinv(y: float) -> float:
    """Inverse error function on [0, 1) by Newton iterations on math.erf (no scipy)."""
    if y <= 0:
        return 0.0
    a = 0.147  # Winitzki's approximation as the start point
    ln = math.log(1 - y * y)
    x = math.sqrt(math.sqrt((2 / (math.pi * a) + ln / 2) ** 2 - ln / a) - (2 / (math.pi * a) + ln / 2))
    for _ in range(4):
        x -= (math.erf(x) - y) / (2 / math.sqrt(math.pi) * math.exp(-x * x))
    return x


def _erf_pa(s: float) -> float:
    return (_erfinv(s / 100.0) / 3.186e-4) ** 2


def _qi_mpa(s_d: float) -> float:
    u = (100.0 - s_d) / 20.0
    return (781.88 - 156.376 * u) / (u * u)


_GENT_40 = _gent_mpa(40.0)
_ERF_40 = _erf_pa(40.0)
_GENT_85 = _gent_mpa(85.0)
_QI_45 = _qi_mpa(45.0)


def _youngs_mpa_on_axis(h: float) -> float:
    if h <= 0:
        return 0.0
    if h < 40:
        return _GENT_40 * _erf_pa(h) / _ERF_40
    if h <= 85:
        return _gent_mpa(h)
    if h < 95:
        t = (h - 85.0) / 10.0
        return math.exp((1 - t) * math.log(_GENT_85) + t * math.log(_QI_45))
    return _qi_mpa(min(h, _H_MAX) - 50.0)


def shore_to_youngs(value, scale: str):
    """Young's modulus in Pa from a Shore reading (0-100) on scale 'A' or 'D'.

    Strictly increasing in hardness across both scales; saturates at D95 (~12 GPa).
    """
    h = np.asarray(value, dtype=np.float64) + (50.0 if _scale(scale) == "D" else 0.0)
    out = np.vectorize(_youngs_mpa_on_axis, otypes=[np.float64])(h) * _MPA
    return out if out.ndim else float(out)


def clamp_poisson(nu):
    return np.clip(nu, NU_MIN, NU_MAX)


def elastic_constants(youngs, poisson) -> dict:
    """Shear modulus, Lame lambda and bulk modulus (same unit as E) from E and nu."""
    e = np.asarray(youngs, dtype=np.float64)
    nu = clamp_poisson(np.asarray(poisson, dtype=np.float64))
    shear = e / (2 * (1 + nu))
    lame = e * nu / ((1 + nu) * (1 - 2 * nu))
    bulk = e / (3 * (1 - 2 * nu))
    return {"shear_modulus": shear, "lame_lambda": lame, "bulk_modulus": bulk, "poisson": nu}


@dataclass(frozen=True)
class PartPhysics:
    """The physical values painted for one labelled part. SI units."""

    material: str
    material_id: int
    friction: float
    shore: float  # 0-200 axis
    shore_scale: str
    youngs_modulus: float
    density: float
    poisson: float
    lame_lambda: float
    shear_modulus: float
    bulk_modulus: float


def part_physics(material: Material, shore_value: float | None = None,
                 shore_scale: str | None = None, *, youngs: str = "report") -> PartPhysics:
    """Table lookup plus the Shore reading; the material's typical reading when none is given.

    youngs="report" (default, the PhysVGGT report's derivation): E from the Shore reading,
    clipped to the material's E range, for every material whatever its e_from says. Shore
    saturates near D95 (~12 GPa), so metals, glass, ceramic, stone, wood and paper land at
    the lower end of their range. youngs="table": the material's e_from decides, the
    table's typical E for e_from = "table" materials.
    """
    if youngs not in YOUNGS_MODES:
        raise ValueError(f"youngs must be one of {YOUNGS_MODES}, not {youngs!r}")
    if shore_value is None:
        reading, scale = material.shore.typ, material.shore.scale
    else:
        reading = float(np.clip(shore_value, 0, 100))
        scale = _scale(shore_scale) if shore_scale else material.shore.scale
    if youngs == "report" or material.e_from == "shore":
        youngs_pa = material.youngs_modulus.clip(shore_to_youngs(reading, scale))
    else:
        youngs_pa = material.youngs_modulus.typ
    nu = material.poisson.typ
    consts = elastic_constants(youngs_pa, nu)
    return PartPhysics(
        material=material.name, material_id=material.id, friction=material.friction.typ,
        shore=float(hardness_axis(reading, scale)), shore_scale=scale, youngs_modulus=float(youngs_pa),
        density=material.density.typ, poisson=float(consts["poisson"]),
        lame_lambda=float(consts["lame_lambda"]), shear_modulus=float(consts["shear_modulus"]),
        bulk_modulus=float(consts["bulk_modulus"]),
    )
