"""The three-panel image: the spliced JPEG is the encoder's own file, and reusing one
composer across a view's parts gives the same images as a fresh one per part."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from physlabel.query.jpeg_rows import encode_rows, splice, split_rows
from physlabel.query.panels import PanelComposer


def _view(seed: int = 0, size: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A textured BGR view with five overlapping rectangular parts (ids 1..5)."""
    rng = np.random.default_rng(seed)
    parts = np.zeros((size, size), np.int32)
    for pid in range(1, 6):
        y, x = rng.integers(0, size - 60, 2)
        h, w = rng.integers(10, 60, 2)
        parts[y:y + h, x:x + w] = pid
    colours = rng.integers(30, 230, (6, 3))
    colours[0] = 250
    bgr = (colours[parts] + rng.normal(0, 12, (size, size, 3))).clip(0, 255).astype(np.uint8)
    return bgr, parts


@pytest.mark.parametrize("panel", [64, 96])
def test_spliced_jpeg_is_the_encoders_file_for_the_whole_canvas(panel):
    bgr, parts = _view()
    parts[101, 101] = 6  # one pixel: gone from the panel-size part map, so nothing is highlighted
    composer = PanelComposer(bgr, parts, panel=panel)
    assert not (composer.small_parts == 6).any()
    for pid in (1, 3, 6, 5, 1):  # per part only the rows its highlight touched are encoded again
        data, mime = composer.encoded(pid, "jpeg")
        canvas = cv2.cvtColor(composer.compose(pid), cv2.COLOR_RGB2BGR)
        ok, whole = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, 90,
                                                  cv2.IMWRITE_JPEG_RST_INTERVAL, panel // 16])
        assert mime == "image/jpeg" and ok
        assert data == whole.tobytes()
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape == (panel, 3 * panel, 3)


def test_panel_sizes_off_the_mcu_grid_and_png_encode_the_canvas():
    bgr, parts = _view(1)
    composer = PanelComposer(bgr, parts, panel=70)  # not a multiple of 16: no splicing
    data, _ = composer.encoded(2, "jpeg")
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (70, 210, 3)
    png, mime = composer.encoded(2, "png")
    assert mime == "image/png"
    lossless = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert (lossless == composer.compose(2)).all()


def test_one_composer_for_all_parts_equals_a_fresh_one_per_part():
    bgr, parts = _view(2)
    shared = PanelComposer(bgr, parts, panel=80)
    order = [4, 1, 5, 2, 3, 1]  # revisiting a part after others, so a stale highlight would show
    for pid in order:
        assert (shared.compose(pid) == PanelComposer(bgr, parts, panel=80).compose(pid)).all()


def test_splice_refuses_progressive_and_misaligned_input():
    bgr, _ = _view(3, size=64)
    with pytest.raises(ValueError):
        encode_rows(np.ascontiguousarray(bgr[:, :60]), 30, 90)  # 30 px runs are not whole MCUs
    ok, progressive = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    with pytest.raises(ValueError):
        split_rows(progressive.tobytes())


def test_splice_of_two_images_decodes_to_both_side_by_side():
    left, _ = _view(4, size=64)
    right, _ = _view(5, size=64)
    with pytest.raises(ValueError):  # one restart interval per scan: the runs must match
        splice([encode_rows(left, 64, 95), encode_rows(right, 32, 95)], [1, 2])
    joined = splice([encode_rows(left, 32, 95), encode_rows(right, 32, 95)], [2, 2])
    decoded = cv2.imdecode(np.frombuffer(joined, np.uint8), cv2.IMREAD_COLOR).astype(int)
    assert decoded.shape == (64, 128, 3)
    # each half decodes as its own JPEG would (up to chroma smoothing across the seam)
    for half, image in ((decoded[:, :64], left), (decoded[:, 64:], right)):
        ok, alone = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        alone = cv2.imdecode(alone, cv2.IMREAD_COLOR).astype(int)
        assert np.abs(half - alone).mean() < 1.0 < np.abs(half - (right if image is left else left)).mean()


def _answers_without_timing(ws):
    return {o: [{k: v for k, v in a.items() if k != "latency_s"} for a in r["answers"]] for o, r in ws.iter_records("query")}


def test_panels_built_in_worker_processes_give_the_same_records(tmp_path):
    import factories as f
    from physlabel.ingest import ingest
    from physlabel.query.stage import QueryStage
    from physlabel.stages.runner import run_stage
    from physlabel.vlm.fake_server import FakeVLMServer
    from physlabel.workspace import Workspace

    for i in range(3):
        f.folder_object(tmp_path / "src", f"obj{i:02d}", views=3)
    records = {}
    with FakeVLMServer() as server:
        for workers in (0, 2):
            ingest(tmp_path / "src", tmp_path / f"ws{workers}", progress=False)
            ws = Workspace.open(tmp_path / f"ws{workers}")
            for o in ws.object_ids():
                f.segment_record(ws, o)
            stage = QueryStage(backend="http", panel_workers=workers,
                               backend_options={"url": server.url, "model": "m", "concurrency": 4})
            report = run_stage(ws, stage, progress=False)
            assert report.counts["done"] == 3
            records[workers] = _answers_without_timing(ws)
        images = [r["messages"][0]["content"][1]["image_url"]["url"] for r in server.requests]
    assert records[0] == records[2]
    half = len(images) // 2  # the factory's objects look alike: identical panels are asked once
    assert half and sorted(images[:half]) == sorted(images[half:])  # the same bytes, whichever process built them


def test_panel_workers_need_one_local_process(cli_run, tmp_path):
    import factories as f
    from physlabel.ingest import ingest

    f.folder_object(tmp_path / "src", "obj00", views=1)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    result = cli_run("query", tmp_path / "ws", "--panel-workers", "2", "--workers", "2", ok=False)
    assert result.exit_code == 2 and "--panel-workers applies to one local process" in result.output


def test_panel_workers_run_at_a_lower_priority_than_the_requests_process():
    """The process that keeps requests in flight must get a core the moment an answer
    arrives; the panel workers take what is left (panel_pool.WORKER_NICE)."""
    import os

    from physlabel.query.panel_pool import WORKER_NICE, close_panel_pools, panel_pool

    try:
        worker_nice = panel_pool(1).submit(os.nice, 0).result()
    finally:
        close_panel_pools()
    assert worker_nice == min(19, os.nice(0) + WORKER_NICE) > os.nice(0) or os.nice(0) == 19


def test_panel_workers_exit_when_their_process_is_killed(tmp_path):
    """A killed query run (SIGKILL: no clean-up runs) leaves no panel worker behind."""
    import os
    import signal
    import subprocess
    import sys
    import time

    code = ("import os, sys\nfrom physlabel.query.panel_pool import panel_pool\n"
            "print(panel_pool(1).submit(os.getpid).result(), flush=True)\nsys.stdin.read()\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    for _ in range(600):  # the worker polls for its parent every second; this only bounds a hang
        if not Path(f"/proc/{worker}").exists() or "zombie" in _state(worker):
            break
        time.sleep(0.2)
    assert not Path(f"/proc/{worker}").exists() or "zombie" in _state(worker)


def _state(pid: int) -> str:
    try:
        return next(line for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith("State"))
    except (OSError, StopIteration):
        return "zombie"


def test_a_panel_reaches_the_requests_process_as_its_bytes_and_digest_only():
    """What a panel worker hands over crosses a pipe: the base64 form would more than double it."""
    import base64
    import hashlib
    import os
    import pickle

    from physlabel.vlm.base import EncodedImage, image_b64, image_sha256

    image = EncodedImage.of(os.urandom(60_000))
    assert image_b64(image) == base64.b64encode(image)  # made, and kept, before it is sent again
    sent = pickle.dumps(image)
    assert len(sent) < len(image) + 256
    back = pickle.loads(sent)
    assert isinstance(back, EncodedImage) and bytes(back) == bytes(image)
    assert back.sha256 == image.sha256 == hashlib.sha256(image).digest()  # the digest made the trip
    assert image_b64(back) == base64.b64encode(image)
    assert image_sha256(pickle.loads(pickle.dumps(EncodedImage(b"plain")))) == hashlib.sha256(b"plain").digest()
