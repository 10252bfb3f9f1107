"""Rasterize tells the truth about what its shards hold: a shard written without an object
that failed is not current, and a view whose part map should exist but does not fails its
object instead of vanishing from the shard."""
import json
import shutil

import pytest

import factories as f
from physlabel.shards import iter_rows, shard_files
from physlabel.stages.rasterize import RasterizeConfig, rasterize
from physlabel.status import workspace_status


def _workspace(tmp_path, n=3, views=3, labels=True):
    ws = f.ingested(tmp_path, n, views)
    if labels:
        for o in ws.object_ids():
            f.label_records(ws, o, {1: "wood", 2: "steel"})
    return ws


def _views_in_shards(ws):
    return sorted((r["object_id"], r["view"]) for r in iter_rows(shard_files(ws.root / "shards" / "data"),
                                                                   columns=["object_id", "view"]))


def _rasterize_status(ws):
    return workspace_status(ws)["stages"]["rasterize"]


def _shard_bytes(ws):
    return {p.name: p.read_bytes() for p in shard_files(ws.root / "shards" / "data")}


def _view_file(ws, object_id, view, key):
    entry = next(v for v in ws.object_record(object_id)["views"] if v["name"] == view)
    return ws.object_file(object_id, entry[key])


def test_object_that_failed_is_written_once_its_input_is_back(tmp_path):
    ws = _workspace(tmp_path)
    image = _view_file(ws, "obj00", "001", "image")
    kept = tmp_path / "kept.png"
    shutil.move(image, kept)
    first = rasterize(ws, progress=False)
    assert first.counts["failed"] == 1 and first.counts["done"] == 2
    assert "obj00" not in {o for o, _ in _views_in_shards(ws)}

    shutil.move(kept, image)
    second = rasterize(ws, progress=False)
    assert second.counts["failed"] == 0 and second.counts["done"] >= 1
    assert [v for o, v in _views_in_shards(ws) if o == "obj00"] == ["000", "001", "002"]
    state = _rasterize_status(ws)
    assert state["done"] == 3 and state["failed"] == 0 and state["failures"] == {}
    info = json.loads((ws.root / "shards" / "dataset_info.json").read_text())
    assert sum(c["objects"] for c in info["splits"].values()) == 3

    # shards that hold every object of their plan are skipped and left as they are
    before = _shard_bytes(ws)
    third = rasterize(ws, progress=False)
    assert third.counts["skipped"] == 3 and third.counts["done"] == 0
    assert _shard_bytes(ws) == before


def _shard_files_written(ws):
    """name -> (inode, mtime): an atomic rewrite gives a new inode even for the same bytes."""
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in shard_files(ws.root / "shards" / "data")}


def test_object_that_fails_again_is_failed_again_with_its_reason(tmp_path):
    ws = _workspace(tmp_path)
    _view_file(ws, "obj00", "001", "image").unlink()
    rasterize(ws, progress=False)
    written = _shard_files_written(ws)
    again = rasterize(ws, progress=False)
    assert again.counts["failed"] == 1
    assert any("001.png" in reason for reason in again.reasons)
    # tried again, it failed again: its shard, which holds the others, is left as it was
    assert _shard_files_written(ws) == written
    assert again.counts["skipped"] == 2 and again.counts["done"] == 0
    state = _rasterize_status(ws)
    assert state["failed"] == 1 and state["done"] == 2 and "001.png" in state["failures"]["obj00"]
    # the dataset card counts the objects its shards hold, not the ones planned
    info = json.loads((ws.root / "shards" / "dataset_info.json").read_text())
    assert sum(c["objects"] for c in info["splits"].values()) == 2


@pytest.mark.parametrize("damage", ["missing", "unreadable"])
def test_part_map_that_should_exist_fails_its_object(tmp_path, damage):
    ws = _workspace(tmp_path)
    rasterize(ws, progress=False)
    parts = ws.object_dir("obj01") / ws.read_record("segment", "obj01")["views"]["000"]["parts"]
    if damage == "missing":
        parts.unlink()
    else:
        parts.write_bytes(b"not a png")
    report = rasterize(ws, force=True, progress=False)
    assert report.counts["failed"] == 1 and report.counts["done"] == 2
    (reason,) = report.reasons
    assert "view 000" in reason and "000.parts.png" in reason and "\n" not in reason
    assert "obj01" not in {o for o, _ in _views_in_shards(ws)}
    state = _rasterize_status(ws)
    assert state["failed"] == 1 and state["failures"]["obj01"] == reason


def test_ground_truth_part_map_that_should_exist_fails_its_object(tmp_path):
    ws = _workspace(tmp_path, labels=False)
    _view_file(ws, "obj02", "002", "gt_parts").unlink()
    report = rasterize(ws, RasterizeConfig(labels="gt"), progress=False)
    assert report.counts["failed"] == 1
    (reason,) = report.reasons
    assert "view 002" in reason and "gt_parts" in reason
    assert "obj02" not in {o for o, _ in _views_in_shards(ws)}


def test_views_segment_failed_on_are_left_out_and_counted(tmp_path):
    ws = _workspace(tmp_path)
    segment = ws.read_record("segment", "obj00")
    segment["views"]["001"] = {"status": "failed", "reason": "no parts found"}
    ws.write_record("segment", "obj00", segment)
    query = ws.read_record("query", "obj00")  # made from the segment record as it is now
    query["upstream"] = ws.record_fingerprint("segment", "obj00")
    ws.write_record("query", "obj00", query)
    report = rasterize(ws, progress=False)
    assert report.counts["done"] == 3 and report.counts["failed"] == 0
    assert [v for o, v in _views_in_shards(ws) if o == "obj00"] == ["000", "002"]
    assert "1 view left out" in report.summary() and "no parts found" in report.summary()
    saved = ws.read_report("rasterize")["views_left_out"]
    assert saved["count"] == 1 and list(saved["reasons"]) == ["segment failed: no parts found"]


def test_cli_exit_status_and_status_after_a_failed_object_comes_back(tmp_path, cli_run):
    ws = _workspace(tmp_path)
    parts = ws.object_dir("obj01") / ws.read_record("segment", "obj01")["views"]["002"]["parts"]
    kept = tmp_path / "kept.png"
    shutil.move(parts, kept)
    failed = cli_run("rasterize", ws.root, "-q")  # bad input: recorded, exit 0 (docs/workspace.md)
    assert "1 failed" in failed.output and "view 002" in failed.output
    out = json.loads(cli_run("status", ws.root, "--json").output)["stages"]["rasterize"]
    assert out["failed"] == 1 and "view 002" in out["failures"]["obj01"]

    shutil.move(kept, parts)
    fixed = cli_run("rasterize", ws.root, "-q")
    assert "0 failed" in fixed.output and "3 already finished" not in fixed.output
    out = json.loads(cli_run("status", ws.root, "--json").output)["stages"]["rasterize"]
    assert out["done"] == 3 and out["failed"] == 0


def test_shard_whose_objects_all_failed_is_painted_on_the_pool_once_they_are_back(tmp_path, monkeypatch):
    """Retrying a current shard's missing objects stops at the first success: the rest are
    painted with the shard on the pool, a window at a time, not all up front in the main
    thread with every object's rows held (it did: all 12 before the first row)."""
    import threading

    import physlabel.stages.rasterize as r

    ws = _workspace(tmp_path, n=12, views=2)
    images = [ws.object_file(o, v["image"]) for o in ws.object_ids() for v in ws.object_record(o)["views"]]
    for image in images:  # say the image folder was not mounted on the first run
        shutil.move(image, image.with_suffix(".kept"))
    assert rasterize(ws, progress=False, threads=2).counts["failed"] == 12
    for image in images:
        shutil.move(image.with_suffix(".kept"), image)
    on_main_thread = []
    paint = r._paint_object
    monkeypatch.setattr(r, "_paint_object", lambda *a: (on_main_thread.append(
        threading.current_thread() is threading.main_thread()), paint(*a))[1])
    again = rasterize(ws, progress=False, threads=2)
    assert again.counts["done"] == 12 and again.counts["failed"] == 0
    assert sum(on_main_thread) <= 3  # one retried per shard (train, validation, test)
    assert len(on_main_thread) == 12  # and none painted twice
