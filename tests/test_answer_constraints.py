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
    for bad in ({"material": "unobtainium"}, {"shore_min": 101}, {"shore_scale": "B"}, {"confidence": 1.5}):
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


def test_gbnf_defines_every_rule_it_uses_and_only_compact_literals():
    grammar = gbnf(part_schema(VOCAB))
    rules = dict(line.split(" ::= ", 1) for line in grammar.strip().splitlines())
    assert "root" in rules
    for body in rules.values():
        for name in re.findall(r"(?<![\"\w-])(root[\w-]*)", re.sub(r'"(\\.|[^"\\])*"', "", body)):
            assert name in rules, name
    literals = [json.loads(m.group(0)) for m in re.finditer(r'"(\\.|[^"\\])*"', grammar)]
    assert not any(c in lit for lit in literals for c in " \n\t\r")  # no free whitespace anywhere
    assert rules["root-material"] == " | ".join(json.dumps(json.dumps(m)) for m in VOCAB)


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
