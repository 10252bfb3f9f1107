import json

import pytest

import factories as f

from physlabel.errors import UserError
from physlabel.material_table import load_table, table_to_toml

VOCABULARY = ["wood", "steel", "aluminum", "plastic", "rubber", "foam", "fabric", "leather",
              "glass", "ceramic", "stone", "paper"]


def test_bundled_vocabulary_and_sources():
    table = load_table()
    assert sorted(table.names) == sorted(VOCABULARY)
    assert sorted(m.id for m in table) == list(range(12))
    for m in table:
        for r in (m.density, m.youngs_modulus, m.poisson, m.friction, m.shore):
            assert r.min <= r.typ <= r.max
            assert r.source in table.sources, f"{m.name}: source {r.source} not listed"


def test_round_trip_through_toml(tmp_path):
    table = load_table()
    path = tmp_path / "t.toml"
    path.write_text(table_to_toml(table))
    again = load_table(path)
    assert [vars(m) for m in again] == [vars(m) for m in table]


ENTRY = f.CORK_ENTRY


def test_extend_adds_a_material(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text('mode = "extend"\n' + ENTRY)
    table = load_table(path)
    assert len(table) == 13 and table["cork"].id == 12 and table["steel"].id == 1


def test_replace_keeps_only_the_users_materials(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(ENTRY.replace("e_from", "id = 0\ne_from"))
    assert load_table(path).names == ["cork"]


def test_missing_field_is_an_error(tmp_path):
    path = tmp_path / "t.toml"
    text = ENTRY.replace('friction = { typ = 0.6, min = 0.5, max = 0.7, source = "my lab measurement" }\n', "")
    path.write_text('mode = "extend"\n' + text)
    with pytest.raises(UserError, match="missing field.*friction"):
        load_table(path)


@pytest.mark.parametrize("old,new,needle", [
    ("typ = 200, min = 120", "typ = -5, min = -10", "density"),
    ("typ = 0.1, min = 0.0, max = 0.2", "typ = 0.5, min = 0.4, max = 0.6", "poisson"),
    ("typ = 2e7, min = 1e7", "typ = 2e6, min = 1e7", "min <= typ <= max"),
    ('scale = "A"', 'scale = "C"', "scale"),
    ("typ = 60, min = 40, max = 80", "typ = 60, min = 40, max = 180", "0 <= min <= max <= 100"),
])
def test_impossible_values_are_errors(tmp_path, old, new, needle):
    path = tmp_path / "t.toml"
    path.write_text('mode = "extend"\n' + ENTRY.replace(old, new, 1))
    with pytest.raises(UserError, match=needle):
        load_table(path)


def test_duplicate_ids_are_an_error(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text('mode = "extend"\n' + ENTRY.replace("e_from", "id = 1\ne_from"))
    with pytest.raises(UserError, match="not unique"):
        load_table(path)


def test_materials_command_json(cli_run):
    out = json.loads(cli_run("materials", "--json").output)
    names = [m["name"] for m in out["materials"]]
    assert names[:3] == ["wood", "steel", "aluminum"]
    steel = out["materials"][1]
    # both derivations: the report's (default) at the range's lower end, the table's typical E
    assert steel["typical"]["youngs_modulus"] == steel["youngs_modulus"]["min"]
    assert steel["typical_youngs_table"]["youngs_modulus"] == steel["youngs_modulus"]["typ"]
    rubber = out["materials"][4]
    assert rubber["typical"] == rubber["typical_youngs_table"]


def test_materials_command_text_shows_both_moduli(cli_run):
    lines = cli_run("materials").output.splitlines()
    assert "E report" in lines[0] and "E table" in lines[0]
    steel = next(line for line in lines if line.split()[1:2] == ["steel"]).split()
    assert float(steel[6]) == pytest.approx(1.93e11, rel=0.01) and float(steel[7]) == pytest.approx(2.0e11, rel=0.01)
