"""`physlabel describe` and `physlabel ask` from the command line, on a tiny trained checkpoint,
with the mock backend and the fake HTTP server."""
import json
import re

import cv2
import numpy as np
import pytest

import factories as f
from click.testing import CliRunner

from physlabel.ask.table import show
from physlabel.vlm.fake_server import FakeVLMServer


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return f.tiny_run(tmp_path_factory.mktemp("run"))


def _image(path, colours, seed=0):
    """A two-part object (body and handle) on a light backdrop."""
    rng = np.random.default_rng(seed)
    rgb = np.full((90, 120, 3), 235, np.uint8)
    rgb[15:75, 20:70] = colours[0]
    rgb[30:60, 70:100] = colours[1]
    rgb[15:75, 20:100] = np.clip(rgb[15:75, 20:100].astype(int) + rng.integers(-4, 5, (60, 80, 3)), 0, 255)
    cv2.imwrite(str(path), cv2.cvtColor(rgb.astype(np.uint8), cv2.COLOR_RGB2BGR))
    return path


def _invoke(*args, input=None):
    from physlabel.cli.main import cli

    return CliRunner().invoke(cli, [str(a) for a in args], input=input, catch_exceptions=False)


def test_describe_writes_caption_table_and_picture_and_goes_on_after_a_bad_image(run, tmp_path):
    a = _image(tmp_path / "mug.png", [(180, 60, 50), (40, 40, 40)])
    b = _image(tmp_path / "box.png", [(60, 160, 60), (200, 200, 40)], seed=1)
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    out = tmp_path / "out"
    args = ["describe", a, tmp_path / "broken.png", b, "--checkpoint", run, "--out", out, "--preprocess", "pad", "-q"]
    result = _invoke(*args)
    assert result.exit_code == 1
    assert re.search(r"broken\.png: error: .+", result.stderr) and "1 of 3 images failed" in result.stderr
    for name in ("mug", "box"):
        table = json.loads((out / name / "regions.json").read_text())
        record = json.loads((out / name / "describe.json").read_text())
        caption = (out / name / "caption.txt").read_text().strip()
        assert table["regions"] and table["object"]["regions"] == len(table["regions"])
        assert caption == record["caption"] and record["grounded"] and record["grounding"]["checked"] > 0
        assert f"about {show('mass', table['object']['mass_kg'])[0]}" in caption
        assert f"grip lowest-force region: region {table['object']['lowest_force_region']}" in caption
        picture = cv2.imread(str(out / name / "regions.png"))
        assert picture.shape[:2] == (90, 120)
        assert record["tries"][0]["mock"] and not record["tries"][0]["cached"]
    again = _invoke(*args)
    assert again.exit_code == 1
    assert json.loads((out / "mug" / "describe.json").read_text())["tries"][0]["cached"]


def test_describe_through_the_fake_http_server_marks_an_invented_mass(run, tmp_path):
    image = _image(tmp_path / "mug.png", [(180, 60, 50), (40, 40, 40)])
    mass = re.compile(r"object: mass (\S+ kg)")

    def answer(body):  # quotes the table's mass, then makes one up
        prompt = body["messages"][-1]["content"][0]["text"] if isinstance(body["messages"][-1]["content"], list) \
            else body["messages"][0]["content"][0]["text"]
        return f"a mug: a ceramic body (region 1); about {mass.search(prompt).group(1)}, or 4.2 kg with coffee"

    with FakeVLMServer(answer_fn=answer) as server:
        result = _invoke("describe", image, "--checkpoint", run, "--out", tmp_path / "out", "--preprocess", "pad",
                         "--backend", "http", "--url", server.url, "--model", "m", "--json")
        bodies = list(server.requests)
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout)[0]
    assert len(bodies) == 2 and not record["grounded"] and record["grounding"]["ungrounded"] == ["4.2 kg"]
    assert "or [ungrounded: 4.2 kg] with coffee" in record["caption"]
    assert "response_format" not in bodies[0] and "not in the table" in json.dumps(bodies[1]["messages"][-1])


def test_ask_answers_questions_in_order_with_context(run, tmp_path):
    image = _image(tmp_path / "mug.png", [(180, 60, 50), (40, 40, 40)])
    out = tmp_path / "out"
    result = _invoke("ask", image, "--checkpoint", run, "--out", out, "--preprocess", "pad", "-q",
                     "--question", "Where should a robot grip it?", "--question", "How hard is that region?")
    assert result.exit_code == 0, result.output
    table = json.loads((out / "mug" / "regions.json").read_text())
    best = table["object"]["lowest_force_region"]
    lines = result.stdout.strip().splitlines()
    assert lines[0] == "Q: Where should a robot grip it?" and f"region {best}" in lines[1]
    assert lines[3].startswith(f"A: Region {best} (")  # "that region" is the one the first answer named
    turns = json.loads((out / "mug" / "conversation.json").read_text())["turns"]
    assert [t["question"] for t in turns] == ["Where should a robot grip it?", "How hard is that region?"]
    assert all(t["grounded"] for t in turns)


def test_ask_reads_questions_interactively_and_marks_invented_numbers(run, tmp_path):
    image = _image(tmp_path / "mug.png", [(180, 60, 50), (40, 40, 40)])
    out = tmp_path / "out"
    result = _invoke("ask", image, "--checkpoint", run, "--out", out, "--preprocess", "pad", "--mock-invent", "1",
                     input="How heavy is it?\nWhat is it made of?\n\nnever asked\n")
    assert result.exit_code == 0, result.output
    answers = result.stdout.strip().splitlines()
    assert len(answers) == 2 and all(re.search(r"\[ungrounded: \d+\.\d+ kg\]", a) for a in answers)
    turns = json.loads((out / "mug" / "conversation.json").read_text())["turns"]
    assert [t["question"] for t in turns] == ["How heavy is it?", "What is it made of?"]
    assert all(t["retried"] and not t["grounded"] for t in turns)


def test_ask_stops_with_one_line_when_the_server_is_down_or_sam2_has_no_model(run, tmp_path):
    image = _image(tmp_path / "mug.png", [(180, 60, 50), (40, 40, 40)])
    down = _invoke("ask", image, "--checkpoint", run, "--question", "q", "--out", tmp_path / "out",
                   "--backend", "http", "--url", "http://127.0.0.1:9", "--model", "m")
    assert down.exit_code == 2 and "refuses connections" in down.stderr and "Traceback" not in down.output
    sam2 = _invoke("describe", image, "--checkpoint", run, "--out", tmp_path / "out", "--segment-backend", "sam2")
    assert sam2.exit_code == 2 and "sam2" in sam2.stderr and len(sam2.stderr.strip().splitlines()) <= 2


def test_a_failed_model_call_fails_that_image_only(run, tmp_path):
    a = _image(tmp_path / "mug.png", [(180, 60, 50), (40, 40, 40)])
    b = _image(tmp_path / "box.png", [(60, 160, 60), (200, 200, 40)], seed=1)
    broken_first = lambda i: "500" if i == 0 else None  # the first image's call fails for good
    with FakeVLMServer(answer_fn=lambda body: "a box: two plastic parts", faults=broken_first) as server:
        result = _invoke("describe", a, b, "--checkpoint", run, "--out", tmp_path / "out", "--preprocess", "pad", "-q",
                         "--backend", "http", "--url", server.url, "--model", "m", "--max-retries", "0")
    assert result.exit_code == 1
    assert re.search(r"mug\.png: error \(http_5xx\): server error \(HTTP 500: injected: engine dead\)", result.stderr)
    assert not (tmp_path / "out" / "mug" / "caption.txt").exists()
    assert (tmp_path / "out" / "box" / "caption.txt").read_text().strip() == "a box: two plastic parts"
