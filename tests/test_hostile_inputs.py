"""Hostile source folders and corrupt files: each case states its exact outcome (which items
fail with which reason, that the rest finishes), and that nothing outside the source folder
is read and nothing outside the workspace is written, watched with an audit hook on every
`open` (file permissions prove nothing when the tests run as root)."""
from __future__ import annotations

import contextlib
import errno
import gzip
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from PIL import Image

import factories as f
from physlabel.errors import UserError
from physlabel.ingest import ingest
from physlabel.workspace import Workspace

EXE = str(Path(sys.executable).with_name("physlabel"))
SYSTEM_FILES = ("/etc/passwd", "/etc/hostname")

# --- the watch: one audit hook for the whole session (hooks cannot be removed) ----------
_WATCH: dict | None = None
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC


def _under(path: str, roots: list[str]) -> bool:
    return any(path == r or path.startswith(r.rstrip(os.sep) + os.sep) for r in roots)


def _audit(event: str, args: tuple) -> None:
    watch = _WATCH
    if watch is None or event != "open" or isinstance(args[0], int) or args[0] is None:
        return
    path, _mode, flags = args
    try:
        real = os.path.realpath(os.fsdecode(path))  # where the open lands, links followed
    except (TypeError, ValueError):
        return
    if (flags or 0) & _WRITE_FLAGS:
        if not _under(real, watch["may_write"]) and "__pycache__" not in real:
            watch["writes"].append(real)
    elif _under(real, watch["must_not_read"]):
        watch["reads"].append(real)


sys.addaudithook(_audit)


@contextlib.contextmanager
def watched(*, must_not_read: list[Path | str], may_write: list[Path | str]):
    """Record opens for reading under `must_not_read` and for writing outside `may_write`."""
    global _WATCH
    watch = {"must_not_read": [os.path.realpath(p) for p in must_not_read],
             "may_write": [os.path.realpath(p) for p in may_write], "reads": [], "writes": []}
    _WATCH = watch
    try:
        yield watch
    finally:
        _WATCH = None


def test_the_watch_sees_reads_and_writes(tmp_path):
    """The hook itself: a read through a link and a write elsewhere are both recorded."""
    (tmp_path / "secret").write_text("x")
    (tmp_path / "link").symlink_to(tmp_path / "secret")
    with watched(must_not_read=[tmp_path / "secret"], may_write=[tmp_path / "ws"]) as w:
        (tmp_path / "link").read_text()
        (tmp_path / "other").write_text("y")
    assert w["reads"] == [str(tmp_path / "secret")] and w["writes"] == [str(tmp_path / "other")]


# --- the outside world every case may try to reach --------------------------------------
def outside_folder(tmp_path: Path) -> Path:
    out = tmp_path / "outside"
    obj = f.folder_object(out, "objdir", views=3)  # a complete object, for links to whole folders
    f.write_png(out / "secret.png", f.view_rgba(f.part_map(0), 9))
    f.write_png(out / "mask.png", (f.part_map(0) > 0).astype(np.uint8) * 255)
    f.write_png(out / "parts.png", f.part_map(0))
    np.save(out / "depth.npy", np.full((f.H, f.W), 2.0, np.float32))
    (out / "cameras.json").write_text((obj / "cameras.json").read_text())
    (out / "meta.json").write_text(json.dumps({"mass_kg": 1.0}))
    (out / "parts.json").write_text(json.dumps({"parts": f.GT_PARTS}))
    os.symlink(obj / "depth", out / "depthdir")
    return out


def _link(path: Path, target: Path | str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() or path.is_symlink():
        path.unlink()
    os.symlink(target, path)


def _one_view(src: Path, object_id: str) -> Path:
    return f.folder_object(src, object_id, views=1, gt=False)


def _set_camera(root: Path, view: str, **entry) -> None:
    cams = json.loads((root / "cameras.json").read_text())
    cams["views"][view].update(entry)
    (root / "cameras.json").write_text(json.dumps(cams))


# Each case builds its objects beside a good one and returns
#   {object_id: reason needle} for failed objects, and
#   {object_id: {view: reason needle}} for objects that finish with failed views.
def case_view_links_outside(src, out):
    _link(f.folder_object(src, "lnk") / "001.png", out / "secret.png")
    return {}, {"lnk": {"001": "escapes its folder"}}


def case_view_links_to_system_file(src, out):
    _link(_one_view(src, "passwd") / "000.png", "/etc/passwd")
    return {"passwd": "escapes its folder"}, {}


def case_dangling_view_link(src, out):
    _link(f.folder_object(src, "dangle") / "002.png", out / "nothing-here.png")
    return {}, {"dangle": {"002": "escapes its folder"}}


def case_mask_links_outside(src, out):
    _link(f.folder_object(src, "mask") / "masks" / "000.png", out / "mask.png")
    return {}, {"mask": {"000": "escapes its folder"}}


def case_depth_links_outside(src, out):
    _link(f.folder_object(src, "depth") / "depth" / "001.npy", out / "depth.npy")
    return {}, {"depth": {"001": "escapes its folder"}}


def case_depth_folder_links_outside(src, out):
    root = f.folder_object(src, "depthdir", views=2)
    for p in (root / "depth").iterdir():
        p.unlink()
    (root / "depth").rmdir()
    _link(root / "depth", out / "depthdir")
    return {"depthdir": "escapes its folder"}, {}


def case_part_map_links_outside(src, out):
    _link(f.folder_object(src, "gtmap") / "gt" / "parts" / "002.png", out / "parts.png")
    return {}, {"gtmap": {"002": "escapes its folder"}}


def case_cameras_json_links_outside(src, out):
    _link(f.folder_object(src, "cams") / "cameras.json", out / "cameras.json")
    return {"cams": "escapes its folder"}, {}


def case_meta_json_links_outside(src, out):
    _link(f.folder_object(src, "meta") / "meta.json", out / "meta.json")
    return {"meta": "escapes its folder"}, {}


def case_parts_json_links_outside(src, out):
    _link(f.folder_object(src, "gtjson") / "gt" / "parts.json", out / "parts.json")
    return {"gtjson": "escapes its folder"}, {}


def case_links_inside_are_followed(src, out):
    root = f.folder_object(src, "inner")
    _link(root / "001.png", "000.png")
    _link(root / "masks" / "000.png", "../002.png")
    return {}, {"inner": {}}


def case_object_folder_links_outside(src, out):
    _link(src / "objlink", out / "objdir")
    return {"objlink": "escapes its folder"}, {}


def case_traversal_and_absolute_paths_in_cameras(src, out):
    _set_camera(f.folder_object(src, "traverse", views=2), "001", file="../../outside/secret.png")
    _set_camera(f.folder_object(src, "absolute", views=2), "001", file=str(out / "secret.png"))
    return {"traverse": "escapes its folder", "absolute": "is absolute"}, {}


def case_name_not_utf8(src, out):
    os.rename(f.folder_object(src, "to-rename", views=1), os.fsencode(src) + b"/bad\xffname")
    root = f.folder_object(src, "badview", views=2)
    (root / os.fsdecode(b"\xfe.png")).write_bytes((root / "000.png").read_bytes())
    return {"bad\\xffname": "not valid UTF-8"}, {"badview": {"\\xfe": "not a valid name"}}


def case_bad_images(src, out):
    data = (_one_view(src, "truncated") / "000.png").read_bytes()
    (src / "truncated" / "000.png").write_bytes(data[: len(data) // 3])
    (_one_view(src, "zerobyte") / "000.png").write_bytes(b"")
    (src / "bomb").mkdir()
    Image.new("1", (9000, 8000)).save(src / "bomb" / "000.png")  # 72 MP in a few kB
    (src / "onepixel").mkdir()
    Image.new("RGB", (1, 1), (200, 10, 10)).save(src / "onepixel" / "000.png")
    return {"truncated": "truncated", "zerobyte": "empty", "bomb": "too large", "onepixel": "too small"}, {}


def case_nan_and_inf_numbers(src, out):
    f.folder_object(src, "nanmass", meta={"mass_kg": float("nan")})
    f.folder_object(src, "infmass", meta={"mass_kg": float("inf")})
    root = f.folder_object(src, "nancams")
    _set_camera(root, "000", K=[[float("nan"), 0, 24], [0, 50, 24], [0, 0, 1]])
    pose = f.pose(1)
    pose[0][3] = float("inf")
    _set_camera(root, "001", c2w=pose)
    depth = np.where(f.part_map(0) > 0, 2.0, 0.0).astype(np.float32)
    depth[10, 10], depth[20, 20], depth[30, 30] = np.nan, np.inf, -1.0
    np.save(f.folder_object(src, "nandepth", views=1) / "depth" / "000.npy", depth)
    return ({"nanmass": "must be a positive number", "infmass": "must be a positive number"},
            {"nancams": {"000": "non-finite focal length", "001": "not a rigid"}, "nandepth": {}})


FOLDER_CASES = {name[5:]: fn for name, fn in dict(globals()).items() if name.startswith("case_")}


def _run_watched_ingest(tmp_path: Path, build: Callable[[Path, Path], tuple[dict, dict]], **kw):
    src, ws_path = tmp_path / "src", tmp_path / "ws"
    out = outside_folder(tmp_path)
    f.folder_object(src, "good")
    failed, partial = build(src, out)
    with watched(must_not_read=[out, *SYSTEM_FILES], may_write=[ws_path]) as w:
        ingest(src, ws_path, progress=False, **kw)
    return Workspace.open(ws_path), failed, partial, w


def _assert_outcome(ws: Workspace, failed: dict, partial: dict, watch: dict) -> None:
    failures = ws.failures("ingest")
    assert set(failures) == set(failed), failures
    for object_id, needle in failed.items():
        assert needle in failures[object_id] and "\n" not in failures[object_id], (object_id, failures[object_id])
    assert set(ws.object_ids()) == {"good", *partial}
    for object_id in ws.object_ids():
        views = {v["view"]: v["reason"] for v in ws.object_record(object_id)["failed_views"]}
        expected = partial.get(object_id, {})
        assert set(views) == set(expected), (object_id, views)
        for view, needle in expected.items():
            assert needle in views[view], (object_id, view, views[view])
    assert watch["reads"] == [], "read outside the source folder"
    assert watch["writes"] == [], "wrote outside the workspace"


@pytest.mark.parametrize("case", sorted(FOLDER_CASES))
def test_folder_layout_case(tmp_path, case):
    ws, failed, partial, watch = _run_watched_ingest(tmp_path, FOLDER_CASES[case])
    _assert_outcome(ws, failed, partial, watch)
    if case == "nan_and_inf_numbers":  # non-finite or negative depth becomes "no depth"
        view = ws.object_record("nandepth")["views"][0]
        depth = np.load(ws.object_file("nandepth", view["depth"]))
        assert np.isfinite(depth).all() and depth[10, 10] == depth[20, 20] == depth[30, 30] == 0
    if case == "links_inside_are_followed":
        rec = ws.object_record("inner")
        assert ws.object_file("inner", rec["views"][1]["image"]).read_bytes() == (tmp_path / "src/inner/000.png").read_bytes()


def test_failures_of_every_case_at_once_leave_the_rest_finished(tmp_path, cli_run):
    """All the cases in one source folder, through the CLI: one summary, no traceback."""
    src, ws_path = tmp_path / "src", tmp_path / "ws"
    out = outside_folder(tmp_path)
    f.folder_object(src, "good")
    failed, partial = {}, {}
    for build in FOLDER_CASES.values():
        a, b = build(src, out)
        failed.update(a)
        partial.update(b)
    with watched(must_not_read=[out, *SYSTEM_FILES], may_write=[ws_path]) as w:
        result = cli_run("ingest", src, ws_path, "-q")
    assert "Traceback" not in result.output and f"{len(failed)} failed" in result.output
    _assert_outcome(Workspace.open(ws_path), failed, partial, w)


# --- ABO renders --------------------------------------------------------------------------
def _abo_source(tmp_path: Path) -> tuple[Path, Path]:
    src = tmp_path / "src"
    f.abo_object(src, "GOOD", views=2)
    f.abo_object(src, "BAD", views=2)
    return src, outside_folder(tmp_path)


@pytest.mark.parametrize("what,failed,partial", [
    ("render", {}, {"BAD": {"0_1": "escapes its folder"}}),
    ("segmentation", {}, {"BAD": {"0_0": "escapes its folder"}}),
    ("metadata", {"BAD": "escapes its folder"}, {}),
    ("scene_folder", {"BAD": "escapes its folder"}, {}),
])
def test_abo_links_outside(tmp_path, what, failed, partial):
    src, out = _abo_source(tmp_path)
    jpg = out / "secret.jpg"
    Image.open(out / "secret.png").convert("RGB").save(jpg)
    bad = src / "BAD"
    if what == "render":
        _link(bad / "render" / "0" / "render_1.jpg", jpg)
    elif what == "segmentation":
        _link(bad / "segmentation" / "0" / "segmentation_0.jpg", jpg)
    elif what == "metadata":
        (out / "metadata.json").write_text((bad / "metadata.json").read_text())
        _link(bad / "metadata.json", out / "metadata.json")
    else:
        (out / "render0").mkdir()
        (out / "render0" / "render_0.jpg").write_bytes(jpg.read_bytes())
        for p in (bad / "render" / "0").iterdir():
            p.unlink()
        (bad / "render" / "0").rmdir()
        _link(bad / "render" / "0", out / "render0")
    with watched(must_not_read=[out, *SYSTEM_FILES], may_write=[tmp_path / "ws"]) as w:
        ingest(src, tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    partial = {"GOOD": {}, **partial}
    failures = ws.failures("ingest")
    assert set(failures) == set(failed) and all(n in failures[o] for o, n in failed.items()), failures
    assert set(ws.object_ids()) == set(partial)
    for object_id, views in partial.items():
        got = {v["view"]: v["reason"] for v in ws.object_record(object_id)["failed_views"]}
        assert set(got) == set(views) and all(n in got[v] for v, n in views.items()), got
    assert w["reads"] == [] and w["writes"] == []


def _listings(src: Path) -> Path:
    return src / "listings" / "metadata" / "listings_0.json.gz"


@pytest.mark.parametrize("damage,needle", [
    ("random", "cannot be read or decompressed"),
    ("truncated", "cannot be read or decompressed"),
    ("link", "escapes its folder"),
    ("folder_link", "escapes its folder"),
])
def test_abo_listings_that_cannot_be_read_stop_the_ingest(tmp_path, cli_run, damage, needle):
    src, out = _abo_source(tmp_path)
    path = _listings(src)
    data = path.read_bytes()
    if damage == "random":
        path.write_bytes(os.urandom(400))
    elif damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "folder_link":  # the default listings folder, linked out of the source
        os.rename(src / "listings", out / "listings")
        _link(src / "listings", out / "listings")
    else:
        (out / "listings_0.json.gz").write_bytes(data)
        _link(path, out / "listings_0.json.gz")
    with watched(must_not_read=[out], may_write=[tmp_path / "ws"]) as w:
        result = cli_run("ingest", src, tmp_path / "ws", "-q", ok=False)
    assert result.exit_code == 2 and "Traceback" not in result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "listings_0.json.gz" in lines[0] and needle in lines[0], result.output
    assert not (tmp_path / "ws").exists(), "stopped before anything was written"
    assert w["reads"] == [] and w["writes"] == []


def test_abo_listing_lines_that_are_not_records_are_skipped_and_counted(tmp_path, caplog):
    src, _ = _abo_source(tmp_path)
    with gzip.open(_listings(src), "ab") as g:
        g.write(b"{not json\n\xff\xfe\xfd\n[1, 2]\n")
    ingest(src, tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    assert ws.object_record("GOOD")["mass_kg"] == pytest.approx(2.5 * 0.45359237)
    assert ws.object_record("BAD")["mass_kg"] == pytest.approx(2.5 * 0.45359237)
    assert any("listings_0.json.gz: 3 unreadable lines skipped" in r.getMessage() for r in caplog.records)


def test_abo_split_file_that_is_not_text_stops_the_ingest(tmp_path, cli_run):
    src, _ = _abo_source(tmp_path)
    (src / "train_test_split.csv").write_bytes(b"GOOD,TRAIN\n\xff\xfe,TEST\n")
    result = cli_run("ingest", src, tmp_path / "ws", "-q", ok=False)
    assert result.exit_code == 2 and "train_test_split.csv" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "ws").exists()


# --- ABO-500 ------------------------------------------------------------------------------
def _abo500_source(tmp_path: Path) -> tuple[Path, Path]:
    src = tmp_path / "src"
    f.abo500_scene(src, "GOOD_A", split="train")
    f.abo500_scene(src, "BAD_A", split="test")
    return src, outside_folder(tmp_path)


@pytest.mark.parametrize("name,content,needle", [
    ("splits.json", "{\n", "not valid JSON"),
    ("splits.json", "[]", "must hold a JSON object"),
    ("splits.json", '{"train": "GOOD_A"}', "must list scene names"),
    ("filtered_product_weights.json", "{\"GOOD\": 3.2,", "not valid JSON"),
    ("filtered_product_weights.json", '{"GOOD": "heavy"}', "not a number"),
    ("splits.json", None, "escapes its folder"),
])
def test_abo500_malformed_shared_file_stops_before_any_object(tmp_path, cli_run, name, content, needle):
    src, out = _abo500_source(tmp_path)
    if content is None:
        (out / name).write_text((src / name).read_text())
        _link(src / name, out / name)
    else:
        (src / name).write_text(content)
    with watched(must_not_read=[out], may_write=[tmp_path / "ws"]) as w:
        result = cli_run("ingest", src, tmp_path / "ws", "--layout", "abo500", "-q", ok=False)
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert name in lines[0] and needle in lines[0] and "rerun" in lines[0], lines[0]
    assert not (tmp_path / "ws").exists(), "no object is written"
    assert w["reads"] == [] and w["writes"] == []


@pytest.mark.parametrize("what,failed,partial", [
    ("image", {}, {"BAD_A": {"frame1": "escapes its folder"}}),
    ("transforms", {"BAD_A": "escapes its folder"}, {}),
    ("traversal", {"BAD_A": "escapes its folder"}, {}),
    ("absolute", {}, {"BAD_A": {"frame1": "is absolute"}}),
    ("nan_weight", {"BAD_A": "must be a positive number"}, {}),
])
def test_abo500_links_and_paths_outside(tmp_path, what, failed, partial):
    src, out = _abo500_source(tmp_path)
    scene = src / "scenes" / "BAD_A"
    tf = json.loads((scene / "transforms.json").read_text())
    if what == "image":
        _link(scene / "images" / "frame_00001.png", out / "secret.png")
    elif what == "transforms":
        (out / "transforms.json").write_text(json.dumps(tf))
        _link(scene / "transforms.json", out / "transforms.json")
    elif what == "traversal":
        tf["frames"][0]["file_path"] = tf["frames"][1]["file_path"] = "../../../outside/secret.png"
    elif what == "absolute":
        tf["frames"][1]["file_path"] = str(out / "secret.png")
    else:
        (src / "filtered_product_weights.json").write_text(json.dumps({"GOOD": 3.2, "BAD": float("nan")}))
    if what in ("traversal", "absolute"):
        (scene / "transforms.json").write_text(json.dumps(tf))
    with watched(must_not_read=[out], may_write=[tmp_path / "ws"]) as w:
        ingest(src, tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    failures = ws.failures("ingest")
    assert set(failures) == set(failed) and all(n in failures[o] for o, n in failed.items()), failures
    partial = {"GOOD_A": {}, **partial}
    assert set(ws.object_ids()) == set(partial)
    for object_id, views in partial.items():
        got = {v["view"]: v["reason"] for v in ws.object_record(object_id)["failed_views"]}
        assert set(got) == set(views) and all(n in got[v] for v, n in views.items()), got
    assert w["reads"] == [] and w["writes"] == []


# --- corrupt files the later stages read ---------------------------------------------------
def _small_workspace(tmp_path: Path, n: int = 2, *, segmented: bool = False) -> Path:
    for i in range(n):
        f.folder_object(tmp_path / "src", f"obj{i}", views=2)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    if segmented:
        ws = Workspace.open(tmp_path / "ws")
        for object_id in ws.object_ids():
            f.segment_record(ws, object_id)
    return tmp_path / "ws"


def _one_error_line(result, *needles: str) -> str:
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    # (a progress bar may precede the error on its line)
    lines = [l[l.index("physlabel: error: "):] for l in result.output.splitlines() if "physlabel: error: " in l]
    assert len(lines) == 1 and result.output.count("\n") <= 2, result.output
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@pytest.mark.parametrize("content", [b"", b'{"format": 1, "source": ', b"\xff\xfe", b"[1]"])
def test_corrupt_workspace_json_names_itself(tmp_path, cli_run, content):
    ws = _small_workspace(tmp_path)
    (ws / "workspace.json").write_bytes(content)
    for args in (("status", ws), ("segment", ws, "-q"), ("ingest", tmp_path / "src", ws, "-q")):
        _one_error_line(cli_run(*args, ok=False), f"{ws / 'workspace.json'} is corrupt", "rerun")
    assert (ws / "workspace.json").read_bytes() == content, "left for the person to restore"


@pytest.mark.parametrize("damage", ["truncated", "random"])
def test_corrupt_model_cache_is_moved_aside_and_rebuilt(tmp_path, cli_run, caplog, damage):
    ws = _small_workspace(tmp_path, segmented=True)
    # a separate process, so its connections are closed and the cache is one complete file
    subprocess.run([EXE, "query", str(ws), "-q", "--backend", "mock"], check=True, capture_output=True)
    cache = next((ws / "cache").glob("*.sqlite"))
    data = cache.read_bytes()
    assert not cache.with_name(cache.name + "-wal").exists() and len(data) > 8192
    bad = data[: len(data) // 2] if damage == "truncated" else os.urandom(len(data))
    cache.write_bytes(bad)
    result = cli_run("query", ws, "-q", "--backend", "mock", "--force")
    assert "Traceback" not in result.output and "0 failed" in result.output and "4 done" not in result.output
    assert not Workspace.open(ws).failures("query")
    moved = [r.getMessage() for r in caplog.records if "moved it to" in r.getMessage()]
    assert len(moved) == 1, moved
    aside = Path(moved[0].split("moved it to ")[1].split(" and ")[0])
    assert aside.parent == cache.parent and aside.read_bytes() == bad
    import sqlite3
    with contextlib.closing(sqlite3.connect(cache)) as conn:
        assert conn.execute("SELECT COUNT(*) FROM calls").fetchone()[0] > 0, "rebuilt with the new calls"


def _damaged(data: bytes, damage: str) -> bytes:
    if damage == "empty":
        return b""
    if damage == "truncated":
        return data[: len(data) // 2]
    if damage == "footerless":
        return data[:-8]
    middle = len(data) // 3  # bit-flipped: one bit in the middle of the data pages
    return data[:middle] + bytes([data[middle] ^ 0x10]) + data[middle + 1:]


DAMAGES = ["empty", "truncated", "footerless", "bitflip"]


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory) -> Path:
    from physlabel.training.synthetic import write_synthetic_shards

    return write_synthetic_shards(tmp_path_factory.mktemp("shards") / "data", train=8, validation=4, size=28, seed=1)


def _copy_with_damage(shard_dir: Path, dest: Path, split: str, damage: str) -> Path:
    dest.mkdir(parents=True)
    for p in shard_dir.glob("*.parquet"):
        (dest / p.name).write_bytes(p.read_bytes())
    victim = sorted(dest.glob(f"{split}-*.parquet"))[0]
    victim.write_bytes(_damaged(victim.read_bytes(), damage))
    return victim


@pytest.mark.parametrize("damage", DAMAGES)
def test_train_on_a_corrupt_shard_stops_naming_it(tmp_path, cli_run, shard_dir, damage):
    victim = _copy_with_damage(shard_dir, tmp_path / "data", "train", damage)
    result = cli_run("train", tmp_path / "data", "--out", tmp_path / "run", "--backbone", "tiny", "--epochs", "1",
                     "--crop", "28", "--batch-size", "4", "--num-workers", "1", "--device", "cpu", ok=False)
    _one_error_line(result, f"shard {victim} is corrupt")


@pytest.mark.parametrize("damage", DAMAGES)
def test_eval_on_a_corrupt_shard_stops_naming_it(tmp_path, shard_dir, damage):
    from physlabel.evaluate import evaluate_shards

    class NeverCalled:
        def predict(self, *_):
            raise AssertionError("a corrupt shard must stop eval before any prediction")

    victim = _copy_with_damage(shard_dir, tmp_path / "data", "validation", damage)
    with pytest.raises(UserError, match=f"shard {victim} is corrupt") as exc:
        evaluate_shards(NeverCalled(), tmp_path / "data", "validation", progress=False)
    assert "\n" not in str(exc.value)


# --- model folders of the wrong kind --------------------------------------------------------
def _model_folder(path: Path, model_type: str, arch: str) -> Path:
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"model_type": model_type, "architectures": [arch]}))
    return path


def test_sam2_backend_on_another_architecture_names_both(tmp_path, cli_run):
    ws = _small_workspace(tmp_path, n=1)
    model = _model_folder(tmp_path / "qwen", "qwen2_5_vl", "Qwen2_5_VLForConditionalGeneration")
    result = cli_run("segment", ws, "-q", "--backend", "sam2", "--model", model, ok=False)
    _one_error_line(result, "qwen2_5_vl (Qwen2_5_VLForConditionalGeneration)", "needs a SAM2 model", "model_type sam2")


def test_local_vlm_on_a_sam2_folder_names_both(tmp_path, cli_run):
    ws = _small_workspace(tmp_path, n=1, segmented=True)
    model = _model_folder(tmp_path / "sam2", "sam2", "Sam2Model")
    result = cli_run("query", ws, "-q", "--backend", "local", "--model", model, ok=False)
    _one_error_line(result, "holds a sam2 (Sam2Model) model", "image-text-to-text", "qwen2_5_vl")
    assert "not available locally" not in result.output


# --- a workspace that cannot take writes, and kill -9 ------------------------------------
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_full_or_read_only_disk_during_ingest_stops_with_one_line(tmp_path, cli_run, monkeypatch, code):
    import physlabel.fsutil as fsutil
    import tempfile

    for i in range(4):
        f.folder_object(tmp_path / "src", f"obj{i}", views=2)
    real_mkstemp, calls = tempfile.mkstemp, {"n": 0}

    def mkstemp(*args, **kwargs):  # the disk fills up after a few files
        calls["n"] += 1
        if calls["n"] > 12:
            raise OSError(code, os.strerror(code))
        return real_mkstemp(*args, **kwargs)

    monkeypatch.setattr(fsutil, "tempfile", type("T", (), {"mkstemp": staticmethod(mkstemp)}))
    with watched(must_not_read=[], may_write=[tmp_path / "ws"]) as w:
        result = cli_run("ingest", tmp_path / "src", tmp_path / "ws", "-q", ok=False)
    _one_error_line(result, os.strerror(code))
    ws = Workspace.open(tmp_path / "ws")
    assert not ws.failures("ingest"), "a full disk is not a bad object"
    finished = ws.object_ids()
    assert 0 < len(finished) < 4
    for object_id in finished:  # what finished is complete
        for view in ws.object_record(object_id)["views"]:
            assert ws.object_file(object_id, view["image"]).is_file()
    assert w["writes"] == []
    monkeypatch.undo()
    again = ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    assert again.counts["skipped"] == len(finished) and again.counts["done"] == 4 - len(finished)


def test_ingest_killed_mid_run_resumes_to_the_same_workspace(tmp_path):
    from physlabel.synth import synthesize

    synthesize(tmp_path / "src", objects=16, views=3, size=96, seed=4, progress=False)
    ingest(tmp_path / "src", tmp_path / "reference", progress=False)
    objects = tmp_path / "ws" / "objects"
    assert f.kill_when([EXE, "ingest", str(tmp_path / "src"), str(tmp_path / "ws"), "-q"], objects,
                       "*/object.json", 3), "ingest finished before it could be killed"
    before = {p: p.read_bytes() for p in objects.glob("*/object.json")}
    assert 3 <= len(before) < 16
    again = ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    assert again.counts["skipped"] == len(before) and again.counts["done"] == 16 - len(before)
    assert all(p.read_bytes() == data for p, data in before.items()), "finished objects are kept as they were"
    ws, ref = Workspace.open(tmp_path / "ws"), Workspace.open(tmp_path / "reference")
    assert ws.object_ids() == ref.object_ids()
    for object_id in ref.object_ids():
        assert ws.object_record(object_id)["views"] == ref.object_record(object_id)["views"]
        for view in ref.object_record(object_id)["views"]:
            assert ws.object_file(object_id, view["image"]).read_bytes() == ref.object_file(object_id, view["image"]).read_bytes()


def test_model_cache_damaged_during_a_run_stops_it_with_one_line(tmp_path):
    """Damage found after the open check (another process overwrote the file) stops the
    run, naming the file, instead of failing every remaining object."""
    import sqlite3

    from physlabel.vlm.cache import CallCache

    cache = CallCache(tmp_path / "calls.sqlite")
    cache.put("k", {"text": "t"})

    class Damaged:
        def execute(self, *_):
            raise sqlite3.DatabaseError("database disk image is malformed")

    cache._local.conn = Damaged()
    for call in (lambda: cache.get("k"), lambda: cache.put("k", {"text": "u"})):
        with pytest.raises(UserError, match=f"model-call cache {tmp_path / 'calls.sqlite'} became unreadable"):
            call()


# --- records edited by hand into something else ----------------------------------------

def _labelled(tmp_path, n=3) -> Workspace:
    ws = f.ingested(tmp_path, n, views=2)
    for o in ws.object_ids():
        f.label_records(ws, o, {1: "wood", 2: "steel"})
    return ws


@pytest.mark.parametrize("edit,needle", [
    (lambda r: r["answers"][0].update(part="one"), "query.json's answers cannot be read (ValueError"),
    (lambda r: r["answers"][0].update(shore_min="x"), "query.json's answers cannot be read (ValueError"),
    (lambda r: r.update(answers={"a": 1}), "query.json's answers cannot be read (AttributeError"),
])
def test_a_hand_edited_query_record_fails_rasterize_for_that_object_only(tmp_path, edit, needle):
    from physlabel.stages.rasterize import RasterizeConfig, rasterize
    from physlabel.status import workspace_status

    ws = _labelled(tmp_path)
    record = ws.read_record("query", "obj01")
    edit(record)
    ws.write_record("query", "obj01", record)
    rasterize(ws, RasterizeConfig(labels="raw"), progress=False)
    status = workspace_status(ws)["stages"]["rasterize"]  # reads through it too
    assert status["done"] == 2
    assert needle in status["details"]["blocked"]["obj01"]


def test_an_unknown_split_in_object_json_leaves_that_object_out_of_the_shards(tmp_path):
    from physlabel.stages.rasterize import RasterizeConfig, rasterize
    from physlabel.status import workspace_status

    ws = _labelled(tmp_path)
    path = ws.record_path("ingest", "obj00")
    path.write_text(json.dumps({**json.loads(path.read_text()), "split": "bogus"}))
    rasterize(ws, RasterizeConfig(labels="gt"), progress=False)  # the ground truth: nothing upstream goes stale
    status = workspace_status(ws)["stages"]["rasterize"]
    assert status["done"] == 2 and "split 'bogus' is not one of" in status["details"]["blocked"]["obj00"]


def test_a_part_map_of_another_size_fails_its_view_in_query_and_its_object_in_refine(tmp_path):
    from physlabel.query.stage import QueryStage
    from physlabel.refine.stage import RefineStage
    from physlabel.stages.runner import run_stage

    ws = f.ingested(tmp_path, 2, views=2)
    for o in ws.object_ids():
        f.segment_record(ws, o)
    f.write_png(ws.object_dir("obj00") / "segment" / "000.parts.png", f.part_map(0)[:40, :30])
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    failed = ws.read_record("query", "obj00")["failed_views"]
    assert [v["view"] for v in failed] == ["000"] and "its part map is 30x40, the image is" in failed[0]["reason"]
    report = run_stage(ws, RefineStage(backend="mock"), progress=False)
    assert report.counts["failed"] == 1 and report.counts["done"] == 1
    assert "view 000: its part map is 30x40" in ws.failures("refine")["obj00"]


def test_score_on_a_hand_edited_record_is_one_line_naming_it(tmp_path, cli_run):
    ws = _labelled(tmp_path)
    record = ws.read_record("query", "obj01")
    record["answers"][0]["shore_max"] = "high"
    ws.write_record("query", "obj01", record)
    result = cli_run("score", ws.root, ok=False)
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "objects/obj01/query.json's answers cannot be read" in result.output


def test_a_fifo_given_as_an_image_is_refused_without_reading_it(tmp_path):
    import threading

    from physlabel.errors import ItemError
    from physlabel.imageio import load_image

    fifo = tmp_path / "view.png"
    os.mkfifo(fifo)

    def writer():  # so a reader that does open it gets bytes and ends instead of waiting forever
        with open(fifo, "wb") as f:
            f.write(b"not an image")

    threading.Thread(target=writer, daemon=True).start()
    with pytest.raises(ItemError, match="view.png is not a regular file"):
        load_image(fifo)


@pytest.mark.parametrize("version", ["../../../etc/passwd", "/tmp/x", "query_v1/../x", "Query_V1", ""])
def test_a_prompt_version_is_a_template_name_never_a_path(tmp_path, cli_run, version):
    ws = f.ingested(tmp_path, 1, views=1)
    f.segment_record(ws, "obj00")
    result = cli_run("query", ws.root, "--backend", "mock", "--prompt-version", version, "-q", ok=False)
    assert result.exit_code == 2 and "is not a template name like query_v1" in result.output


def test_a_template_with_a_positional_field_is_one_line(monkeypatch):
    import physlabel.vlm.prompts as prompts

    monkeypatch.setattr(prompts, "load_template", lambda version: "see {0} and {vocabulary}")
    with pytest.raises(UserError, match="is not a valid template"):
        prompts.render("query_v1", vocabulary="wood")
