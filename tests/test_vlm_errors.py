"""Model calls the setup fails (key refused, no such model) and secrets that never show:
HTTP 401/403/407/404 stop the stage with one line and leave the objects to do; a refused
request (400, 413, 422) stays that item's failure; the API key and a URL's user:password
are masked in every message and file, and still sent (docs/query.md)."""
import base64
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import factories as f
from physlabel.status import workspace_status
from physlabel.vlm.fake_server import FakeVLMServer
from physlabel.workspace import Workspace

KEY = "sk-SECRET-12345"
PHYSLABEL = Path(sys.executable).with_name("physlabel")


def _ws(tmp_path, n=3, views=2) -> Workspace:
    ws = f.ingested(tmp_path, n, views)
    for o in ws.object_ids():
        f.segment_record(ws, o)
    return ws


def _http(stage, ws, url, *extra):
    # --concurrency 1: one object at a time, so "stopped after the first object" is exact
    return (stage, ws.root, "--backend", "http", "--url", url, "--model", "m", "--max-retries", "0",
            "--concurrency", "1", "-q", *extra)


def _files_holding(root: Path, secret: str) -> list[str]:
    return [str(p.relative_to(root)) for p in root.rglob("*")
            if p.is_file() and secret.encode() in p.read_bytes()]  # the call cache included


# --- the setup's failures stop the stage, the objects stay to do -------------------------

@pytest.mark.parametrize("status", ["401", "403", "407"])
def test_a_refused_key_stops_query_with_one_line_and_the_objects_stay_to_do(tmp_path, cli_run, monkeypatch, status):
    monkeypatch.setenv("PHYSLABEL_API_KEY", KEY)
    ws = _ws(tmp_path)
    with FakeVLMServer(faults=lambda i: status) as server:
        result = cli_run(*_http("query", ws, server.url), ok=False)
        asked = len(server.requests)
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert f"refused the request (HTTP {status}" in result.output and "$PHYSLABEL_API_KEY" in result.output
    assert asked == 1  # the first call; every call queued after it failed at once, unasked
    st = workspace_status(ws)["stages"]["query"]
    assert st["done"] == 0 and st["failed"] == 0  # not recorded as bad input
    with FakeVLMServer() as server:  # the key is fixed: the next run does them all
        cli_run(*_http("query", ws, server.url))
    assert workspace_status(ws)["stages"]["query"]["done"] == 3


def test_with_several_calls_in_flight_a_refused_key_is_asked_at_most_once_per_slot(tmp_path, cli_run):
    ws = _ws(tmp_path, n=4)
    with FakeVLMServer(faults=lambda i: "401") as server:
        result = cli_run(*_http("query", ws, server.url, "--concurrency", "2"), ok=False)  # the last one counts
        asked = len(server.requests)
    assert result.exit_code == 2 and 1 <= asked <= 2  # of 16 parts (4 an object): those in flight at the first 401


def test_a_missing_model_or_endpoint_stops_the_stage_naming_the_options(tmp_path, cli_run):
    ws = _ws(tmp_path, n=2)
    with FakeVLMServer(faults=lambda i: "404") as server:
        result = cli_run(*_http("query", ws, server.url), ok=False)
    assert result.exit_code == 2
    assert "HTTP 404" in result.output and "/v1/chat/completions" in result.output and "--model" in result.output
    assert not any(ws.has_record("query", o) for o in ws.object_ids())
    assert workspace_status(ws)["stages"]["query"]["failed"] == 0


def test_a_refused_key_in_refine_leaves_no_record_that_looks_done(tmp_path, cli_run):
    ws = _ws(tmp_path)
    cli_run("query", ws.root, "--backend", "mock", "-q")
    with FakeVLMServer(faults=lambda i: "401") as server:
        result = cli_run(*_http("refine", ws, server.url), ok=False)
        asked = len(server.requests)
    assert result.exit_code == 2 and "refused the request (HTTP 401" in result.output
    assert asked == 1  # one composite call, then the stage stopped
    assert workspace_status(ws)["stages"]["refine"]["done"] == 0
    with FakeVLMServer() as server:  # a rerun does every object
        cli_run(*_http("refine", ws, server.url))
        assert len(server.requests) == 3
    assert workspace_status(ws)["stages"]["refine"]["done"] == 3


@pytest.mark.parametrize("status", ["400", "413", "422"])
def test_a_refused_request_stays_that_items_failure(tmp_path, cli_run, status):
    ws = _ws(tmp_path, n=2)
    with FakeVLMServer(faults=lambda i: status) as server:
        result = cli_run(*_http("query", ws, server.url), ok=False)
    assert result.exit_code == 0 and "2 failed" in result.output
    st = workspace_status(ws)["stages"]["query"]
    assert st["failure_kinds"] == {"item": 2} and f"http_4xx: request refused (HTTP {status}" in st["failures"]["obj00"]


# --- secrets are masked wherever they would show, and still sent ------------------------

def test_the_api_key_a_server_echoes_is_masked_in_output_failures_and_reports(tmp_path, cli_run, monkeypatch):
    monkeypatch.setenv("PHYSLABEL_API_KEY", KEY)
    ws = _ws(tmp_path, n=2)
    with FakeVLMServer(faults=lambda i: "400") as server:
        failed = cli_run(*_http("query", ws, server.url), ok=False)
        sent = server.headers[0]["Authorization"]
    with FakeVLMServer(faults=lambda i: "401") as server:
        stopped = cli_run(*_http("query", ws, server.url, "--force"), ok=False)
    assert sent == f"Bearer {KEY}"  # the real key went out
    for result in (failed, stopped):
        assert KEY not in result.output and "Authorization: Bearer ***" in result.output
    assert (ws.root / "reports" / "query.json").is_file() and list((ws.root / "failures" / "query").glob("*.json"))
    assert _files_holding(ws.root, KEY) == []


def test_a_urls_password_is_masked_in_errors_and_the_lock_file_and_sent_as_basic_auth(tmp_path):
    ws = _ws(tmp_path, n=1)
    env = {k: v for k, v in os.environ.items() if k != "PHYSLABEL_API_KEY"}
    with FakeVLMServer(faults=lambda i: "401") as server:
        url = server.url.replace("http://", "http://bob:pw-SECRET@")
        result = subprocess.run([str(PHYSLABEL), *map(str, _http("query", ws, url))], env=env,
                                capture_output=True, text=True, timeout=120)
        sent = server.headers[0]["Authorization"]
    output = result.stdout + result.stderr
    assert result.returncode == 2 and "pw-SECRET" not in output
    assert server.url.replace("http://", "http://***@") in output
    assert sent == "Basic " + base64.b64encode(b"bob:pw-SECRET").decode()
    lock = json.loads((ws.root / ".lock").read_text())  # who held the workspace, as a second writer is told
    assert "--url http://***@127.0.0.1:" in lock["command"] and "pw-SECRET" not in lock["command"]


def test_a_finished_run_stores_no_url_credentials(tmp_path, cli_run):
    ws = _ws(tmp_path, n=1)
    with FakeVLMServer() as server:
        url = server.url.replace("http://", "http://bob:pw-SECRET@")
        cli_run(*_http("query", ws, url))
        cli_run(*_http("refine", ws, url))
        cli_run("run", ws.root, "--backend", "http", "--url", url, "--model", "m", "-q")  # writes pipeline.json
    assert workspace_status(ws)["stages"]["refine"]["done"] == 1
    assert "http://***@127.0.0.1:" in (ws.root / "pipeline.json").read_text()
    assert _files_holding(ws.root, "pw-SECRET") == []


def test_redact_masks_url_credentials_and_secrets_and_leaves_the_rest():
    from physlabel.redact import redact, redact_url

    assert redact("at http://bob:pw@host:8000/v1 now") == "at http://***@host:8000/v1 now"
    assert redact("https://tok@h/x?a=b@c") == "https://***@h/x?a=b@c"  # an '@' past the host is no credential
    assert redact("http://u:p@ss@h:1") == "http://***@h:1"  # a raw '@' in the password
    assert redact('{"url":"http://u:p@h:1","to":"a@b"}') == '{"url":"http://***@h:1","to":"a@b"}'
    assert redact("Bearer sk-1 and sk-1x", ["sk-1", "sk-1x", None]) == "Bearer *** and ***"
    # a short key is masked where it stands alone, not inside the words of a message
    assert redact("key=EMPTY: EMPTYING the cache, 1 of 10", ["EMPTY", "1"]) == "key=***: EMPTYING the cache, *** of 10"
    assert redact("token abcdefgh1 in xabcdefgh1y", ["abcdefgh1"]) == "token *** in x***y"  # a long one anywhere
    assert redact("http://127.0.0.1:8000 me@example.org") == "http://127.0.0.1:8000 me@example.org"
    for password in ("pa;ss", "a,b", "it's", "x=y&z"):  # sub-delims RFC 3986 allows unescaped
        assert redact(f"at http://bob:{password}@host:8000/v1") == "at http://***@host:8000/v1"
        assert redact_url(f"http://bob:{password}@host:8000/v1") == "http://***@host:8000/v1"


def test_a_key_is_masked_before_a_long_message_is_cut():
    from physlabel.vlm.http import server_message

    body = json.dumps({"error": {"message": "x" * 195 + " " + KEY}}).encode()
    said = server_message(body, [KEY])
    assert "sk-S" not in said and said.endswith("***")
