import math

import numpy as np
import pytest

from physlabel.material_table import load_table
from physlabel.physics import elastic_constants, hardness_axis, part_physics, shore_to_youngs

MPA = 1e6


@pytest.mark.parametrize("value,scale,expected_mpa", [
    (20, "A", 0.39), (60, "A", 3.6), (90, "A", 24.8), (60, "D", 117), (80, "D", 626), (90, "D", 2815),
])
def test_reference_anchors(value, scale, expected_mpa):
    # Anchors from docs/physics.md (Gent 1958, BS 903 erf form, Qi et al. 2003).
    assert shore_to_youngs(value, scale) / MPA == pytest.approx(expected_mpa, rel=0.02)


def test_gent_range_matches_published_values():
    for s, e in [(40, 1.69), (80, 9.35)]:
        assert shore_to_youngs(s, "A") / MPA == pytest.approx(e, rel=0.01)


def test_strictly_increasing_across_both_scales():
    # On the shared axis h (A: h = S_A, D: h = S_D + 50) the A readings up to A95 are
    # followed by the D readings above D45.
    a = shore_to_youngs(np.linspace(0.5, 95, 400), "A")
    d = shore_to_youngs(np.linspace(45.01, 95, 400), "D")
    both = np.concatenate([a, d])
    assert np.all(np.diff(both) > 0)


@pytest.mark.parametrize("h", [40.0, 85.0, 95.0])
def test_continuous_at_the_joins(h):
    lo, hi = shore_to_youngs(h - 1e-6, "A"), shore_to_youngs(h + 1e-6, "A")
    assert hi == pytest.approx(lo, rel=1e-4)


def test_a_and_d_meet_in_the_overlap():
    # S_A ~ S_D + 50: A95 and D45 are the same point of the mapping.
    assert shore_to_youngs(95, "A") == pytest.approx(shore_to_youngs(45, "D"), rel=1e-9)
    assert shore_to_youngs(90, "A") == pytest.approx(shore_to_youngs(40, "D"), rel=1e-9)


def test_d_saturates_at_95():
    assert shore_to_youngs(99, "D") == pytest.approx(shore_to_youngs(95, "D"))
    assert shore_to_youngs(95, "D") / 1e9 == pytest.approx(11.9, rel=0.02)


def test_hardness_axis():
    assert hardness_axis(60, "A") == 60 and hardness_axis(60, "D") == 160


@pytest.mark.parametrize("E,nu,lam,mu,K", [(1e6, 0.49, 16.4e6, 0.336e6, 16.7e6), (200e9, 0.3, 115e9, 76.9e9, 167e9)])
def test_elastic_constants_check_values(E, nu, lam, mu, K):
    c = elastic_constants(E, nu)
    assert c["lame_lambda"] == pytest.approx(lam, rel=5e-3)
    assert c["shear_modulus"] == pytest.approx(mu, rel=5e-3)
    assert c["bulk_modulus"] == pytest.approx(K, rel=5e-3)
    assert c["bulk_modulus"] == pytest.approx(c["lame_lambda"] + 2 * c["shear_modulus"] / 3, rel=1e-9)


def test_poisson_clamped_below_half():
    c = elastic_constants(1e6, 0.5)
    assert c["poisson"] == 0.49 and math.isfinite(c["bulk_modulus"])


def test_part_physics_clips_to_material_range():
    table = load_table()
    rubber = table["rubber"]
    soft = part_physics(rubber, 1, "A")  # far below rubber's E range
    assert soft.youngs_modulus == rubber.youngs_modulus.min
    mid = part_physics(rubber, 60, "A")
    assert mid.youngs_modulus == pytest.approx(shore_to_youngs(60, "A"))
    steel = part_physics(table["steel"], 40, "D")
    assert steel.shore == 140  # the reading goes to the hardness map
    assert steel.density == table["steel"].density.typ and steel.friction == table["steel"].friction.typ


HARD = ["wood", "steel", "aluminum", "glass", "ceramic", "stone", "paper"]


@pytest.mark.parametrize("name", HARD)
def test_report_derivation_is_the_default_for_hard_materials(name):
    # The report: E from the Shore reading clipped to the material's range, for every
    # material. Shore saturates near D95 (~12 GPa), so these sit at their range's minimum.
    m = load_table()[name]
    assert m.e_from == "table"  # what the table asks for under --youngs table
    for reading in (m.shore.min, m.shore.typ, m.shore.max):
        derived = shore_to_youngs(reading, m.shore.scale)
        assert derived < m.youngs_modulus.min
        assert part_physics(m, reading, m.shore.scale).youngs_modulus == m.youngs_modulus.min
    assert part_physics(m).youngs_modulus == part_physics(m, youngs="report").youngs_modulus


@pytest.mark.parametrize("name", HARD)
def test_table_mode_keeps_the_typical_modulus(name):
    m = load_table()[name]
    p = part_physics(m, m.shore.min, m.shore.scale, youngs="table")
    assert p.youngs_modulus == m.youngs_modulus.typ > m.youngs_modulus.min
    assert p.bulk_modulus == pytest.approx(elastic_constants(m.youngs_modulus.typ, m.poisson.typ)["bulk_modulus"])


def test_modes_agree_for_shore_materials():
    table = load_table()
    soft = [m for m in table if m.e_from == "shore"]
    assert sorted(m.name for m in soft) == ["fabric", "foam", "leather", "plastic", "rubber"]
    for m in soft:
        assert part_physics(m, youngs="table") == part_physics(m, youngs="report")
    with pytest.raises(ValueError, match="youngs"):
        part_physics(soft[0], youngs="typical")


def test_part_physics_defaults_to_typical_reading():
    table = load_table()
    p = part_physics(table["foam"])
    assert p.shore_scale == table["foam"].shore.scale and p.shore == table["foam"].shore.typ
