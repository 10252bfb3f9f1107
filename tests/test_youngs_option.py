"""`rasterize --youngs`: the report's Shore-derived E by default, the table's per-material setting on request."""
import numpy as np

import factories as f
from physlabel.ingest import ingest
from physlabel.shards import decode_row, iter_rows, shard_files
from physlabel.workspace import Workspace


def _wood_and_rubber_e(ws):
    wood, rubber = set(), set()
    for row in iter_rows(shard_files(ws.root / "shards" / "data")):
        maps = decode_row(row, with_image=False)
        truth = f.part_map(int(row["view"]))
        wood |= set(np.unique(maps["youngs_modulus"][(truth == 1) & maps["valid"]]).tolist())
        rubber |= set(np.unique(maps["youngs_modulus"][(truth == 2) & maps["valid"]]).tolist())
    return wood, rubber


def test_rasterize_youngs_default_and_table_option(tmp_path, cli_run):
    for i in range(2):
        f.folder_object(tmp_path / "src", f"obj{i}", views=2)  # ground truth: wood D60, rubber A50
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    table = ws.materials
    cli_run("rasterize", ws.root, "--labels", "gt", "-q")
    wood, rubber = _wood_and_rubber_e(ws)
    assert wood == {np.float32(table["wood"].youngs_modulus.min)}  # D60 -> 117 MPa, clipped up
    default_rubber = rubber
    out = cli_run("rasterize", ws.root, "--labels", "gt", "--youngs", "table", "-q").output
    assert "2 done, 0 already finished" in out  # another derivation: the shards are stale
    wood, rubber = _wood_and_rubber_e(ws)
    assert wood == {np.float32(table["wood"].youngs_modulus.typ)}
    assert rubber == default_rubber and len(rubber) == 1  # Shore materials: the same either way
    assert ws.read_report("rasterize")["config"]["youngs"] == "table"
    bad = cli_run("rasterize", ws.root, "--youngs", "typical", ok=False)
    assert bad.exit_code == 2
