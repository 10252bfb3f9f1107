"""Whole-pipeline robustness: bad inputs, SIGKILL at random points, a workspace that cannot be written."""
import errno
import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

import factories as f
from test_hostile_inputs import FOLDER_CASES, outside_folder
from physlabel.errors import WorkspaceError
from physlabel.ingest import ingest
from physlabel.query.stage import QueryStage
from physlabel.shards import iter_rows, shard_files
from physlabel.stages.runner import run_stage
from physlabel.workspace import Workspace

EXE = str(Path(sys.executable).with_name("physlabel"))


def _bad_corpus(src: Path) -> dict[str, str]:
    """Objects that must fail, with a word their reason must contain: every hostile folder
    case of test_hostile_inputs, plus a few more."""
    f.folder_object(src, "good1")
    f.folder_object(src, "good2")
    expect = {}
    outside = outside_folder(src.parent)
    for build in FOLDER_CASES.values():
        expect.update(build(src, outside)[0])
    root = f.folder_object(src, "textfile", views=1, gt=False)
    (root / "000.png").write_text("this is not an image")
    expect["textfile"] = "unreadable"
    (src / "noviews").mkdir()
    (src / "noviews" / "meta.json").write_text("{}")
    expect["noviews"] = "no view images"
    root = f.folder_object(src, "badcams", views=1, gt=False)
    cams = json.loads((root / "cameras.json").read_text())
    cams["views"]["000"]["width"] = 640
    (root / "cameras.json").write_text(json.dumps(cams))
    expect["badcams"] = "inconsistent cameras"
    f.folder_object(src, "DUP", views=1)
    f.folder_object(src, "dup", views=1)  # collides with DUP on case-insensitive filesystems
    expect["dup"] = "duplicate"
    return expect


def test_bad_inputs_are_recorded_and_the_rest_completes(tmp_path, cli_run):
    src = tmp_path / "src"
    expect = _bad_corpus(src)
    # images that are unusual but readable are normalised, not refused
    odd = f.folder_object(src, "odd", views=3, gt=False)
    gray16 = (np.linspace(0, 65535, f.H * f.W).reshape(f.H, f.W)).astype(np.uint16)
    cv2.imwrite(str(odd / "000.png"), gray16)
    Image.open(odd / "001.png").convert("RGB").convert("CMYK").save(odd / "001.jpg")
    (odd / "001.png").unlink()
    Image.open(odd / "002.png").convert("L").save(odd / "002.png")
    ws_path = tmp_path / "ws"
    result = cli_run("ingest", src, ws_path, "-q")
    assert "failed" in result.output
    ws = Workspace.open(ws_path)
    failures = ws.failures("ingest")
    for object_id, needle in expect.items():
        assert object_id in failures, object_id
        assert needle in failures[object_id], (object_id, failures[object_id])
        assert "\n" not in failures[object_id]
    assert {"good1", "good2", "odd", "DUP"} <= set(ws.object_ids())
    odd_views = ws.object_record("odd")["views"]
    assert len(odd_views) == 3 and all(v["reencoded"] for v in odd_views)
    cli_run("run", ws_path, "-q")
    status = json.loads(cli_run("status", ws_path, "--json").output)["stages"]
    assert status["rasterize"]["done"] == len(ws.object_ids())
    rows = list(iter_rows(shard_files(ws_path / "shards" / "data")))
    assert {r["object_id"] for r in rows} == set(ws.object_ids())
    assert all(cv2.imdecode(np.frombuffer(r["image"]["bytes"], np.uint8), cv2.IMREAD_COLOR) is not None for r in rows)


def _shard_table(ws_path: Path):
    out = []
    for path in shard_files(ws_path / "shards" / "data"):
        t = pq.read_table(path).drop_columns(["image"])
        out.append((path.name, repr(t.to_pylist())))
    return out


def test_run_killed_at_random_points_resumes_to_the_same_shards(tmp_path):
    from physlabel.synth import synthesize

    synthesize(tmp_path / "src", objects=8, views=3, size=64, seed=2, progress=False)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    shutil.copytree(tmp_path / "ws", tmp_path / "reference")
    server = subprocess.Popen([sys.executable, "-m", "physlabel.vlm.fake_server", "--delay", "0.1", "--log",
                               str(tmp_path / "requests.log")], stdout=subprocess.PIPE, text=True)
    try:
        url = server.stdout.readline().strip()
        cmd = lambda ws: [EXE, "run", str(ws), "-q", "--backend", "http", "--url", url, "--model", "m", "--concurrency", "4"]
        subprocess.run(cmd(tmp_path / "reference"), check=True, capture_output=True)
        reference_lines = len((tmp_path / "requests.log").read_text().splitlines())
        reference_calls = set((tmp_path / "requests.log").read_text().splitlines())
        (tmp_path / "requests.log").write_text("")
        # kill points: after a random number of objects has finished a random stage
        rng = random.Random(0)
        points = sorted(((stage, rng.randint(1, 7)) for stage in ("segment", "query", "query", "refine")),
                        key=lambda p: ("segment", "query", "refine").index(p[0]))
        kills = 0
        for stage, n in points:
            kills += f.kill_when(cmd(tmp_path / "ws"), tmp_path / "ws" / "objects", f"*/{stage}.json", n)
        assert kills >= 3, "the run finished before it could be killed"
        subprocess.run(cmd(tmp_path / "ws"), check=True, capture_output=True)
        bodies = (tmp_path / "requests.log").read_text().splitlines()
    finally:
        server.kill()
    assert _shard_table(tmp_path / "ws") == _shard_table(tmp_path / "reference")
    # a finished call is never made again; only calls in flight at a kill (at most the
    # concurrency each time) can repeat; identical calls in flight at once are made once
    repeats = len(bodies) - len(set(bodies))
    assert repeats <= kills * 4
    assert set(bodies) == reference_calls and len(reference_calls) == reference_lines


def _raise_on_write(monkeypatch, code):
    import physlabel.fsutil as fsutil

    real = fsutil.atomic_write_bytes
    calls = {"n": 0}

    def failing(path, data):
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError(code, os.strerror(code), str(path))
        return real(path, data)
    monkeypatch.setattr(fsutil, "atomic_write_bytes", failing)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_full_or_read_only_workspace_stops_with_one_message(tmp_path, monkeypatch, cli_run, code):
    for i in range(4):
        f.folder_object(tmp_path / "src", f"obj{i}")
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    for o in ws.object_ids():
        f.segment_record(ws, o)
    before = {p: p.read_bytes() for p in (tmp_path / "ws").rglob("*.json")}
    _raise_on_write(monkeypatch, code)
    result = cli_run("query", tmp_path / "ws", "-q", ok=False)
    assert result.exit_code == 2
    lines = [l for l in result.output.splitlines() if l.startswith("physlabel: error")]
    assert len(lines) == 1 and os.strerror(code) in lines[0] and "Traceback" not in result.output
    # finished work is intact and nothing half-written looks finished
    for path, data in before.items():
        assert path.read_bytes() == data
    for rec in (tmp_path / "ws").rglob("query.json"):
        json.loads(rec.read_text())
    assert not ws.failures("query"), "a full disk is not a per-object failure"
    with pytest.raises(WorkspaceError):
        _raise_on_write(monkeypatch, code)
        run_stage(ws, QueryStage(backend="mock"), force=True, progress=False)
