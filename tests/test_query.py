import base64
import json

import numpy as np
import pytest

import factories as f
from physlabel.ingest import ingest
from physlabel.labels import part_labels
from physlabel.query.panels import compose_panels
from physlabel.query.stage import QueryStage
from physlabel.stages.runner import run_stage
from physlabel.vlm.fake_server import FakeVLMServer
from physlabel.vlm.schema import validate_part_answer
from physlabel.workspace import Workspace

VOCAB = ["wood", "steel", "rubber"]


def _ws(tmp_path, n=3, views=3):
    for i in range(n):
        f.folder_object(tmp_path / "src", f"obj{i:02d}", views=views)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    for o in ws.object_ids():
        f.segment_record(ws, o)
    return ws


def _answers(ws):
    return {o: r["answers"] for o, r in ws.iter_records("query")}


def test_mock_answers_ground_truth_without_noise(tmp_path):
    ws = _ws(tmp_path)
    run_stage(ws, QueryStage(backend="mock", backend_options={"noise": 0.0, "low_confidence_rate": 0.0}), progress=False)
    for object_id, answers in _answers(ws).items():
        assert len(answers) == 6
        for a in answers:
            assert a["mock"] is True and a["status"] == "accepted"
            assert a["material"] == f.GT_PARTS[str(a["part"])]["material"]
            assert a["shore_scale"] == f.GT_PARTS[str(a["part"])]["shore_scale"]
            assert a["shore_min"] <= f.GT_PARTS[str(a["part"])]["shore"] <= a["shore_max"]


def test_mock_noise_gives_plausible_wrong_materials_deterministically(tmp_path):
    ws = _ws(tmp_path, n=12, views=3)  # every view differs per object index only through the part map
    stage = lambda: QueryStage(backend="mock", backend_options={"noise": 0.5, "seed": 3, "low_confidence_rate": 0.0})
    run_stage(ws, stage(), progress=False)
    first = _answers(ws)
    answers = [a for v in first.values() for a in v]
    wrong = [a for a in answers if a["material"] != f.GT_PARTS[str(a["part"])]["material"]]
    assert 0 < len(wrong) < len(answers)
    from physlabel.vlm.mock import LOOKALIKES
    for a in wrong:
        assert a["material"] in LOOKALIKES[f.GT_PARTS[str(a["part"])]["material"]]
    run_stage(ws, stage(), force=True, progress=False)
    assert _answers(ws) == {o: [{**a, "cached": True, "latency_s": 0.0, "attempts": 0} for a in v] for o, v in first.items()}


def test_rerun_uses_the_cache_and_restart_repeats_no_call(tmp_path):
    ws = _ws(tmp_path, n=2)
    seen = []
    answer = lambda body: (seen.append(1), json.dumps({"material": "wood", "shore_scale": "D", "shore_min": 50,
                                                     "shore_max": 60, "confidence": 0.8}))[1]
    with FakeVLMServer(answer_fn=answer) as server:
        opts = {"url": server.url, "model": "m", "concurrency": 4}
        run_stage(ws, QueryStage(backend="http", backend_options=opts), progress=False)
        calls = len(server.requests)
        assert calls > 0
        # a run killed while obj01 was in flight: its record never got written
        ws.remove_record("query", "obj01")
        report = run_stage(ws, QueryStage(backend="http", backend_options=opts), progress=False)
        assert report.counts["done"] == 1 and report.counts["skipped"] == 1
        assert len(server.requests) == calls  # every finished call came from the cache
    assert ws.read_report("query")["calls_cached"] > 0


FAULTS = ["slow", "500", "429", "malformed", "wrong_material", "truncated", "hang"]


def test_http_faults_end_with_a_status_for_every_part(tmp_path):
    ws = _ws(tmp_path, n=2, views=2)  # 8 parts
    faults = lambda i: FAULTS[i] if i < len(FAULTS) else None
    with FakeVLMServer(faults=faults, slow_s=0.2, hang_s=1.5, retry_after="1") as server:
        opts = {"url": server.url, "model": "m", "concurrency": 1, "read_timeout": 0.5, "backoff_base": 0.01,
                "max_retries": 3}
        stage = QueryStage(backend="http", backend_options=opts, answer_retries=2)
        report = run_stage(ws, stage, progress=False)
    assert report.counts["done"] == 2
    answers = [a for v in _answers(ws).values() for a in v]
    # transport faults are retried, malformed and wrong answers asked again: all end accepted
    assert len(answers) == 8 and all(a["status"] == "accepted" for a in answers)
    assert max(a["attempts"] for a in answers) <= (2 + 1) * (3 + 1)  # bounded
    assert len(server.requests) > len(FAULTS)  # every injected fault was met and got past


def test_invalid_answers_are_kept_not_coerced(tmp_path):
    ws = _ws(tmp_path, n=1, views=1)
    with FakeVLMServer(faults=lambda i: "wrong_material" if i == 0 else "malformed") as server:
        opts = {"url": server.url, "model": "m", "concurrency": 1}
        run_stage(ws, QueryStage(backend="http", backend_options=opts, answer_retries=0), progress=False)
    answers = _answers(ws)["obj00"]
    assert [a["status"] for a in answers] == ["invalid", "invalid"]
    assert "unobtainium" in answers[0]["error"] and "not JSON" in answers[1]["error"]
    assert part_labels(ws, "obj00", "raw") == {}


def test_retries_are_bounded_and_failures_recorded(tmp_path):
    ws = _ws(tmp_path, n=1, views=1)
    with FakeVLMServer(faults=lambda i: "500") as server:
        opts = {"url": server.url, "model": "m", "concurrency": 2, "max_retries": 2, "backoff_base": 0.01}
        report = run_stage(ws, QueryStage(backend="http", backend_options=opts), progress=False)
        assert len(server.requests) == 2 * 3
    # failed calls fail the object (transient: retried next run), never a finished record of errors
    assert not ws.has_record("query", "obj00")
    assert report.counts["failed"] == 1 and report.exit_code == 1
    failure = ws.failure_records("query")["obj00"]
    assert failure["kind"] == "transient" and "2 of 2 model calls failed (2x http_5xx" in failure["reason"]


def test_low_confidence_is_kept_and_excluded(tmp_path):
    ws = _ws(tmp_path, n=1, views=1)
    answer = lambda body: json.dumps({"material": "wood", "shore_scale": "D", "shore_min": 50, "shore_max": 60,
                                      "confidence": 0.3})
    with FakeVLMServer(answer_fn=answer) as server:
        run_stage(ws, QueryStage(backend="http", backend_options={"url": server.url, "model": "m"}), progress=False)
    assert {a["status"] for a in _answers(ws)["obj00"]} == {"low_confidence"}
    assert part_labels(ws, "obj00", "raw") == {}


def test_api_key_from_environment_is_sent_and_never_stored(tmp_path, monkeypatch):
    ws = _ws(tmp_path, n=1, views=1)
    monkeypatch.setenv("PHYSLABEL_API_KEY", "sk-secret-123")
    with FakeVLMServer() as server:
        run_stage(ws, QueryStage(backend="http", backend_options={"url": server.url, "model": "m"}), progress=False)
        assert server.headers[0]["Authorization"] == "Bearer sk-secret-123"
    for path in ws.root.rglob("*"):
        if path.is_file():
            assert b"sk-secret-123" not in path.read_bytes(), path


@pytest.mark.parametrize("dialect", ["openai", "vllm", "llamacpp", "llama-cpp-python", "ollama"])
def test_dialect_payloads(tmp_path, dialect):
    ws = _ws(tmp_path, n=1, views=1)
    with FakeVLMServer() as server:
        opts = {"url": server.url + "/v1", "model": "m", "dialect": dialect}
        run_stage(ws, QueryStage(backend="http", backend_options=opts, save_panels=True), progress=False)
        body = server.requests[0]
    assert all(a["status"] == "accepted" for a in _answers(ws)["obj00"])
    saved = {base64.b64encode(p.read_bytes()).decode() for p in (ws.root / "objects" / "obj00" / "query").glob("*.jpg")}
    if dialect == "ollama":
        assert body["format"]["properties"]["material"]["enum"] == ws.materials.names
        assert body["messages"][0]["images"][0] in saved and body["options"]["temperature"] == 0
        return
    assert body["temperature"] == 0
    image = body["messages"][0]["content"][1]["image_url"]["url"]
    assert image.startswith("data:image/jpeg;base64,") and image.split(",", 1)[1] in saved  # the panel, intact
    # the compact-answer constraints themselves: test_answer_constraints.py
    if dialect in ("llama-cpp-python", "llamacpp"):
        assert body["grammar"].startswith("root ::= ") and "response_format" not in body
    elif dialect == "vllm":
        assert "regex" in body["structured_outputs"] and "response_format" not in body
    else:
        assert body["response_format"]["json_schema"]["strict"] is True


def test_three_panels():
    parts = np.zeros((f.H, f.W), np.int32)
    parts[4:44, 4:44] = 1
    parts[30:40, 30:40] = 2  # a small part: the close-up must be mostly this part
    rgb = f.view_rgba(parts, 0)[:, :, :3]
    image = compose_panels(rgb, parts, 2, panel=64)
    assert image.shape == (64, 3 * 64, 3)
    whole, highlighted, crop = image[:, :62], image[:, 64:126], image[:, 128:]
    assert (image[:, 62:64] == 255).all() and (image[:, 126:128] == 255).all()  # white separators
    assert highlighted.mean() < whole.mean()  # the other part and the background are dimmed
    assert (highlighted[..., 0] > 200).sum() > (highlighted[..., 1] > 200).sum()  # red outline
    grey = np.array([120, 120, 130])
    assert (np.abs(crop.astype(int) - grey).sum(axis=2) < 30).mean() > (np.abs(whole.astype(int) - grey).sum(axis=2) < 30).mean()


@pytest.mark.parametrize("text,status,needle", [
    ('{"material": "wood", "shore_scale": "D", "shore_min": 40, "shore_max": 60, "confidence": 0.9}', "accepted", None),
    ('```json\n{"material": "wood", "shore_scale": "D", "shore_min": 40, "shore_max": 60, "confidence": 0.2}\n```', "low_confidence", None),
    ('{"material": "oak", "shore_scale": "D", "shore_min": 40, "shore_max": 60, "confidence": 0.9}', "invalid", "vocabulary"),
    ('{"material": "wood", "shore_scale": "B", "shore_min": 40, "shore_max": 60, "confidence": 0.9}', "invalid", "A or D"),
    ('{"material": "wood", "shore_scale": "D", "shore_min": 40.5, "shore_max": 60, "confidence": 0.9}', "invalid", "integer"),
    ('{"material": "wood", "shore_scale": "D", "shore_min": 70, "shore_max": 60, "confidence": 0.9}', "invalid", ">"),
    ('{"material": "wood", "shore_scale": "D", "shore_min": 40, "shore_max": 160, "confidence": 0.9}', "invalid", "0-100"),
    ('{"material": "wood", "shore_scale": "D", "shore_min": 40, "shore_max": 60, "confidence": 1.5}', "invalid", "0-1"),
    ('{"material": "wood"}', "invalid", "missing"),
    ('[1, 2]', "invalid", "object"),
])
def test_answer_validation(text, status, needle):
    v = validate_part_answer(text, VOCAB, 0.5)
    assert v.status == status
    if needle:
        assert needle in v.error


def test_http_needs_url_and_model(cli_run, tmp_path):
    ws = _ws(tmp_path, n=1, views=1)
    result = cli_run("query", ws.root, "--backend", "http", ok=False)
    assert result.exit_code == 2 and "--url" in result.output


def test_query_cli_with_mock(cli_run, tmp_path):
    ws = _ws(tmp_path, n=2, views=2)
    result = cli_run("query", ws.root, "--noise", "0.2", "-q", "--save-panels")
    assert "calls made" in result.output
    assert len(list((ws.root / "objects" / "obj00" / "query").glob("*.jpg"))) == 4


def test_identical_calls_in_flight_are_made_once(tmp_path):
    from physlabel.vlm.base import VLMRequest, build_backend
    from physlabel.vlm.cache import CallCache
    from physlabel.vlm.client import VLMClient

    with FakeVLMServer(delay_s=0.3) as server:
        backend = build_backend("http", url=server.url, model="m", concurrency=4)
        client = VLMClient(backend, CallCache(tmp_path / "c.sqlite"), prompt_version="query_v1")
        req = lambda: VLMRequest(images=[b"same-bytes"], prompt="p", schema={}, task="query")
        futures = [client.submit(req()) for _ in range(4)]
        results = [fut.result() for fut in futures]
        assert len(server.requests) == 1
        assert sum(not r.cached for r in results) == 1 and len({r.text for r in results}) == 1
        assert client.ask(req()).cached and len(server.requests) == 1


def test_fake_server_counts_its_delay_from_arrival_and_reports_its_busy_span():
    """What bench_query's steady-state efficiency reads: /_stats spans the first request's
    arrival to the last answer; an answer never comes before delay_s."""
    import json
    import time

    from physlabel.vlm.transport import Transport

    t = Transport(connect_timeout=5, read_timeout=5)
    with FakeVLMServer(delay_s=0.2) as server:
        assert json.loads(t.request("GET", server.url + "/_stats", headers={}).data) == {"posts": 0, "most_in_flight": 0, "span_s": None}
        start = time.monotonic()
        for _ in range(2):
            t.request("POST", server.url + "/v1/chat/completions", body=b"{}", headers={"Content-Type": "application/json"})
        took = time.monotonic() - start
        stats = json.loads(t.request("GET", server.url + "/_stats", headers={}).data)
    assert stats["posts"] == 2 and 0.4 <= stats["span_s"] <= took


def test_missing_local_model_stops_with_one_line(cli_run, tmp_path):
    ws = _ws(tmp_path, n=2, views=1)
    result = cli_run("query", ws.root, "--backend", "local", "--model", tmp_path / "no-such-model", "-q", ok=False)
    assert result.exit_code == 2 and "does not exist" in result.output and "Traceback" not in result.output
    assert not ws.failures("query")  # misuse is not a per-object failure


def _fill_cache(args):
    from physlabel.vlm.cache import CallCache

    path, worker = args
    cache = CallCache(path)  # each process opens (and may switch to WAL) at the same moment
    for i in range(150):
        cache.put(f"{worker}-{i}", {"text": str(i)})
        assert cache.get(f"{worker}-{i}") == {"text": str(i)}
    return worker


def test_cache_shared_by_processes(tmp_path):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from physlabel.vlm.cache import CallCache

    path = tmp_path / "cache.sqlite"
    # an executor, not multiprocessing.Pool: a worker that dies fails the test instead of hanging it
    with ProcessPoolExecutor(4, mp_context=multiprocessing.get_context("spawn")) as pool:
        assert sorted(pool.map(_fill_cache, [(path, w) for w in range(4)])) == [0, 1, 2, 3]
    assert len(CallCache(path)) == 600


def test_panels_read_the_foreground_file_only_where_it_reaches_beyond_the_parts(tmp_path):
    import cv2

    from physlabel.fsutil import atomic_write_bytes
    from physlabel.imageio import write_label_png
    from physlabel.query.stage import PanelJob, view_panels

    f.folder_object(tmp_path / "src", "obj", views=1)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    f.segment_record(ws, "obj")
    view = ws.object_record("obj")["views"][0]
    seg = ws.read_record("segment", "obj")["views"][view["name"]]
    parts = f.part_map(0)

    def panels(entry, fg):
        atomic_write_bytes(ws.object_dir("obj") / "segment" / "000.fg.png", write_label_png(fg.astype(np.uint8) * 255))
        items, failure = view_panels(PanelJob(str(ws.root), "obj", view, {**seg, **entry}, 64, "jpeg", False, False))
        assert failure is None
        return [bytes(data) for _, data, _, _ in items]

    exact = panels({"foreground": "segment/000.fg.png"}, parts > 0)
    wider = cv2.dilate((parts > 0).astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    # a foreground beyond the parts frames the whole-object panel wider: the file is read
    assert panels({"foreground": "segment/000.fg.png"}, wider) != exact
    # where segment recorded that the parts cover it, the file is not needed
    assert panels({"foreground": "segment/000.fg.png", "parts_cover_foreground": True}, wider) == exact


def test_object_threads_share_one_client_and_cache(tmp_path, monkeypatch):
    """The stage's object threads start together; they must build one backend, one client
    (one pool of --concurrency requests in flight) and one cache connection between them,
    however slowly a backend builds (a local model loading its weights)."""
    import threading
    import time

    import physlabel.query.stage as stage_module

    built = []
    real_build = stage_module.build_backend

    def slow_build(name, **options):
        backend = real_build(name, **options)
        built.append(backend)
        time.sleep(0.05)  # every thread that saw no client yet is here now
        return backend

    ws = _ws(tmp_path, n=1, views=1)
    stage = QueryStage(backend="mock")
    monkeypatch.setattr(stage_module, "build_backend", slow_build)
    start = threading.Barrier(6)
    clients = []

    def take():
        start.wait()
        clients.append(stage.client_for(ws))

    threads = [threading.Thread(target=take) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(built) == 1
    assert len({id(c) for c in clients}) == 1 and len({id(c.cache) for c in clients}) == 1
