"""The Ray executor: same records as a local run, resumable when a worker dies."""
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ray = pytest.importorskip("ray")

import factories as f  # noqa: E402
from physlabel.errors import UserError  # noqa: E402
from physlabel.ingest import ingest  # noqa: E402
from physlabel.query.stage import QueryStage  # noqa: E402
from physlabel.segment.stage import SegmentStage  # noqa: E402
from physlabel.stages.ray_executor import drive_ray  # noqa: E402
from physlabel.stages.runner import DONE, FAILED, SKIPPED, ObjectWork, Outcome, run_stage  # noqa: E402
from physlabel.workspace import Workspace  # noqa: E402

N_OBJECTS = 4
TIMING_FIELDS = {"latency_s"}
RAY = {"workers": 2, "cpus_per_worker": 0.5, "progress": False}  # 2 actors fit the 2-CPU cluster


@pytest.fixture(scope="module", autouse=True)
def cluster():
    # Actors unpickle the test's stage wrappers: ship this module by value, not by name.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 * 2**20, log_to_driver=False,
             configure_logging=False)
    yield
    ray.shutdown()


def query_stage():
    return QueryStage(backend="mock", backend_options={"noise": 0.3})


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    src = tmp_path_factory.mktemp("ray") / "src"
    for i in range(N_OBJECTS):
        root = f.folder_object(src, f"obj{i:02d}", views=3)
        # The factory's objects are pixel-identical, and the VLM cache is keyed on request
        # content: identical panels of different objects would share one cached answer, and
        # which object makes the call would depend on scheduling. Make every object distinct.
        for png in root.glob("*.png"):
            image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            image[..., :3] = np.clip(image[..., :3].astype(int) + 4 * i, 0, 255).astype(np.uint8)
            assert cv2.imwrite(str(png), image)
    return src


def new_ws(src: Path, name: str) -> Workspace:
    ingest(src, src.parent / name, progress=False)
    return Workspace.open(src.parent / name)


def records(ws: Workspace, stage: str) -> dict:
    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k not in TIMING_FIELDS}
        if isinstance(value, list):
            return [strip(v) for v in value]
        return value
    return {o: strip(r) for o, r in ws.iter_records(stage)}


@pytest.fixture(scope="module")
def local(source):
    ws = new_ws(source, "ws_local")
    run_stage(ws, SegmentStage(), progress=False)
    run_stage(ws, query_stage(), progress=False)
    return {"segment": records(ws, "segment"), "query": records(ws, "query")}


class KillOnce:
    """A stage wrapper whose worker process dies the first time it meets `victim`
    (every time when `always`), as a crash or an out-of-memory kill would."""

    def __init__(self, inner, victim: str, marker: Path, always: bool = False):
        self.inner, self.victim, self.marker, self.always = inner, victim, str(marker), always
        self.name, self.upstream = inner.name, inner.upstream

    def config(self):
        return self.inner.config()

    def process(self, ws, object_id):
        if object_id == self.victim and (self.always or not os.path.exists(self.marker)):
            with open(self.marker, "a") as fh:
                fh.write("died\n")
            os._exit(1)
        return self.inner.process(ws, object_id)


def test_ray_run_equals_local_run_and_resumes(source, local):
    ws = new_ws(source, "ws_ray")
    ids = ws.object_ids()
    for stage in (SegmentStage(), query_stage()):
        report = drive_ray(stage.name, ids, ObjectWork.for_stage(ws, stage), **RAY)
        assert report.counts[DONE] == N_OBJECTS and not report.counts[FAILED], report.summary()
        assert records(ws, stage.name) == local[stage.name]
    # A rerun finds everything finished: nothing is redone.
    report = drive_ray("query", ids, ObjectWork.for_stage(ws, query_stage()), **RAY)
    assert report.counts[SKIPPED] == N_OBJECTS and report.counts[DONE] == 0


def test_killed_worker_loses_only_its_object(source, local, tmp_path):
    ws = new_ws(source, "ws_kill")
    marker = tmp_path / "killed"
    stage = KillOnce(SegmentStage(), "obj01", marker)
    report = drive_ray("segment", ws.object_ids(), ObjectWork.for_stage(ws, stage), **RAY)
    assert marker.read_text() == "died\n"  # the worker really died once
    assert report.counts[DONE] == N_OBJECTS and not report.counts[FAILED], report.summary()
    assert records(ws, "segment") == local["segment"]
    assert ws.failures("segment") == {}


def test_object_that_always_kills_its_worker_is_recorded_failed(source, local, tmp_path):
    ws = new_ws(source, "ws_poison")
    marker = tmp_path / "killed"
    stage = KillOnce(SegmentStage(), "obj02", marker, always=True)
    report = drive_ray("segment", ws.object_ids(), ObjectWork.for_stage(ws, stage), max_actor_restarts=1, **RAY)
    assert marker.read_text() == "died\n" * 2  # first try + one retry
    assert report.counts[DONE] == N_OBJECTS - 1 and report.counts[FAILED] == 1, report.summary()
    reason = ws.failures("segment")["obj02"]
    assert "worker died 2 times" in reason and reason in report.reasons
    assert ws.read_record("segment", "obj02") is None
    good = {o: r for o, r in local["segment"].items() if o != "obj02"}
    assert records(ws, "segment") == good


def test_missing_ray_is_a_one_line_user_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(UserError) as info:
        drive_ray("segment", ["a"], lambda item: Outcome(DONE), workers=1, progress=False)
    message = str(info.value)
    assert "pip install 'physlabel[ray]'" in message and "\n" not in message


def test_executor_options():
    import click
    from click.testing import CliRunner

    from physlabel.cli.executor_options import executor_kwargs, executor_options

    @click.command()
    @executor_options
    def cmd(**kw):
        click.echo(json.dumps(executor_kwargs(**kw)))

    out = CliRunner().invoke(cmd, ["--executor", "ray", "--ray-address", "auto", "--gpus-per-worker", "1"])
    assert json.loads(out.output) == {"executor": "ray", "ray_address": "auto", "cpus_per_worker": 1.0,
                                      "gpus_per_worker": 1.0}
    assert json.loads(CliRunner().invoke(cmd, []).output) == {"executor": "local"}
    with pytest.raises(UserError):
        executor_kwargs("local", None, None, 1.0)
