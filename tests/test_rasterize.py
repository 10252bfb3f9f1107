import json
import math
import shutil
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

import factories as f
from physlabel.ingest import ingest
from physlabel.physics import part_physics
from physlabel.shards import decode_row, iter_rows, shard_files
from physlabel.stages.rasterize import RasterizeConfig, rasterize
from physlabel.workspace import Workspace


def _workspace(tmp_path, n=3, views=3):
    for i in range(n):
        f.folder_object(tmp_path / "src", f"obj{i:02d}", views=views)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    return Workspace.open(tmp_path / "ws")


def _rows(ws):
    return list(iter_rows(shard_files(ws.root / "shards" / "data")))


def test_raw_labels_painted_with_physics(tmp_path):
    ws = _workspace(tmp_path, n=2)
    for o in ws.object_ids():
        f.label_records(ws, o, {1: "rubber", 2: None}, shore=(50, 70, "A"))
    report = rasterize(ws, progress=False)
    assert report.counts["done"] == 2
    rows = _rows(ws)
    assert len(rows) == 6
    expected = part_physics(ws.materials["rubber"], 60, "A")
    for row in rows:
        maps = decode_row(row)
        truth = f.part_map(int(row["view"]))
        only1 = truth == 1
        assert np.allclose(maps["friction"][only1], expected.friction)
        assert np.allclose(maps["youngs_modulus"][only1], expected.youngs_modulus, rtol=1e-6)
        assert np.allclose(maps["shore"][only1], 60.0) and np.allclose(maps["bulk_modulus"][only1], expected.bulk_modulus, rtol=1e-6)
        # the low-confidence part is invalid (NaN), never zero; background is not foreground
        assert np.isnan(maps["density"][truth == 2]).all()
        assert not maps["mask"][truth == 0].any() and maps["mask"][truth > 0].all()
        assert (maps["material_id"][only1] == ws.materials["rubber"].id).all()
        assert row["mass_kg"] == 1.5 and len(row["K"]) == 9 and len(row["c2w"]) == 16


def test_shards_load_in_datasets_with_images_and_arrays(tmp_path):
    datasets = pytest.importorskip("datasets")
    ws = _workspace(tmp_path, n=4)
    rasterize(ws, RasterizeConfig(labels="gt"), progress=False)
    ds = datasets.load_dataset("parquet", data_dir=str(ws.root / "shards" / "data"))
    total = sum(len(ds[s]) for s in ds)
    assert total == 12
    split = next(iter(ds))
    row = ds[split][0]
    assert row["image"].size == (f.W, f.H)  # decoded as an image
    maps = decode_row(row)
    wood = part_physics(ws.materials["wood"], 60, "D")
    truth = f.part_map(int(row["view"]))
    assert np.allclose(maps["density"][truth == 1], wood.density)
    assert maps["image"].shape == (f.H, f.W, 3)


def test_splits_are_disjoint_and_shards_bounded(tmp_path):
    ws = _workspace(tmp_path, n=12, views=2)
    rasterize(ws, RasterizeConfig(labels="gt", shard_size=5), progress=False)
    files = shard_files(ws.root / "shards" / "data")
    seen = {}
    for path in files:
        table = pq.read_table(path, columns=["object_id", "split"])
        assert table.num_rows <= 5
        split = path.name.split("-")[0]
        assert set(table.column("split").to_pylist()) == {split}
        for o in table.column("object_id").to_pylist():
            assert seen.setdefault(o, split) == split
        n_of = int(path.stem.split("-of-")[1])
        assert n_of == len([p for p in files if p.name.startswith(split + "-")])
    card = (ws.root / "shards" / "README.md").read_text()
    assert "label_index" in card and json.loads((ws.root / "shards" / "dataset_info.json").read_text())["splits"]


def test_rerun_skips_and_stale_inputs_are_rewritten(tmp_path):
    ws = _workspace(tmp_path, n=2)
    for o in ws.object_ids():
        f.label_records(ws, o, {1: "wood", 2: "steel"})
    rasterize(ws, progress=False)
    again = rasterize(ws, progress=False)
    assert again.counts["skipped"] == 2 and again.counts["done"] == 0
    f.label_records(ws, "obj00", {1: "glass", 2: "steel"})
    third = rasterize(ws, progress=False)
    assert third.counts["done"] >= 1
    glass = [r for r in _rows(ws) if r["object_id"] == "obj00"]
    assert all("glass" in r["material"] for r in glass)


def _shard_content(ws):
    # NaN marks invalid entries; repr() makes them comparable
    return [repr((r["object_id"], r["view"], r["material"], r["friction"], r["youngs_modulus"], r["label_index"]["bytes"],
                  r["image"]["bytes"])) for r in _rows(ws)]


def test_killed_rasterize_resumes_to_identical_shards(tmp_path):
    ws = _workspace(tmp_path, n=30, views=2)
    reference = tmp_path / "reference"
    shutil.copytree(ws.root, reference)
    rasterize(Workspace.open(reference), RasterizeConfig(labels="gt", shard_size=1), progress=False)
    cmd = [sys.executable, "-m", "physlabel.cli.main", "rasterize", str(ws.root), "--labels", "gt",
           "--shard-size", "1", "-q"]
    data = ws.root / "shards" / "data"
    assert f.kill_when(cmd, data, "*.parquet", 3), "rasterize finished before it could be killed"
    partial = len(list(data.glob("*.parquet")))
    assert 3 <= partial < 30
    # every file a killed run left under a final name is a complete Parquet file
    for path in data.glob("*.parquet"):
        pq.read_metadata(path)
    report = rasterize(ws, RasterizeConfig(labels="gt", shard_size=1), progress=False)
    assert report.counts["skipped"] >= partial - 1
    assert _shard_content(ws) == _shard_content(Workspace.open(reference))


def test_status_reports_rasterized_objects(tmp_path, cli_run):
    ws = _workspace(tmp_path, n=2)
    cli_run("rasterize", ws.root, "--labels", "gt", "-q")
    out = json.loads(cli_run("status", ws.root, "--json").output)
    assert out["stages"]["rasterize"]["done"] == 2 and out["stages"]["ingest"]["done"] == 2
    assert out["stages"]["segment"]["pending"] == 2  # upstream done, not run yet
    assert out["stages"]["query"]["blocked"] == 2  # waits for segment
    assert set(out["stages"]["query"]["details"]["blocked"].values()) == {"by segment (pending)"}


def test_score_maps_against_ground_truth(tmp_path, cli_run):
    ws = _workspace(tmp_path, n=2)
    for o in ws.object_ids():
        f.label_records(ws, o, {1: "wood", 2: "wood"}, shore=(60, 60, "D"))  # part 2 is really rubber
    rasterize(ws, progress=False)
    out = json.loads(cli_run("score", ws.root, "--json").output)
    assert out["materials"]["raw"]["accuracy"] == pytest.approx(0.5)
    maps = out["maps"]
    assert maps["coverage"] == pytest.approx(1.0)
    rubber, wood = ws.materials["rubber"], ws.materials["wood"]
    frac_rubber = sum((f.part_map(v) == 2).sum() for v in range(3)) / sum((f.part_map(v) > 0).sum() for v in range(3))
    expected = frac_rubber * abs(wood.density.typ - rubber.density.typ)
    assert maps["properties"]["density"]["ADE"] == pytest.approx(expected, rel=1e-6)
    assert out["segmentation"]["mean_best_iou"] == pytest.approx(1.0)


def test_outputs_are_readable_by_others(tmp_path):
    import os
    import stat

    ws = _workspace(tmp_path, n=1)
    rasterize(ws, RasterizeConfig(labels="gt"), progress=False)
    umask = os.umask(0)
    os.umask(umask)
    for path in [*shard_files(ws.root / "shards" / "data"), ws.root / "objects" / "obj00" / "object.json"]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, path


def test_shards_are_the_same_bytes_whatever_the_thread_count(tmp_path):
    ws = _workspace(tmp_path, n=9, views=2)
    for o in ws.object_ids()[:-1]:
        f.label_records(ws, o, {1: "wood", 2: None})
    f.segment_record(ws, ws.object_ids()[-1])  # not queried yet: left out, the others go on
    files = {}
    for threads in (1, 3):
        report = rasterize(ws, RasterizeConfig(shard_size=4), force=True, progress=False, threads=threads)
        assert report.counts["done"] == 8
        files[threads] = {p.name: p.read_bytes() for p in shard_files(ws.root / "shards" / "data")}
    assert files[1] == files[3] and len(files[1]) >= 2


def _reference_index(fg, parts):
    """Palette positions the slow way: ids in the foreground ascending, then one entry for
    foreground pixels without a part; background 0."""
    ids = sorted(int(i) for i in np.unique(parts[fg]) if i > 0)
    index = np.zeros(parts.shape, np.int64)
    for k, pid in enumerate(ids, 1):
        index[fg & (parts == pid)] = k
    index[fg & (parts <= 0)] = len(ids) + 1
    return index, ids


@pytest.mark.parametrize("case", range(40))
def test_paint_view_index_and_whether_it_is_the_part_map(case):
    from physlabel.material_table import load_table
    from physlabel.stages.rasterize import PhysicsCache, paint_view

    rng = np.random.default_rng(case)
    dtype = [np.uint8, np.uint16, np.int32][case % 3]
    k = int(rng.integers(1, 6))
    ids = np.arange(1, k + 1) if case % 4 else rng.choice(np.arange(1, 40), k, replace=False)
    parts = rng.choice(np.concatenate([[0], ids]), (24, 32)).astype(dtype)
    fg = parts > 0
    if case % 5 == 1:  # foreground without a part (orphans)
        fg |= rng.random(fg.shape) < 0.1
    if case % 5 == 2:  # parts outside the foreground
        fg &= rng.random(fg.shape) < 0.9
    index, palette, is_part_map = paint_view(fg, parts, {}, PhysicsCache(load_table(), "report"))
    ref, ref_ids = _reference_index(fg, parts)
    assert np.array_equal(index.astype(np.int64), ref)
    assert [e.part_id for e in palette[1:len(ref_ids) + 1]] == ref_ids
    assert is_part_map == bool(np.array_equal(ref, parts.astype(np.int64)))


def test_index_png_reused_from_the_stored_part_map_is_what_encoding_gives(tmp_path, monkeypatch):
    import physlabel.stages.rasterize as rast

    ws = _workspace(tmp_path, n=3, views=2)
    for o in ws.object_ids():
        f.label_records(ws, o, {1: "wood", 2: None})
    shards = {}
    for reuse in (True, False):
        if not reuse:
            monkeypatch.setattr(rast, "is_plain_8bit_png", lambda data: False)
        rasterize(ws, force=True, progress=False, threads=1)
        shards[reuse] = {p.name: p.read_bytes() for p in shard_files(ws.root / "shards" / "data")}
    assert shards[True] == shards[False]
    stored = {(o, v["name"]): ws.object_file(o, v["gt_parts"]).read_bytes()
              for o in ws.object_ids() for v in ws.object_record(o)["views"]}
    # the factories' maps are parts 1..k covering the foreground: every index PNG is the stored file
    rows = _rows(ws)
    assert len(rows) == 6 and all(row["label_index"]["bytes"] == stored[(row["object_id"], row["view"])] for row in rows)


def _drop_cover_flags(ws):
    """The records as a workspace written before the cover flags reads them."""
    for o in ws.object_ids():
        rec = ws.object_record(o)
        for v in rec["views"]:
            v.pop("gt_covers_mask", None)
        (ws.object_dir(o) / "object.json").write_text(json.dumps(rec))


def _masks_beyond_the_parts(root, views):
    """masks/ for a factory object, each reaching 2 px beyond its parts: foreground in no part."""
    import cv2

    (root / "masks").mkdir()
    for v in range(views):
        mask = cv2.dilate((f.part_map(v) > 0).astype(np.uint8) * 255, np.ones((5, 5), np.uint8))
        f.write_png(root / "masks" / f"{v:03d}.png", mask)


def test_ingest_says_whether_the_ground_truth_covers_the_mask(tmp_path):
    f.folder_object(tmp_path / "src", "covered", views=2)
    _masks_beyond_the_parts(f.folder_object(tmp_path / "src", "wider", views=2), 2)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    for o, expected in (("covered", True), ("wider", False)):
        for v in ws.object_record(o)["views"]:
            assert v["gt_covers_mask"] is expected, (o, v["name"])


@pytest.mark.parametrize("wider", [False, True])
def test_gt_shards_are_the_same_with_or_without_the_cover_flags(tmp_path, wider):
    root = f.folder_object(tmp_path / "src", "obj", views=3)
    if wider:
        _masks_beyond_the_parts(root, 3)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    shards = []
    for drop in (False, True):
        if drop:
            _drop_cover_flags(ws)
        rasterize(ws, RasterizeConfig(labels="gt"), force=True, progress=False, threads=1)
        shards.append(_rows(ws))  # the rows: the file's metadata holds the records' fingerprint
    assert len(shards[0]) == 3 and repr(shards[0]) == repr(shards[1])  # repr: NaN entries compare equal
    # foreground beyond the parts stays foreground without a label (mask True, values NaN)
    for row in _rows(ws):
        maps = decode_row(row)
        outside = maps["mask"] & (f.part_map(int(row["view"])) == 0)
        assert outside.any() == wider and np.isnan(maps["friction"][outside]).all()
