"""The review server's write endpoints refuse malformed fields with a 400 naming the field
(never a traceback and a closed connection), and save nothing."""
import json
import threading
import urllib.error
import urllib.request

import pytest

import factories as f
from physlabel.errors import UserError
from physlabel.ingest import ingest
from physlabel.review import corrections as rc
from physlabel.review.server import make_server
from physlabel.workspace import Workspace

CORRECTION = {"object_id": "obj00", "view": "000", "part": 2, "material": "rubber", "shore_scale": "A",
              "shore_min": 40, "shore_max": 60}


@pytest.fixture
def ws(tmp_path):
    """One object whose parts 1 and 2 are segmented and labelled."""
    f.folder_object(tmp_path / "src", "obj00", views=2)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    f.label_records(ws, "obj00", {1: "wood", 2: None})
    return ws


@pytest.fixture
def post(ws):
    """POST a JSON body to the review server on a free loopback port: (status, answer)."""
    server = make_server(ws, host="127.0.0.1", port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()

    def send(path, body):
        req = urllib.request.Request(server.url + path, data=json.dumps(body).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())
    yield send
    server.shutdown()
    server.server_close()


@pytest.mark.parametrize("field,value,needle", [
    ("part", 1e400, "part must be an integer"),  # JSON 1e400 is infinity: int() overflowed
    ("part", 1.7, "part must be an integer"),  # int() truncated it to part 1
    ("part", 2.0, "part must be an integer"),
    ("part", True, "part must be an integer"),
    ("part", "two", "part must be an integer"),
    ("part", None, "part must be an integer"),
    ("part", [2], "part must be an integer"),
    ("material", ["wood"], "material must be a string"),  # unhashable: TypeError
    ("material", {"name": "wood"}, "material must be a string"),
    ("reviewer", 5, "reviewer must be a string"),  # (5).strip(): AttributeError
    ("reviewer", ["me"], "reviewer must be a string"),
    ("track", "no", "track must be true or false"),  # bool("no") is True
    ("shore_min", True, "Shore range must be two numbers"),  # float(True) is 1
    ("shore_scale", ["A"], "Shore scale must be A or D"),
])
def test_a_malformed_field_is_a_400_naming_it(ws, post, field, value, needle):
    status, answer = post("api/correct", {**CORRECTION, field: value})
    assert status == 400 and needle in answer["error"], answer
    assert "\n" not in answer["error"]
    assert not ws.has_record("review", "obj00")


@pytest.mark.parametrize("value", [1e400, 1.7, True, "x"])
def test_removal_checks_the_part_too(ws, post, value):
    status, answer = post("api/remove", {**CORRECTION, "part": value})
    assert status == 400 and "part must be an integer" in answer["error"], answer


def test_the_server_still_answers_after_malformed_requests(ws, post):
    for body in ({**CORRECTION, "part": 1e400}, {**CORRECTION, "material": ["wood"]}, {**CORRECTION, "reviewer": 5}):
        assert post("api/correct", body)[0] == 400
    status, answer = post("api/correct", {**CORRECTION, "part": "2", "reviewer": " ann "})  # integer text is a part
    assert status == 200, answer
    (c,) = rc.read_corrections(ws, "obj00")
    assert (c.part, c.material, c.reviewer) == (2, "rubber", "ann")
    assert post("api/correct", {**CORRECTION, "part": 999})[0] == 400  # what already worked still does
    assert post("api/correct", {**CORRECTION, "shore_max": float("nan")})[0] == 400


def test_write_corrections_refuses_a_reviewer_that_is_not_text(ws):
    with pytest.raises(UserError, match="reviewer must be a string"):
        rc.write_corrections(ws, "obj00", [("000", 2)], material="rubber", shore_scale="A", shore_min=40,
                             shore_max=60, reviewer=5)
    with pytest.raises(UserError, match="material must be a string"):
        rc.write_corrections(ws, "obj00", [("000", 2)], material=["rubber"], shore_scale="A", shore_min=40,
                             shore_max=60)
    assert not ws.has_record("review", "obj00")
