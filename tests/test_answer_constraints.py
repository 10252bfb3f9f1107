"""Answers that cannot run away (compact regex / GBNF per dialect, max_tokens from the
schema) and errors named for what they are (docs/query.md)."""
import json
import os
import random
import re

import pytest

import factories as f
from physlabel.ingest import ingest
from physlabel.query.stage import QueryStage
from physlabel.refine.composite import refine_schema
from physlabel.stages.runner import run_stage
from physlabel.vlm.base import VLMError, VLMRequest
from physlabel.vlm.constrain import compact_regex, gbnf, max_answer_chars, token_budget
from physlabel.vlm.fake_server import FakeVLMServer
from physlabel.vlm.http import HttpBackend
from physlabel.vlm.schema import part_schema, validate_part_answer
from physlabel.workspace import Workspace

VOCAB = ["wood", "steel", "rubber", "glass"]


def _compact(obj) -> str:
    return json.dumps(obj, separators=(",", ":"))


def _random_answer(rng):
    lo = rng.randint(0, 100)
    return {"material": rng.choice(VOCAB), "shore_scale": rng.choice("AD"), "shore_min": lo,
            "shore_max": rng.randint(lo, 100), "confidence": round(rng.random(), rng.randint(0, 3))}


def test_the_part_regex_takes_every_compact_answer_and_nothing_with_free_whitespace():
    pattern = re.compile(compact_regex(part_schema(VOCAB)))
    rng = random.Random(0)
    for _ in range(300):
        answer = _random_answer(rng)
        text = _compact(answer)
        assert pattern.fullmatch(text), text
        assert validate_part_answer(text, VOCAB, 0.0).answer is not None
        assert not pattern.fullmatch(json.dumps(answer))  # ", " and ": " are not allowed
        assert not pattern.fullmatch(text[:-1] + "\n}")
    for bad in ({"material": "unobtainium"}, {"shore_max": 101}, {"shore_scale": "B"}, {"confidence": 1.5}):
        assert not pattern.fullmatch(_compact({**_random_answer(rng), **bad}))


def test_the_corrections_regex_is_bounded_and_takes_what_the_parser_takes():
    schema = refine_schema(VOCAB, ["V0", "V1"], max_part=12, max_items=3)
    pattern = re.compile(compact_regex(schema))
    entry = lambda v, p, m: {"view": v, "part": p, "material": m}
    assert pattern.fullmatch(_compact({"corrections": []}))
    assert pattern.fullmatch(_compact({"corrections": [entry("V1", 12, "glass"), entry("V0", 1, "wood")]}))
    assert not pattern.fullmatch(_compact({"corrections": [entry("V2", 1, "wood")]}))  # no such view
    assert not pattern.fullmatch(_compact({"corrections": [entry("V0", 13, "wood")]}))  # no such part
    assert not pattern.fullmatch(_compact({"corrections": [entry("V0", 1, "wood")] * 4}))  # more than max_items
    longest = _compact({"corrections": [entry("V1", 12, "rubber")] * 3})
    assert max_answer_chars(schema) == len(longest)


def _gbnf_as_regex(grammar: str) -> re.Pattern:
    """Our grammars are regular (one rule of literals, digit classes, ( | ) ? *): read the
    GBNF back as a Python regex, to check what it admits on its own terms."""
    body = grammar.strip().split(" ::= ", 1)[1]
    tokens = re.findall(r'"(?:\\.|[^"\\])*"|\[[^\]]*\]|[()|?*]|\S+', body)
    out = []
    for tok in tokens:
        if tok.startswith('"'):
            out.append(re.escape(json.loads(tok)))
        elif tok.startswith("[") or tok in "()|?*":
            out.append(tok)
        else:
            raise AssertionError(f"unexpected GBNF token {tok!r}")
    return re.compile("".join(out))


def test_gbnf_admits_the_same_compact_answers_and_no_whitespace():
    grammar = gbnf(part_schema(VOCAB))
    assert grammar.count("::=") == 1 and grammar.startswith("root ::= ")
    pattern = _gbnf_as_regex(grammar)
    rng = random.Random(1)
    for _ in range(200):
        answer = _random_answer(rng)
        assert pattern.fullmatch(_compact(answer)), answer
        assert not pattern.fullmatch(json.dumps(answer))
    assert not pattern.fullmatch(_compact({**_random_answer(rng), "shore_min": 70, "shore_max": 60}))
    corrections = _gbnf_as_regex(gbnf(refine_schema(VOCAB, ["V0"], max_part=3, max_items=2)))
    assert corrections.fullmatch('{"corrections":[{"view":"V0","part":3,"material":"wood"}]}')
    assert not corrections.fullmatch('{"corrections":[{"view":"V0","part":4,"material":"wood"}]}')


@pytest.mark.parametrize("lo,hi", [(0, 0), (0, 9), (0, 100), (1, 12), (7, 7), (13, 87), (19, 200), (67, 100),
                                   (99, 1000), (250, 999)])
def test_integer_patterns_match_exactly_the_range(lo, hi):
    from physlabel.vlm.constrain import _regex_digits, integer_patterns

    pattern = re.compile("|".join(_regex_digits(p) for p in integer_patterns(lo, hi)))
    admitted = {v for v in range(0, 1100) if pattern.fullmatch(str(v))}
    assert admitted == set(range(lo, hi + 1))
    assert not pattern.fullmatch("0" + str(lo))  # no leading zeros


def test_the_regex_keeps_shore_min_at_or_below_shore_max():
    pattern = re.compile(compact_regex(part_schema(VOCAB)))
    base = {"material": "wood", "shore_scale": "D", "confidence": 0.5}
    for lo, hi in [(0, 0), (0, 100), (56, 67), (100, 100), (9, 10)]:
        assert pattern.fullmatch(_compact({"material": "wood", "shore_scale": "D", "shore_min": lo, "shore_max": hi,
                                           "confidence": 0.5}))
    for lo, hi in [(67, 56), (100, 99), (1, 0), (10, 9)]:
        assert not pattern.fullmatch(_compact({**base, "shore_min": lo, "shore_max": hi}))


def test_max_tokens_comes_from_the_longest_answer():
    schema = part_schema(VOCAB)
    longest = _compact({"material": "rubber", "shore_scale": "A", "shore_min": 100, "shore_max": 100,
                        "confidence": 0.125})
    assert max_answer_chars(schema) == len(longest) and token_budget(schema) > len(longest)


def _payload(dialect: str, version: str | None = None):
    with FakeVLMServer(version=version) as server:
        backend = HttpBackend(url=server.url, model="m", dialect=dialect, max_retries=0)
        request = VLMRequest(images=[b"img"], prompt="p", schema=part_schema(VOCAB), task="query")
        backend.complete(request)
        return server.requests[0]


def test_each_dialect_sends_its_strongest_constraint():
    schema = part_schema(VOCAB)
    vllm = _payload("vllm", version="0.32.0")
    assert vllm["structured_outputs"] == {"regex": compact_regex(schema)} and "response_format" not in vllm
    assert vllm["max_tokens"] == token_budget(schema)
    old = _payload("vllm", version="0.9.2")
    assert old["guided_regex"] == compact_regex(schema) and "structured_outputs" not in old
    for dialect in ("llamacpp", "llama-cpp-python"):
        body = _payload(dialect)
        assert body["grammar"] == gbnf(schema) and "response_format" not in body
    openai = _payload("openai")
    assert openai["response_format"]["json_schema"]["strict"] is True
    assert _payload("ollama")["format"] == schema


def _ws(tmp_path):
    f.folder_object(tmp_path / "src", "obj00", views=1)
    ingest(tmp_path / "src", tmp_path / "ws", progress=False)
    ws = Workspace.open(tmp_path / "ws")
    f.segment_record(ws, "obj00")
    return ws


def test_an_answer_cut_off_by_the_token_budget_is_named_truncated(tmp_path):
    ws = _ws(tmp_path)
    with FakeVLMServer(faults=lambda i: "length") as server:
        stage = QueryStage(backend="http", backend_options={"url": server.url, "model": "m"}, answer_retries=0)
        run_stage(ws, stage, progress=False)
    answers = ws.read_record("query", "obj00")["answers"]
    assert {a["error_kind"] for a in answers} == {"truncated"}
    assert all("token budget" in a["error"] for a in answers)
    assert ws.read_report("query")["failures_by_kind"] == {"truncated": len(answers)}


def test_http_errors_carry_the_servers_own_message():
    with FakeVLMServer(faults=lambda i: "500") as server:
        backend = HttpBackend(url=server.url, model="m", max_retries=0)
        with pytest.raises(VLMError) as err:
            backend.complete(VLMRequest(images=[b"x"], prompt="p", schema=part_schema(VOCAB), task="query"))
    assert err.value.kind == "http_5xx" and "HTTP 500: injected: engine dead" in str(err.value)


REAL_SERVER = os.environ.get("PHYSLABEL_TEST_VLLM_URL")


@pytest.mark.skipif(not REAL_SERVER, reason="no real vLLM server named: set PHYSLABEL_TEST_VLLM_URL (and "
                                            "PHYSLABEL_TEST_VLLM_MODEL); benchmarks/bench_real_server.py starts one")
def test_a_real_vllm_server_gives_answers_that_parse(tmp_path):
    ws = _ws(tmp_path)
    model = os.environ.get("PHYSLABEL_TEST_VLLM_MODEL", "tiny-qwen")
    stage = QueryStage(backend="http", backend_options={"url": REAL_SERVER, "model": model, "dialect": "vllm",
                                                         "read_timeout": 600}, answer_retries=0)
    run_stage(ws, stage, progress=False)
    answers = ws.read_record("query", "obj00")["answers"]
    assert answers and all(a["status"] != "invalid" for a in answers), answers


@pytest.mark.parametrize("dialect", ["vllm", "llamacpp", "openai", "ollama"])
def test_the_fake_server_answers_a_composite_in_every_dialect(dialect):
    """The benchmarks' server must see a refine call for what it is, whichever field
    carries the constraint (a schema, vLLM's regex, llama.cpp's grammar)."""
    schema = refine_schema(VOCAB, ["A", "B"], max_part=5, max_items=8)
    with FakeVLMServer(models=("m",)) as server:
        backend = HttpBackend(url=server.url, model="m", dialect=dialect, max_retries=0)
        text = backend.complete(VLMRequest(images=[b"x"], prompt="p", schema=schema, task="refine")).text
        part = backend.complete(VLMRequest(images=[b"x"], prompt="p", schema=part_schema(VOCAB), task="query")).text
    assert json.loads(text) == {"corrections": []}
    assert "material" in json.loads(part)
