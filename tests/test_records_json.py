"""Records are written one line per item (fsutil.dumps_lines) and read back as json wrote them."""
from __future__ import annotations

import json
import math

import pytest

from physlabel.fsutil import atomic_write_json, dumps_lines, read_json


def test_records_read_back_equal_and_one_item_per_line(tmp_path):
    record = {"upstream": "abc", "answers": [{"view": "000", "part": i, "material": "wood", "confidence": 0.9}
                                             for i in range(5)],
              "views": {"000": {"status": "ok"}, "001": {"status": "failed", "reason": "é \"quoted\"\n"}},
              "empty": [], "none": None, "nested": [[1, 2], {"a": [3]}]}
    atomic_write_json(tmp_path / "r.json", record)
    assert read_json(tmp_path / "r.json") == record
    lines = (tmp_path / "r.json").read_text().splitlines()
    assert sum('"material": "wood"' in line for line in lines) == 5  # each answer on its own line
    assert any(line.strip().startswith('"001":') for line in lines)  # each view on its own line


@pytest.mark.parametrize("value", [[1, 2], "text", 3, {}, {1: "int key"}])
def test_anything_json_writes_round_trips(value):
    assert json.loads(dumps_lines(value)) == json.loads(json.dumps(value))


def test_a_nan_is_refused_as_json_refuses_it():
    with pytest.raises(ValueError):
        dumps_lines({"answers": [{"confidence": math.nan}]})
