"""Malformed material tables and points files: one-line errors or listed rows, never a
traceback and never a value taken for what it is not."""
import json

import cv2
import numpy as np
import pytest

import factories as f

from physlabel.errors import UserError
from physlabel.evaluate import read_points
from physlabel.material_table import load_table

ENTRY = f.CORK_ENTRY.replace('e_from = "shore"', 'id = 40\ne_from = "shore"')


# --- material tables ---------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["extend", "replace"])
@pytest.mark.parametrize("text,needle", [
    ("[materials]\nwood = 5\n", "material 'wood': must be a table"),  # extend: dict(5) was a TypeError
    ("materials = [1]\n", "materials must be"),  # extend: [1].items() was an AttributeError
    (ENTRY + "[sources]\nmine = 5\n", "sources, 'mine': must be text"),
    (ENTRY.replace("id = 40", "id = true"), "material 'cork': id must be a non-negative integer"),
    (ENTRY.replace("id = 40", 'id = "40"'), "material 'cork': id must be a non-negative integer"),
    (ENTRY.replace('measurement" }\nyoungs', 'measurement", estimate = "no" }\nyoungs'),
     "material 'cork', density: estimate must be true or false"),  # bool("no") is True
    (ENTRY.replace("typ = 200,", "typ = true,"), "material 'cork', density: typ, min and max must be numbers"),
    (ENTRY.replace('max = 240, source = "my lab measurement"', "max = 240, source = 7"),
     "material 'cork', density: source must be text"),
])
def test_a_malformed_table_entry_is_one_line_naming_it(tmp_path, mode, text, needle):
    path = tmp_path / "t.toml"
    path.write_text(f'mode = "{mode}"\n' + text)
    with pytest.raises(UserError, match="^material table .*t.toml: ") as exc:
        load_table(path)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("mode", ["extend", "replace"])
def test_sources_must_be_a_table(tmp_path, mode):
    # the key is set before [materials.cork], so it belongs to the top level
    path = tmp_path / "t.toml"
    path.write_text(f'mode = "{mode}"\nsources = [1]\n' + ENTRY)
    with pytest.raises(UserError, match=r"t.toml: sources must be a \[sources\] table"):
        load_table(path)


def test_a_well_formed_estimate_and_id_still_load(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text('mode = "extend"\n' + ENTRY.replace('measurement" }\nyoungs', 'measurement", estimate = true }\nyoungs'))
    cork = load_table(path)["cork"]
    assert cork.id == 40 and cork.density.estimate is True and cork.poisson.estimate is False


def test_a_table_that_is_a_directory_is_one_line(tmp_path):
    with pytest.raises(UserError, match="cannot read it"):
        load_table(tmp_path)


def test_the_materials_command_says_it_in_one_line(tmp_path, cli_run):
    path = tmp_path / "t.toml"
    path.write_text('mode = "extend"\n[materials]\nwood = 5\n')
    result = cli_run("materials", "--table", path, ok=False)
    assert result.exit_code == 2 and "material 'wood': must be a table" in result.output
    assert "Traceback" not in result.output


# --- points files ------------------------------------------------------------------------

HEADER = "image,x,y,property,value,scale\n"


def _points(tmp_path, rows: str, name="points.csv"):
    path = tmp_path / name
    path.write_text(HEADER + rows)
    return read_points(path)


def test_bad_point_rows_are_listed_with_their_line_not_dropped(tmp_path):
    points, bad = _points(tmp_path, "a.png,10,10,friction,nan,\n"  # 2: NaN was scored as nothing
                                    "a.png,inf,10,friction,0.5,\n"  # 3: int(inf) overflowed
                                    "a.png,10,10,shore,150,A\n"  # 4: readings are 0-100
                                    "a.png,10,10,shore,-20,D\n"  # 5
                                    "a.png,10,10,shore,40,C\n"  # 6: no such scale
                                    "a.png,10,10,mass,1,\n"  # 7
                                    "a.png,10,-inf,shore,40,A\n"  # 8
                                    "a.png,10,10,friction,x,\n"  # 9
                                    "a.png,10,10,shore,100,D\n"  # 10: fine, 200 on the axis
                                    "a.png,10.5,3,friction,0.4,\n")  # 11: fine
    assert [(p["line"], p["value"], p["x"]) for p in points] == [(10, 200.0, 10), (11, 0.4, 10)]
    reasons = {b["line"]: b["reason"] for b in bad}
    assert sorted(reasons) == [2, 3, 4, 5, 6, 7, 8, 9]
    assert "value nan is not a finite number" in reasons[2] and "x inf is not a finite number" in reasons[3]
    assert "150 is not in 0-100" in reasons[4] and "-20 is not in 0-100" in reasons[5]
    assert "scale" in reasons[6] and "'mass'" in reasons[7] and "y -inf" in reasons[8]
    assert "value 'x' is not a number" in reasons[9]


def test_an_unreadable_points_file_is_one_line(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes((HEADER + "caf\xe9.png,1,1,friction,0.5,\n").encode("latin-1"))
    with pytest.raises(UserError, match="^points file .*latin1.csv: not UTF-8 text"):
        read_points(path)
    (tmp_path / "cols.csv").write_text("image,x,y,value\na.png,1,1,0.5\n")
    with pytest.raises(UserError, match="no property column"):
        read_points(tmp_path / "cols.csv")
    with pytest.raises(UserError, match="points file"):
        read_points(tmp_path / "missing.csv")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return f.tiny_run(tmp_path_factory.mktemp("run"), train_images=4, validation_images=2)


def test_eval_lists_bad_point_rows_and_exits_1(run, tmp_path, cli_run):
    cv2.imwrite(str(tmp_path / "real.png"), np.random.default_rng(1).integers(0, 255, (40, 40, 3), dtype=np.uint8))
    (tmp_path / "points.csv").write_text(HEADER + "real.png,10,10,friction,nan,\nreal.png,inf,10,friction,0.5,\n"
                                         "real.png,20,20,shore,150,A\nreal.png,20,20,shore,40,D\n")
    result = cli_run("eval", run.parent / "data", "--checkpoint", run, "--split", "validation", "--json", "-q",
                     "--points", tmp_path / "points.csv", ok=False)
    assert result.exit_code == 1 and "Traceback" not in result.output
    pts = json.loads(result.stdout)["points"]
    assert pts["points"] == 4 and pts["shore"]["n"] == 1 and pts["friction"]["n"] == 0
    assert [s["line"] for s in pts["skipped"]] == [2, 3, 4]
    assert "line 2: value nan is not a finite number" in result.output
    assert "line 4: Shore reading 150 is not in 0-100" in result.output
    (tmp_path / "bad.csv").write_bytes(HEADER.encode() + b"\xff\xfe,1,1,friction,0.5,\n")
    result = cli_run("eval", run.parent / "data", "--checkpoint", run, "--split", "validation", "-q",
                     "--points", tmp_path / "bad.csv", ok=False)
    assert result.exit_code == 2 and "not UTF-8 text" in result.output and "Traceback" not in result.output
