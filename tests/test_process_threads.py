"""--workers N with a stage that waits on a server: N processes, each with its objects
in flight on threads (physlabel/stages/process_threads.py)."""
import os

import cv2
import numpy as np
import pytest

import factories as f
from physlabel.errors import UserError
from physlabel.ingest import ingest
from physlabel.imageio import part_ids_in, read_label_png
from physlabel.query.stage import QueryStage
from physlabel.stages.process_threads import map_on_process_threads
from physlabel.stages.report import DONE, Outcome
from physlabel.stages.runner import run_stage
from physlabel.vlm.fake_server import FakeVLMServer
from physlabel.workspace import Workspace


def test_query_workers_each_keep_several_objects_in_flight(tmp_path):
    """Two processes of two object threads (concurrency 8 each): the server must see more
    requests at once than two objects hold, which one object per process never sends."""
    for i in range(4):
        root = f.folder_object(tmp_path / "src", f"obj{i:02d}", views=1)
        view = cv2.imread(str(root / "000.png"), cv2.IMREAD_UNCHANGED)
        view[..., :3] = np.clip(view[..., :3].astype(int) + 9 * i, 0, 255)  # the objects' panels differ
        cv2.imwrite(str(root / "000.png"), view)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    parts = []
    for o in ws.object_ids():
        f.segment_record(ws, o)
        view = ws.read_record("segment", o)["views"]["000"]
        parts.append(len(part_ids_in(read_label_png(ws.object_file(o, view["parts"])))))
    assert max(parts) < 8  # else one object per process could fill the 8 slots too
    one_object_each = 2 * max(parts)
    # answers wait (at most a minute) until one more than that is in flight
    with FakeVLMServer(hold_until_in_flight=one_object_each + 1, hang_s=60.0) as server:
        stage = QueryStage(backend="http", backend_options={"url": server.url, "model": "m", "concurrency": 8})
        assert stage.object_threads == 2
        report = run_stage(ws, stage, workers=2, progress=False)
        stats = server.stats()
    assert report.counts["done"] == 4 and stats["posts"] == sum(parts)
    assert stats["most_in_flight"] > one_object_each


class Work:
    """Picklable work for the spawned workers: 'stop' raises a stop, 'die' kills its process."""

    def __call__(self, item):
        if item == "stop":
            raise UserError("stopped by item stop")
        if item == "die":
            os._exit(3)
        return Outcome(DONE, f"{item} in {os.getpid()}")


def test_a_stop_is_raised_and_every_outcome_before_it_counted():
    outcomes = []
    with pytest.raises(UserError, match="stopped by item stop"):
        map_on_process_threads(["a", "b", "stop", *"cdefgh"], Work(), processes=2, threads=2, tally=outcomes.append)
    assert all(o.status == DONE for o in outcomes) and len(outcomes) <= 8


def test_outcomes_of_every_item_come_back_from_both_processes():
    outcomes = []
    items = [f"i{k}" for k in range(40)]
    map_on_process_threads(items, Work(), processes=2, threads=3, tally=outcomes.append)
    assert sorted(o.reason.split()[0] for o in outcomes) == sorted(items)
    assert all(o.status == DONE for o in outcomes)


def test_a_worker_that_dies_raises_instead_of_waiting_forever():
    from concurrent.futures.process import BrokenProcessPool

    with pytest.raises(BrokenProcessPool, match="ended abruptly"):
        map_on_process_threads(["a", "die", "b"], Work(), processes=2, threads=2, tally=lambda o: None)


def test_a_worker_may_start_processes_of_its_own(tmp_path):
    """Query's panel workers inside each of --workers' processes (the Python API allows
    it; the CLI keeps them to one process): a daemonic worker could start none."""
    for i in range(2):
        f.folder_object(tmp_path / "src", f"obj{i:02d}", views=1)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    for o in ws.object_ids():
        f.segment_record(ws, o)
    with FakeVLMServer() as server:
        stage = QueryStage(backend="http", panel_workers=1,
                           backend_options={"url": server.url, "model": "m", "concurrency": 8})
        report = run_stage(ws, stage, workers=2, progress=False)
    assert report.counts["done"] == 2, ws.failures("query")
