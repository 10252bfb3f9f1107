"""State that means what it says: config-aware resume, failures that stay failures, one
writer per workspace, one pipeline configuration (docs/workspace.md)."""
import functools
import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import pytest

import factories as f
from physlabel.errors import ServiceUnavailable, UserError
from physlabel.ingest import ingest
from physlabel.query.stage import QueryStage
from physlabel.refine.stage import RefineStage
from physlabel.stages.rasterize import rasterize
from physlabel.stages.runner import run_stage
from physlabel.status import workspace_status
from physlabel.vlm.fake_server import FakeVLMServer
from physlabel.vlm.http import MAX_CONSECUTIVE_REFUSALS, HttpBackend
from physlabel.workspace import Workspace

ROOT = Path(__file__).resolve().parents[1]
DEAD_URL = "http://127.0.0.1:1"  # nothing listens on port 1
LOW_CONFIDENCE = json.dumps({"material": "wood", "shore_scale": "D", "shore_min": 50, "shore_max": 60, "confidence": 0.1})


def _ws(tmp_path, n=2, views=2, segmented=True) -> Workspace:
    ws = f.ingested(tmp_path, n, views)
    if segmented:
        for o in ws.object_ids():
            f.segment_record(ws, o)
    return ws


def _stages(ws):
    return workspace_status(ws)["stages"]


# --- failures stay failures ------------------------------------------------------------

def test_query_against_a_dead_server_is_one_line_nonzero_and_marks_nothing_finished(tmp_path, cli_run):
    ws = _ws(tmp_path)
    result = cli_run("query", ws.root, "--backend", "http", "--url", DEAD_URL, "--model", "m", "-q", ok=False)
    assert result.exit_code == 2
    assert "refuses connections" in result.output and "Traceback" not in result.output
    assert not any(ws.has_record("query", o) for o in ws.object_ids())
    # the server is back: the rerun makes the calls (nothing was marked finished)
    with FakeVLMServer() as server:
        cli_run("query", ws.root, "--backend", "http", "--url", server.url, "--model", "m", "-q")
        assert server.requests  # asked now (identical panels of the two objects are asked once)
    assert all(ws.has_record("query", o) for o in ws.object_ids())


def test_server_that_does_not_serve_the_model_is_named(tmp_path, cli_run):
    ws = _ws(tmp_path, n=1)
    with FakeVLMServer(models=("other-model",)) as server:
        result = cli_run("query", ws.root, "--backend", "http", "--url", server.url, "--model", "m", "-q", ok=False)
        assert server.requests == []  # no call before the check
    assert result.exit_code == 2 and "does not serve model 'm' (it serves: other-model)" in result.output


def test_calls_that_fail_after_the_preflight_fail_the_object_and_exit_nonzero(tmp_path, cli_run):
    ws = _ws(tmp_path, n=2)
    with FakeVLMServer(faults=lambda i: "500") as server:
        result = cli_run("query", ws.root, "--backend", "http", "--url", server.url, "--model", "m",
                         "--max-retries", "0", "-q", ok=False)
    assert result.exit_code == 1 and "0 done" in result.output and "2 failed" in result.output
    assert not any(ws.has_record("query", o) for o in ws.object_ids())
    st = _stages(ws)["query"]
    assert st["failed"] == 2 and st["failure_kinds"] == {"transient": 2}


def test_refused_connections_are_named_and_stop_the_stage_after_a_run_of_them():
    backend = HttpBackend(url=DEAD_URL, model="m", max_retries=0)
    from physlabel.vlm.base import VLMError, VLMRequest

    request = VLMRequest(images=[b"x"], prompt="p", schema={}, task="query")
    for _ in range(MAX_CONSECUTIVE_REFUSALS - 1):
        with pytest.raises(VLMError) as err:
            backend.complete(request)
        assert err.value.kind == "connection_refused"  # not "timeout"
    with pytest.raises(ServiceUnavailable, match=f"refused {MAX_CONSECUTIVE_REFUSALS} calls in a row"):
        backend.complete(request)


def test_run_does_not_rasterize_objects_without_a_usable_label(tmp_path, cli_run):
    ws = _ws(tmp_path, n=1, segmented=False)
    with FakeVLMServer(answer_fn=lambda body: LOW_CONFIDENCE) as server:
        cli_run("run", ws.root, "--backend", "http", "--url", server.url, "--model", "m", "-q")
    st = _stages(ws)["rasterize"]
    assert st["done"] == 0 and st["failed"] == 1
    assert "no usable label" in st["failures"]["obj00"]
    assert not list((ws.root / "shards" / "data").glob("*.parquet")) or all(
        "obj00" not in p.read_bytes().decode("latin-1") for p in (ws.root / "shards" / "data").glob("*.parquet"))


def test_an_unexpected_error_in_refine_fails_that_object_and_is_never_papered_over(tmp_path, monkeypatch):
    ws = _ws(tmp_path, n=2)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    real = RefineStage.process

    def flaky(self, ws_, object_id):
        if object_id == "obj01":
            raise SystemError("AST constructor recursion depth mismatch")
        return real(self, ws_, object_id)

    monkeypatch.setattr(RefineStage, "process", flaky)
    report = run_stage(ws, RefineStage(backend="mock"), progress=False)
    assert report.counts["done"] == 1 and report.exit_code == 1
    assert ws.failure_records("refine")["obj01"]["kind"] == "unexpected"
    report = rasterize(ws, progress=False)
    # obj01 is not written with its raw labels as if refine had been skipped
    assert report.counts["done"] == 1
    blocked = _stages(ws)["rasterize"]["details"]["blocked"]
    assert "refine failed (unexpected SystemError" in blocked["obj01"]


# --- config-aware resume and staleness ----------------------------------------------------

def test_rerun_with_other_settings_redoes_and_identical_calls_come_from_the_cache(tmp_path):
    ws = _ws(tmp_path, n=2)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    same = run_stage(ws, QueryStage(backend="mock"), progress=False)
    assert same.counts["skipped"] == 2
    other = run_stage(ws, QueryStage(backend="mock", min_confidence=0.9), progress=False)
    assert other.counts["done"] == 2  # redone, not skipped without a word
    assert ws.read_report("query")["calls_made"] == 0  # the cache answered every identical call
    assert {r["config"]["min_confidence"] for _, r in ws.iter_records("query")} == {0.9}
    noisy = run_stage(ws, QueryStage(backend="mock", backend_options={"noise": 0.5}), progress=False)
    assert noisy.counts["done"] == 2 and ws.read_report("query")["calls_made"] > 0  # another model: new calls


def test_settings_that_cannot_change_a_result_are_not_part_of_it(tmp_path):
    ws = _ws(tmp_path, n=1)
    with FakeVLMServer() as server:
        run_stage(ws, QueryStage(backend="http", backend_options={"url": server.url, "model": "m"}), progress=False)
        again = run_stage(ws, QueryStage(backend="http", backend_options={
            "url": server.url, "model": "m", "concurrency": 3, "read_timeout": 7.0, "max_retries": 1, "rps": 50.0}),
            progress=False)
    assert again.counts["skipped"] == 1


def test_a_new_segmentation_makes_everything_downstream_stale(tmp_path, cli_run):
    ws = _ws(tmp_path, n=2, segmented=False)
    cli_run("run", ws.root, "-q")
    assert all(_stages(ws)[s]["done"] == 2 for s in ("segment", "query", "refine", "rasterize"))
    cli_run("segment", ws.root, "--superpixels", "64", "-q")  # other settings: redone without --force
    st = _stages(ws)
    assert st["segment"]["done"] == 2
    for stage in ("query", "refine"):
        assert st[stage]["stale"] == 2 and st[stage]["done"] == 0
        assert set(st[stage]["details"]["stale"].values()) == {"segment changed since"}
    assert st["rasterize"]["stale"] == 2 and st["rasterize"]["done"] == 0
    text = cli_run("status", ws.root).output
    assert "stale obj00: segment changed since" in text
    cli_run("run", ws.root, "-q")
    assert all(_stages(ws)[s]["done"] == 2 for s in ("segment", "query", "refine", "rasterize"))


def test_status_names_the_settings_that_changed(tmp_path):
    ws = _ws(tmp_path, n=2)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    run_stage(ws, QueryStage(backend="mock", min_confidence=0.8), object_ids=["obj00"], progress=False)
    details = _stages(ws)["query"]["details"]["stale"]
    assert list(details) == ["obj01"] and "min_confidence 0.5 -> 0.8" in details["obj01"]


def test_model_identity_follows_the_weights_not_the_folder_name(tmp_path, monkeypatch):
    from physlabel import identity

    monkeypatch.setenv("PHYSLABEL_CACHE_DIR", str(tmp_path / "cache"))
    model = tmp_path / "model"
    model.mkdir()
    (model / "config.json").write_text('{"model_type": "qwen2_5_vl"}')
    (model / "model.safetensors").write_bytes(b"weights-1" * 1000)
    first = identity.model_identity(str(model))
    hashed = []
    real = identity.file_hash

    def counting(path, memo):
        before = len(memo)
        out = real(path, memo)
        if len(memo) != before:
            hashed.append(path.name)
        return out

    monkeypatch.setattr(identity, "file_hash", counting)
    assert identity.model_identity(str(model)) == first and hashed == []  # remembered by size and mtime
    (model / "model.safetensors").write_bytes(b"weights-2" * 1001)  # another model saved in the same folder
    second = identity.model_identity(str(model))
    assert hashed == ["model.safetensors"] and second["weights"] != first["weights"]


def test_cache_keys_carry_the_model_identity():
    from physlabel.vlm.base import VLMRequest
    from physlabel.vlm.client import VLMClient
    from physlabel.vlm.mock import MockBackend

    request = VLMRequest(images=[b"img"], prompt="p", schema={}, task="query")
    a = VLMClient(MockBackend(), None, prompt_version="query_v1", identity={"model": "x", "weights": "1"})
    b = VLMClient(MockBackend(), None, prompt_version="query_v1", identity={"model": "x", "weights": "2"})
    assert a.key(request) != b.key(request)


def test_the_driver_never_builds_a_local_model(tmp_path, monkeypatch):
    from physlabel.vlm import local

    model = tmp_path / "vlm"
    model.mkdir()
    (model / "config.json").write_text("{}")
    real_init = local.LocalBackend.__init__

    @functools.wraps(real_init)  # keeps the signature the identity is read from
    def refuse(self, **kw):
        pytest.fail("model loaded in the driver")

    monkeypatch.setattr(local.LocalBackend, "__init__", refuse)
    stage = QueryStage(backend="local", backend_options={"model": str(model)})
    config = stage.config()
    assert config["backend"] == "local" and config["weights"] and stage._client is None


# --- one writer, clean temporaries, --force keeps what it cannot replace --------------------

HOLDER = textwrap.dedent("""
    import sys
    from physlabel.lock import WorkspaceLock
    with WorkspaceLock(sys.argv[1], "physlabel run holder-test"):
        print("locked", flush=True)
        sys.stdin.readline()
""")


def test_a_second_writer_gets_one_line_and_a_killed_holder_never_blocks(tmp_path, cli_run):
    ws = _ws(tmp_path, n=1)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(ws.root)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        result = cli_run("query", ws.root, "-q", ok=False)
        assert result.exit_code == 2
        assert f"in use by pid {holder.pid}" in result.output and "holder-test" in result.output
        assert len([ln for ln in result.output.splitlines() if ln.startswith("physlabel: error")]) == 1
        assert f"pid {holder.pid}" in cli_run("status", ws.root).output  # status reads, never waits
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    cli_run("query", ws.root, "-q")  # the kernel dropped the dead holder's lock
    assert ws.has_record("query", "obj00")


def test_the_lock_holder_removes_temporaries_of_killed_runs(tmp_path):
    ws = _ws(tmp_path, n=1)
    left = [ws.object_dir("obj00") / ".query.json.abc123.tmp", ws.root / "shards" / "data" / ".train-0.parquet.x.tmp"]
    for path in left:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("partial")
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    assert not any(p.exists() for p in left)


def test_temporaries_are_cleaned_in_the_objects_a_run_redoes_not_by_walking_every_object(tmp_path):
    """Taking the lock must not read every object's folder (a million objects on a network
    file system): an object's temporaries go when a run redoes it."""
    ws = _ws(tmp_path, n=2)
    run_stage(ws, QueryStage(backend="mock"), object_ids=["obj00"], progress=False)
    finished, redone = (ws.object_dir(o) / ".query.json.k1.tmp" for o in ("obj00", "obj01"))
    for path in (finished, redone):
        path.write_text("partial")
    run_stage(ws, QueryStage(backend="mock"), progress=False)  # skips obj00, does obj01
    assert finished.exists() and not redone.exists()


def test_force_keeps_the_finished_record_when_the_redo_fails(tmp_path, monkeypatch):
    ws = _ws(tmp_path, n=1)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    before = ws.read_record("query", "obj00")
    monkeypatch.setattr(QueryStage, "process", lambda self, ws_, o: (_ for _ in ()).throw(
        __import__("sqlite3").DatabaseError("file is not a database")))
    report = run_stage(ws, QueryStage(backend="mock"), force=True, progress=False)
    assert report.counts["failed"] == 1
    assert ws.read_record("query", "obj00") == before  # 100 labels are not gone
    assert "(the earlier result is kept)" in _stages(ws)["query"]["failures"]["obj00"]


# --- one pipeline configuration ------------------------------------------------------------

def test_run_takes_every_stage_option_from_the_shipped_example_and_flags_win(tmp_path, cli_run):
    ws = _ws(tmp_path, n=2, segmented=False)
    example = ROOT / "docs" / "pipeline.example.toml"
    cli_run("run", ws.root, "--config", example, "--backend", "mock", "--segment-superpixels", "64",
            "--rasterize-shard-size", "2", "-q")
    pipeline = ws.read_pipeline()
    assert pipeline["config_file"] == str(example)
    st = pipeline["stages"]
    assert st["query"]["backend"] == st["refine"]["backend"] == "mock"  # the flag won over the file's http
    assert st["query"]["concurrency"] == 32 and st["refine"]["tile_size"] == 320  # from the file
    assert st["segment"]["superpixels"] == 64 and st["rasterize"]["shard_size"] == 2
    assert ws.read_record("segment", "obj00")["config"]["classical"]["superpixels"] == 64
    assert _stages(ws)["rasterize"]["done"] == 2
    assert "pipeline configuration" in cli_run("status", ws.root).output


@pytest.mark.parametrize("text,needle", [
    ("[query]\nmin_conf = 0.5\n", "[query] has no option 'min_conf'"),
    ("[segment]\nmax_parts = 0\n", "[segment]: Invalid value for '--max-parts'"),
    ("[run]\nworkers = 0\n", "Invalid value for '--workers'"),
    ("[nope]\nx = 1\n", "unknown section [nope]"),
    ("[query\n", "is not valid TOML"),
])
def test_bad_pipeline_files_are_one_line_before_any_stage_runs(tmp_path, cli_run, text, needle):
    ws = _ws(tmp_path, n=1, segmented=False)
    config = tmp_path / "pipeline.toml"
    config.write_text(text)
    result = cli_run("run", ws.root, "--config", config, "-q", ok=False)
    assert result.exit_code == 2 and needle in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not ws.has_record("segment", "obj00")


@pytest.mark.parametrize("args", [
    ["segment", "--max-parts", "0"], ["query", "--concurrency", "0"], ["query", "--read-timeout", "0"],
    ["query", "--min-confidence", "1.5"], ["rasterize", "--shard-size", "0"], ["run", "--workers", "0"],
    ["run", "--query-panel-size", "8"], ["query", "--panel-size", "100000000"], ["query", "--min-confidence", "nan"],
    ["query", "--read-timeout", "inf"], ["segment", "--merge-threshold", "nan"],
])
def test_numeric_options_are_range_checked(tmp_path, cli_run, args):
    ws = _ws(tmp_path, n=1, segmented=False)
    result = cli_run(args[0], ws.root, *args[1:], ok=False)
    assert result.exit_code == 2 and "Invalid value" in result.output and "Traceback" not in result.output


def _query_state(ws, object_id):
    status = workspace_status(ws)["stages"]["query"]
    return next((state, why) for state in ("failed", "stale", "incomplete", "blocked")
                for o, why in (status["failures"] if state == "failed" else status["details"].get(state, {})).items()
                if o == object_id) if object_id not in _done(ws, "query") else ("done", "")


def _done(ws, stage):
    status = workspace_status(ws)["stages"][stage]
    named = set(status["failures"]) | {o for d in status["details"].values() for o in d}
    return [o for o in ws.object_ids() if o not in named]


def test_a_redo_that_fails_is_shown_failed_not_stale(tmp_path):
    ws = _ws(tmp_path)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    for png in (ws.object_dir("obj01") / "segment").glob("*.parts.png"):
        png.unlink()  # every view of obj01 unreadable now
    report = run_stage(ws, QueryStage(backend="mock", min_confidence=0.6), progress=False)
    assert report.counts["failed"] == 1
    state, why = _query_state(ws, "obj01")
    assert state == "failed"
    assert "no segmented parts" in why and "kept; it is stale: settings changed: min_confidence 0.5 -> 0.6" in why


def test_views_query_could_not_read_are_counted_in_status(tmp_path):
    ws = _ws(tmp_path)
    (ws.object_dir("obj00") / "segment" / "000.parts.png").unlink()
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    assert "obj00" in _done(ws, "query")  # the other view was queried
    assert workspace_status(ws)["stages"]["query"]["view_failures"] == 1


def test_an_unreadable_record_fails_its_object_only_and_status_names_the_file(tmp_path):
    ws = _ws(tmp_path, n=3)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    segment = ws.record_path("segment", "obj00")
    segment.write_bytes(segment.read_bytes()[:40])  # cut off, as by a disk that filled
    own = ws.record_path("query", "obj01")
    own.write_text("[1, 2]")  # edited by hand into something else
    report = run_stage(ws, QueryStage(backend="mock", min_confidence=0.6), progress=False)
    assert report.counts["failed"] == 1 and report.counts["done"] == 2  # obj01's own record is simply redone
    assert json.loads(own.read_text())["answers"]
    status = workspace_status(ws)["stages"]
    assert "objects/obj00/segment.json is unreadable" in status["segment"]["failures"]["obj00"]
    assert "objects/obj00/segment.json is unreadable" in status["query"]["failures"]["obj00"]


def test_status_reads_through_damaged_summaries_and_failure_files(tmp_path):
    ws = _ws(tmp_path)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    (ws.root / "reports" / "query.json").write_text('{"calls_ma')
    (ws.root / "pipeline.json").write_text("[1]")
    (ws.root / "failures" / "query").mkdir(parents=True, exist_ok=True)
    (ws.root / "failures" / "query" / "obj00.json").write_text("[1]")
    (ws.object_dir("obj01") / "object.json").write_text('{"views": [')
    status = workspace_status(ws)
    assert status["pipeline"] is None
    assert status["stages"]["query"]["failures"]["obj00"].startswith("unreadable failure record")
    assert "objects/obj01/object.json is unreadable" in status["stages"]["ingest"]["failures"]["obj01"]


class _Killed(BaseException):
    """Stands for SIGKILL: nothing below run_item catches it."""


def test_a_redo_killed_midway_leaves_the_record_in_force_with_its_own_maps(tmp_path, monkeypatch):
    import physlabel.segment.stage as seg
    from physlabel.imageio import ids_in, read_label_png
    from physlabel.segment.classical import ClassicalConfig
    from physlabel.segment.stage import SegmentConfig, segment

    ws = _ws(tmp_path, n=1, views=2, segmented=False)
    segment(ws, progress=False)
    before = ws.read_record("segment", "obj00")

    def maps_match(record):
        for entry in record["views"].values():
            parts = read_label_png(ws.object_file("obj00", entry["parts"]))
            assert ids_in(parts)[1:] == [p["id"] for p in entry["info"]]
            assert [int((parts == p["id"]).sum()) for p in entry["info"]] == [p["area"] for p in entry["info"]]

    real = seg.segment_view
    calls = []

    def killed_after_the_first_view(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise _Killed
        return real(*args, **kw)

    monkeypatch.setattr(seg, "segment_view", killed_after_the_first_view)
    other = SegmentConfig(classical=ClassicalConfig(superpixels=60, threshold=40.0, no_depth_threshold=40.0))
    with pytest.raises(_Killed):
        segment(ws, other, progress=False)
    assert ws.read_record("segment", "obj00") == before  # still in force ...
    maps_match(before)  # ... and still naming the maps it was made from
    monkeypatch.setattr(seg, "segment_view", real)
    segment(ws, other, progress=False)  # the redo, done: its own maps, and nothing else left
    after = ws.read_record("segment", "obj00")
    assert after != before
    maps_match(after)
    named = {Path(e[k]).name for e in after["views"].values() for k in ("parts", "foreground")}
    assert {p.name for p in (ws.object_dir("obj00") / "segment").glob("*.png")} == named


def _invert_source_image(tmp_path, object_id, view="000"):
    path = tmp_path / "src" / object_id / f"{view}.png"
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    image[..., :3] = 255 - image[..., :3]
    cv2.imwrite(str(path), image)


def test_reingesting_changed_images_makes_that_object_stale_downstream(tmp_path):
    ws = _ws(tmp_path)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    _invert_source_image(tmp_path, "obj01")
    ingest(tmp_path / "src", tmp_path / "ws", force=True, progress=False)
    stages = _stages(ws)
    assert set(stages["segment"]["details"]["stale"]) == {"obj01"}
    view = next(v for v in ws.object_record("obj01")["views"] if v["name"] == "000")
    stored = cv2.imread(str(ws.object_file("obj01", view["image"])), cv2.IMREAD_UNCHANGED)
    assert (stored == cv2.imread(str(tmp_path / "src" / "obj01" / "000.png"), cv2.IMREAD_UNCHANGED)).all()
    # the replaced image is gone; the unchanged ones kept their names
    assert sorted(p.name for p in (ws.object_dir("obj01") / "views").glob("00[01]*.png")
                  if ".mask" not in p.name and ".gt_parts" not in p.name) == [Path(view["image"]).name, "001.png"]


def test_a_reingest_killed_midway_leaves_the_record_in_force_with_its_own_files(tmp_path, monkeypatch):
    import physlabel.ingest.common as common

    ws = _ws(tmp_path, n=1, views=2, segmented=False)
    before = ws.object_record("obj00")
    kept = {v["image"]: ws.object_file("obj00", v["image"]).read_bytes() for v in before["views"]}
    for view in ("000", "001"):
        _invert_source_image(tmp_path, "obj00", view)
    real, images = common.write_beside, []

    def killed_at_the_second_image(folder, stem, suffix, data):
        if suffix == ".png" and "." not in stem:
            images.append(stem)
            if len(images) == 2:
                raise _Killed
        return real(folder, stem, suffix, data)

    monkeypatch.setattr(common, "write_beside", killed_at_the_second_image)
    with pytest.raises(_Killed):
        ingest(tmp_path / "src", tmp_path / "ws", force=True, progress=False)
    assert ws.object_record("obj00") == before
    assert {name: ws.object_file("obj00", name).read_bytes() for name in kept} == kept


def test_an_incomplete_record_shows_incomplete_and_a_failure_that_is_over_clears(tmp_path, monkeypatch):
    ws = _ws(tmp_path)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    real = RefineStage.process
    monkeypatch.setattr(RefineStage, "process", lambda self, ws_, o: {**real(self, ws_, o), "incomplete": "composite call timed out"})
    run_stage(ws, RefineStage(backend="mock"), progress=False)
    assert set(_stages(ws)["refine"]["details"]["incomplete"]) == {"obj00", "obj01"}
    # a failure whose cause is gone: the next run finds the record current and says so
    segment = ws.record_path("segment", "obj00")
    good = segment.read_bytes()
    segment.write_bytes(good[:30])
    run_stage(ws, QueryStage(backend="mock"), force=True, progress=False)
    assert "obj00" in _stages(ws)["query"]["failures"]
    segment.write_bytes(good)
    assert run_stage(ws, QueryStage(backend="mock"), progress=False).counts["skipped"] == 2
    assert _stages(ws)["query"]["failures"] == {}


def test_an_unchanged_redo_after_a_changed_one_writes_the_same_record(tmp_path):
    from physlabel.segment.classical import ClassicalConfig
    from physlabel.segment.stage import SegmentConfig, segment

    ws = _ws(tmp_path, n=1, views=2, segmented=False)
    segment(ws, progress=False)
    other = SegmentConfig(classical=ClassicalConfig(superpixels=60, threshold=40.0, no_depth_threshold=40.0))
    segment(ws, other, progress=False)
    changed = ws.record_path("segment", "obj00").read_bytes()
    segment(ws, other, force=True, progress=False)
    assert ws.record_path("segment", "obj00").read_bytes() == changed  # downstream stays current
    ingest(tmp_path / "src", tmp_path / "ws", force=True, progress=False)
    before = ws.record_path("ingest", "obj00").read_bytes()
    _invert_source_image(tmp_path, "obj00")
    ingest(tmp_path / "src", tmp_path / "ws", force=True, progress=False)
    inverted = ws.record_path("ingest", "obj00").read_bytes()
    assert inverted != before
    ingest(tmp_path / "src", tmp_path / "ws", force=True, progress=False)
    assert ws.record_path("ingest", "obj00").read_bytes() == inverted


def test_a_stage_summary_reads_past_an_unreadable_record(tmp_path):
    from physlabel.query.stage import query_report

    ws = _ws(tmp_path)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    kept = len(ws.read_record("query", "obj00")["answers"])
    ws.record_path("query", "obj01").write_text("{")  # cut off
    assert sum(query_report(ws)["answers"].values()) == kept


def test_status_reads_each_record_file_once(tmp_path, monkeypatch):
    import collections

    ws = _ws(tmp_path, n=3)
    run_stage(ws, QueryStage(backend="mock"), progress=False)
    run_stage(ws, RefineStage(backend="mock"), progress=False)
    reads = collections.Counter()
    real = Path.read_bytes

    def counted(path):
        if path.suffix == ".json" and path.parent.parent.name == "objects":
            reads[path.name, path.parent.name] += 1
        return real(path)

    monkeypatch.setattr(Path, "read_bytes", counted)
    status = workspace_status(ws)
    assert status["stages"]["refine"]["done"] == 3
    assert reads and max(reads.values()) == 1


@pytest.mark.parametrize("section,line,needle", [
    ("segment", "max_parts = 2.9", "'2.9' is not a valid integer"),  # not cut to 2
    ("segment", "superpixels = true", "'true' is not a valid integer"),  # not read as 1
    ("query", "min_confidence = nan", "not a finite number"),
])
def test_pipeline_file_values_are_parsed_as_their_flags_are(tmp_path, cli_run, section, line, needle):
    ws = _ws(tmp_path, n=1, segmented=False)
    (tmp_path / "p.toml").write_text(f"[{section}]\n{line}\n")
    result = cli_run("run", ws.root, "--config", tmp_path / "p.toml", "--backend", "mock", ok=False)
    assert result.exit_code == 2 and needle in result.output and "Traceback" not in result.output
    assert not (ws.root / "pipeline.json").exists()
