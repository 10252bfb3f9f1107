"""Human corrections, the review pages and their server, the export, and the dataset card.
(The pages driven in a real browser: test_review_browser.py.)"""
import contextlib
import json
import signal
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

import factories as f
from physlabel.errors import UserError
from physlabel.fsutil import atomic_write_bytes
from physlabel.ingest import ingest
from physlabel.physics import part_physics
from physlabel.review import corrections as rc
from physlabel.review import media
from physlabel.review.data import queue
from physlabel.review.export import export
from physlabel.review.server import make_server
from physlabel.shards import COLUMNS, arrow_schema, decode_index, decode_row, iter_rows, material_rgb, shard_files
from physlabel.stages.rasterize import RasterizeConfig, rasterize
from physlabel.status import workspace_status
from physlabel.workspace import Workspace


def labelled_ws(tmp_path, n=2, views=3) -> Workspace:
    """Objects whose part 1 is accepted wood and part 2 has only a low-confidence answer."""
    for i in range(n):
        f.folder_object(tmp_path / "src", f"obj{i:02d}", views=views)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    for o in ws.object_ids():
        f.label_records(ws, o, {1: "wood", 2: None})
    return ws


def view_rows(ws, object_id, view):
    return [r for r in iter_rows(shard_files(ws.root / "shards" / "data"))
            if r["object_id"] == object_id and r["view"] == view]


def part_entries(row, part):
    """Palette entries of one part in one shard row: (material, label_source, friction)."""
    return {(row["material"][i], row["label_source"][i], row["friction"][i])
            for i, pid in enumerate(row["part_id"]) if pid == part}


class Served:
    """The review server on a free loopback port, in a thread of this process."""

    def __init__(self, ws, **kw):
        self.server = make_server(ws, port=0, **kw)
        self.url = self.server.url
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()

    def post(self, path, body, *, content_type="application/json", headers=None):
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method="POST",
                                     headers={"Content-Type": content_type, **(headers or {})})
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")

    def get(self, path, headers=None):
        req = urllib.request.Request(self.url + path, headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, r.read(), r.headers.get("Content-Type")
        except urllib.error.HTTPError as e:
            return e.code, e.read(), e.headers.get("Content-Type")


@contextlib.contextmanager
def lock_held_elsewhere(ws, command):
    """Another process holds the workspace lock until the block ends."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from physlabel.workspace import Workspace; "
         "l = Workspace.open(sys.argv[1]).lock(sys.argv[2]); l.__enter__(); "
         "print('held', flush=True); sys.stdin.read()", str(ws.root), command],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"  # waits until the other process holds it
        yield holder
    finally:
        if holder.stdin and not holder.stdin.closed:
            holder.stdin.close()
        holder.wait(timeout=120)


CORRECTION = {"object_id": "obj00", "view": "000", "part": 2, "material": "rubber", "shore_scale": "A",
              "shore_min": 40, "shore_max": 60}


# --- corrections are records, win in rasterize, and go stale with their segmentation ---------

def test_a_correction_wins_in_rasterize_and_is_marked_human(tmp_path):
    ws = labelled_ws(tmp_path)
    rasterize(ws, progress=False)
    (row,) = view_rows(ws, "obj00", "000")
    before = part_entries(row, 2)
    assert before and all(e[:2] == (None, None) and np.isnan(e[2]) for e in before)  # unlabelled before
    rc.write_corrections(ws, "obj00", [("000", 2)], material="rubber", shore_scale="A", shore_min=40, shore_max=60,
                         reviewer="ana")
    record = ws.read_record("review", "obj00")
    assert record["corrections"][0]["reviewer"] == "ana" and record["corrections"][0]["time"]
    assert workspace_status(ws)["stages"]["rasterize"]["stale"] == 1  # obj00's shard no longer holds its labels
    rasterize(ws, progress=False)
    (row,) = view_rows(ws, "obj00", "000")
    rubber = part_physics(ws.materials["rubber"], 50, "A")
    ((material, source, friction),) = part_entries(row, 2)
    assert (material, source) == ("rubber", "human") and friction == pytest.approx(rubber.friction)
    maps = decode_row(row)
    truth = f.part_map(0)
    assert np.allclose(maps["shore"][truth == 2], 50.0) and np.allclose(maps["friction"][truth == 2], rubber.friction)
    # only that view's part: the other views keep the model's (missing) label, the other part its wood
    (other,) = view_rows(ws, "obj00", "001")
    assert all(np.isnan(e[2]) for e in part_entries(other, 2))
    assert {e[:2] for e in part_entries(row, 1)} == {("wood", "raw")}
    assert workspace_status(ws)["stages"]["rasterize"]["done"] == 2


def test_corrections_survive_reruns_and_go_stale_when_their_segmentation_changes(tmp_path, cli_run):
    ws = labelled_ws(tmp_path, n=1)
    rc.write_corrections(ws, "obj00", [("000", 2), ("001", 2)], material="steel", shore_scale="D",
                         shore_min=80, shore_max=90)
    cli_run("rasterize", ws.root, "-q")
    cli_run("rasterize", ws.root, "-q", "--force")  # a forced rerun rewrites shards, never the corrections
    assert len(rc.current_corrections(ws, "obj00")) == 2
    out = cli_run("status", ws.root).output
    assert "2 corrections in force (1 objects)" in out and "stale" not in out.split("human")[1]
    # the segmentation of view 000 changes under the correction (part 2 grows), as a re-segment would
    view = ws.object_record("obj00")["views"][0]
    moved = f.part_map(0)
    moved[8:40, 16:40] = np.where(moved[8:40, 16:40] > 0, 2, 0)
    atomic_write_bytes(ws.object_file("obj00", view["gt_parts"]), cv2.imencode(".png", moved)[1].tobytes())
    f.label_records(ws, "obj00", {1: "wood", 2: None})  # segment and query again
    stale = [c for c in rc.read_corrections(ws, "obj00") if c.stale]
    assert [(c.view, c.part) for c in stale] == [("000", 2)] and "changed" in stale[0].stale
    human = workspace_status(ws)["human"]
    assert (human["current"], human["stale"]) == (1, 1) and "obj00" in human["stale_details"]
    out = cli_run("status", ws.root).output
    assert "1 corrections in force" in out and "1 stale" in out and "stale obj00:" in out
    cli_run("rasterize", ws.root, "-q")
    (row0,) = view_rows(ws, "obj00", "000")
    (row1,) = view_rows(ws, "obj00", "001")
    assert all(np.isnan(e[2]) for e in part_entries(row0, 2))  # the stale one no longer applies
    assert {e[:2] for e in part_entries(row1, 2)} == {("steel", "human")}
    # stale corrections lead the review queue
    assert queue(ws)[0]["reasons"][0] == "human label stale"


def test_bad_corrections_are_one_line_errors(tmp_path):
    ws = labelled_ws(tmp_path, n=1)
    cases = [({"material": "unobtainium"}, "unknown material"), ({"shore_scale": "C"}, "scale must be A or D"),
             ({"shore_min": 70, "shore_max": 20}, "0 <= min <= max <= 100"), ({"shore_min": "x"}, "two numbers")]
    for change, needle in cases:
        args = {"material": "rubber", "shore_scale": "A", "shore_min": 40, "shore_max": 60, **change}
        with pytest.raises(UserError, match=needle):
            rc.write_corrections(ws, "obj00", [("000", 2)], **args)
    with pytest.raises(UserError, match="no segmented part 9"):
        rc.write_corrections(ws, "obj00", [("000", 9)], material="rubber", shore_scale="A", shore_min=1, shore_max=2)
    assert not ws.has_record("review", "obj00")


def test_the_queue_puts_missing_labels_first_low_confidence_next_and_corrected_parts_last(tmp_path):
    ws = labelled_ws(tmp_path, n=1, views=2)
    record = ws.read_record("query", "obj00")
    for a in record["answers"]:
        if a["part"] == 1:
            a["confidence"] = 0.55 if a["view"] == "001" else 0.95
    ws.write_record("query", "obj00", record)
    rc.write_corrections(ws, "obj00", [("001", 2)], material="rubber", shore_scale="A", shore_min=40, shore_max=60)
    order = [(r["view"], r["part"], r["reasons"]) for r in queue(ws)]
    assert order[0][:2] == ("000", 2) and "no label" in order[0][2][0]
    assert order[1][:2] == ("001", 1) and order[1][2] == ["low confidence 0.55"]
    assert order[2][:2] == ("000", 1) and order[2][2] == []
    assert order[3][:2] == ("001", 2) and order[3][2][0] == "corrected"


# --- the server: writes through the lock, refuses what it should ---------------------------

def test_the_server_writes_a_track_correction_and_rasterize_uses_it(tmp_path):
    ws = labelled_ws(tmp_path, n=1)
    # a refine record that puts part 2 of every view in one track
    labels = [{"view": v, "part": p, "material": "wood", "shore_scale": "D", "shore_min": 40, "shore_max": 60,
               "refined": True, "track": "t0" if p == 1 else "t1"} for v in ("000", "001", "002") for p in (1,)]
    tracks = [{"track": "t0", "members": [[v, 1] for v in ("000", "001", "002")], "votes": {"wood": 3}, "winner": "wood",
               "margin": 1.0},
              {"track": "t1", "members": [[v, 2] for v in ("000", "001", "002")], "votes": {}, "winner": None}]
    ws.write_record("refine", "obj00", {"upstream": ws.record_fingerprint("query", "obj00"), "labels": labels,
                                        "tracks": tracks, "composite": {"status": "ok", "corrections": []}})
    with Served(ws, reviewer="cli-name") as s:
        status, answer = s.post("api/correct", {**CORRECTION, "track": True})
        assert status == 200 and answer["written"] == 3, answer
        status, page, mime = s.get(f"objects/obj00.html")
        assert status == 200 and mime.startswith("text/html") and b'"source": "human"' in page
        status, png, mime = s.get("media/obj00/panels/000_p2.jpg")
        assert status == 200 and mime == "image/jpeg" and cv2.imdecode(np.frombuffer(png, np.uint8), 1) is not None
    corrections = rc.read_corrections(ws, "obj00")
    assert [(c.view, c.part, c.scope, c.track, c.reviewer) for c in corrections] == \
        [(v, 2, "track", "t1", "cli-name") for v in ("000", "001", "002")]
    rasterize(ws, progress=False)
    for v in ("000", "001", "002"):
        (row,) = view_rows(ws, "obj00", v)
        assert {e[:2] for e in part_entries(row, 2)} == {("rubber", "human")}
        assert {e[:2] for e in part_entries(row, 1)} == {("wood", "refined")}


def test_the_server_says_who_holds_the_lock_and_writes_nothing(tmp_path):
    ws = labelled_ws(tmp_path, n=1)
    with Served(ws) as s:
        with lock_held_elsewhere(ws, "physlabel segment (test holder)"):
            status, answer = s.post("api/correct", CORRECTION)
            assert status == 409 and "test holder" in answer["error"] and "nothing was written" in answer["error"]
            assert not ws.has_record("review", "obj00")
        status, answer = s.post("api/correct", CORRECTION)  # the holder has exited
        assert status == 200 and ws.has_record("review", "obj00")


def test_the_server_refuses_cross_site_writes_and_bad_requests(tmp_path):
    ws = labelled_ws(tmp_path, n=1)
    assert make_server(ws, port=0).server_address[0] == "127.0.0.1"
    with Served(ws) as s:
        assert s.post("api/correct", json.dumps(CORRECTION).encode(), content_type="text/plain")[0] == 415
        assert s.post("api/correct", CORRECTION, headers={"Origin": "http://evil.example"})[0] == 403
        assert s.get("index.html", headers={"Host": "evil.example:80"})[0] == 403
        status, answer = s.post("api/correct", {**CORRECTION, "material": "unobtainium"})
        assert status == 400 and "unknown material" in answer["error"]
        status, answer = s.post("api/correct", {**CORRECTION, "object_id": "../x"})
        assert status == 400 and "bad part reference" in answer["error"]
        assert s.post("api/correct", b"{not json")[0] == 400
        assert s.get("objects/nope.html")[0] == 404 and s.get("media/obj00/views/..%2F..%2Fworkspace.json")[0] == 404
        assert not ws.has_record("review", "obj00")
        status, answer = s.post("api/correct", CORRECTION)
        assert status == 200
        status, answer = s.post("api/remove", CORRECTION)
        assert status == 200 and answer["removed"] == 1 and not ws.has_record("review", "obj00")


def test_port_in_use_is_one_line(tmp_path, cli_run):
    ws = labelled_ws(tmp_path, n=1)
    with Served(ws) as s:
        port = s.server.server_address[1]
        result = cli_run("review", ws.root, "--port", port, ok=False)
    assert result.exit_code == 2 and "choose another --host or --port" in result.output and "Traceback" not in result.output


def _ipv6_loopback() -> bool:
    import socket

    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback(), reason="this machine has no IPv6 loopback")
def test_the_server_listens_on_ipv6_loopback(tmp_path):
    """--host ::1, a loopback address the server accepts, failed to bind (an IPv4 socket)."""
    ws = labelled_ws(tmp_path, n=1)
    with Served(ws, host="::1") as s:
        assert s.url.startswith("http://[::1]:")
        status, page, _ = s.get("index.html")
        assert status == 200 and b"obj00" in page
        assert s.get("index.html", headers={"Host": "evil.example"})[0] == 403


# --- static export ---------------------------------------------------------------------------

class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links = []

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("href", "src") and value:
                self.links.append(value)


def test_export_writes_pages_whose_links_all_resolve_on_disk(tmp_path, cli_run):
    ws = labelled_ws(tmp_path)
    out = tmp_path / "export"
    result = cli_run("review", ws.root, "--export", out)
    assert "exported 2 objects (6 views, 12 part images)" in result.output
    pages = [out / "index.html", out / "summary.html", *sorted((out / "objects").glob("*.html"))]
    assert len(pages) == 4
    for page in pages:
        text = page.read_text()
        assert "static export: read-only" in text and str(tmp_path) not in text
        parser = _Links()
        parser.feed(text)
        for link in parser.links:
            target = link.split("#")[0]
            assert (page.parent / target).resolve().is_file(), f"{page.name}: {link}"
    data = json.loads((out / "objects" / "obj00.html").read_text().split("application/json>")[1].split("</script>")[0])
    assert data["live"] is False and {p["key"] for p in data["parts"]} == {f"{v}:{p}" for v in ("000", "001", "002")
                                                                           for p in (1, 2)}
    with pytest.raises(UserError, match="inside the workspace"):
        export(ws, ws.root / "pages")


def test_exported_panels_are_named_by_what_they_hold(tmp_path):
    """A panel the query saved as PNG (--panel-format png --save-panels) was exported as
    .jpg; the page links each panel by its real format, and the file is that format."""
    ws = labelled_ws(tmp_path)
    composed, _ = media.panel_image(ws, "obj00", "000", 1)
    png = cv2.imencode(".png", cv2.imdecode(np.frombuffer(composed, np.uint8), cv2.IMREAD_COLOR))[1].tobytes()
    (ws.object_dir("obj00") / "query").mkdir(exist_ok=True)
    (ws.object_dir("obj00") / "query" / "000_p1.png").write_bytes(png)
    out = tmp_path / "export"
    export(ws, out, progress=False)
    data = json.loads((out / "objects" / "obj00.html").read_text().split("application/json>")[1].split("</script>")[0])
    panels = {p["key"]: p["panel"] for p in data["parts"]}
    assert panels["000:1"].endswith("000_p1.png") and panels["000:2"].endswith("000_p2.jpg")
    assert (out / "objects" / panels["000:1"]).resolve().read_bytes() == png
    assert (out / "objects" / panels["000:2"]).resolve().read_bytes()[:3] == b"\xff\xd8\xff"  # JPEG


# --- shards that present themselves ----------------------------------------------------------

def test_dataset_card_describes_columns_and_sources_without_local_paths(tmp_path, cli_run):
    ws = labelled_ws(tmp_path)
    rc.write_corrections(ws, "obj00", [("000", 2)], material="rubber", shore_scale="A", shore_min=40, shore_max=60)
    cli_run("rasterize", ws.root, "-q")
    card = (ws.root / "shards" / "README.md").read_text()
    info = json.loads((ws.root / "shards" / "dataset_info.json").read_text())
    for text in (card, json.dumps(info)):
        assert str(tmp_path) not in text and "/tmp" not in text
    assert "License: **not set**" in card and "\nlicense:" not in card.split("---")[1] and info["license"] is None
    assert "task_categories:\n- image-segmentation" in card and "- physical-properties" in card
    for name in arrow_schema().names:
        assert f"| `{name}` |" in card and name in info["columns"]
    assert "label_color" not in info["columns"]
    assert "| `human` |" in card and info["label_sources"]["entries"] == {"human": 1, "raw": 6}
    cli_run("rasterize", ws.root, "-q", "--license", "cc-by-4.0")
    card = (ws.root / "shards" / "README.md").read_text()
    assert "license: cc-by-4.0" in card.split("---")[1] and "not set" not in card
    result = cli_run("rasterize", ws.root, "-q", "--license", "CC BY 4.0", ok=False)
    assert result.exit_code == 2 and "is not a license id" in result.output


def test_color_column_renders_materials_and_is_part_of_the_fingerprint(tmp_path, cli_run):
    datasets = pytest.importorskip("datasets")
    ws = labelled_ws(tmp_path, n=1)
    cli_run("rasterize", ws.root, "-q")
    path = shard_files(ws.root / "shards" / "data")[0]
    assert "label_color" not in pq.read_schema(path).names
    out = cli_run("rasterize", ws.root, "-q", "--color-column").output
    assert "1 done" in out  # not "already finished": the colour column changes the shard
    assert "label_color" in pq.read_schema(path).names
    row = next(iter_rows([path]))
    colour = cv2.cvtColor(cv2.imdecode(np.frombuffer(row["label_color"]["bytes"], np.uint8), 1), cv2.COLOR_BGR2RGB)
    truth = f.part_map(int(row["view"]))
    assert (colour[truth == 1] == material_rgb(ws.materials["wood"].id)).all()
    assert (colour[truth == 0] == 0).all() and (colour[truth == 2] == material_rgb(-1)).all()
    assert decode_index(row["label_index"]).shape == colour.shape[:2]
    ds = datasets.load_dataset("parquet", data_dir=str(ws.root / "shards" / "data"))
    assert ds[next(iter(ds))][0]["label_color"].mode == "RGB"
    assert "label_color" in json.loads((ws.root / "shards" / "dataset_info.json").read_text())["columns"]
    assert set(COLUMNS) >= set(arrow_schema(color=True).names)


def test_review_command_serves_on_loopback_until_interrupted(tmp_path):
    ws = labelled_ws(tmp_path, n=1)
    # SIGINT back to its default in the child: a suite started as a background job (`&`,
    # as a CI script may) inherits it ignored, and Python then leaves Ctrl-C ignored too
    proc = subprocess.Popen([sys.executable, "-m", "physlabel.cli.main", "review", str(ws.root), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()  # waits for the address line
        url = line.split(": ", 1)[1].split()[0]
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=60) as r:
            assert r.status == 200 and b"Review queue: 6 parts in 1 objects" in r.read()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0 and "stopped" in out and "Traceback" not in out
    finally:
        if proc.poll() is None:
            proc.kill()


def test_pages_of_a_workspace_not_yet_labelled(tmp_path):
    f.folder_object(tmp_path / "src", "obj00", views=2)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    with Served(ws) as s:
        for path in ("index.html", "summary.html", "objects/obj00.html"):
            status, page, _ = s.get(path)
            assert status == 200, path
        assert b"0 parts in 1 objects" in s.get("index.html")[1] and b"(not segmented)" in s.get("objects/obj00.html")[1]
        assert s.get("media/obj00/panels/000_p1.jpg")[0] == 404
        status, answer = s.post("api/correct", CORRECTION)
        assert status == 400 and "no part 2 in view 000" in answer["error"]
