"""A loopback OpenAI-compatible (and Ollama /api/chat) server for tests and benchmarks.

It is a mock: it answers with `answer_fn(request_json) -> str` (the message content) and
can inject faults per request: slow answers, HTTP 500, 429 with Retry-After, malformed
JSON content, a wrong material, a truncated body, a hang past the client's timeout, an
answer cut off by the token budget (`length`: half the content, finish_reason "length"),
or a refusal (HTTP 400, 401, 403, 404, 407, 413, 422) whose message echoes the request's
Authorization header, as some servers' messages do. It counts the most requests it held
at once, and can hold every answer until a number of them are in flight.
Binds to 127.0.0.1 only.
"""
from __future__ import annotations

import hashlib
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable

from physlabel.vlm.transport import Headers, TransportError, keeps_alive, read_headers

REFUSALS = ("400", "401", "403", "404", "407", "413", "422")  # answered at once with that status
FAULTS = ("slow", "500", "429", *REFUSALS, "malformed", "wrong_material", "truncated", "hang", "length")


def default_answer(body: dict[str, Any]) -> str:
    """A valid answer for the request's schema: no corrections for a composite, else a part."""
    schema = body.get("format") or (body.get("response_format") or {}).get("schema") or \
        ((body.get("response_format") or {}).get("json_schema") or {}).get("schema") or {}
    # vLLM's regex and llama.cpp's grammar name the answer's keys as literals
    pattern = (body.get("structured_outputs") or {}).get("regex") or body.get("guided_regex") or body.get("grammar") or ""
    if "corrections" in schema.get("properties", {}) or "corrections" in pattern:
        return json.dumps({"corrections": []})
    return json.dumps({"material": "plastic", "shore_scale": "D", "shore_min": 60, "shore_max": 70, "confidence": 0.9})


def without_image_data(raw: bytes) -> bytes:
    """A request body with the base64 of each data URL (a JSON string `"data:...;base64,..."`)
    left out, `data:image/jpeg;base64,` kept: found with bytes.find, which a JSON decoder's
    string scan is far slower than. A string with an escape in it is left whole."""
    out, pos, search = [], 0, 0
    while (opening := raw.find(b'"data:', search)) >= 0:
        closing = raw.find(b'"', opening + 1)
        if closing < 0:
            break
        mark = raw.find(b";base64,", opening, closing)
        escaped = raw[opening - 1:opening] == b"\\" or raw.find(b"\\", opening, closing) >= 0
        if mark >= 0 and not escaped:
            out.append(raw[pos:mark + 8])
            pos = closing
        search = closing + 1
    out.append(raw[pos:])
    return b"".join(out)


class _Server(ThreadingHTTPServer):
    # socketserver listens with a backlog of 5: 64 clients connecting at once overflow it and
    # the refused SYNs are retried a second later, a stall no real server shows (uvicorn,
    # under vLLM, listens with 2048)
    request_queue_size = 1024


class FakeVLMServer:
    def __init__(self, *, answer_fn: Callable[[dict[str, Any]], str] = default_answer, delay_s: float = 0.0,
                 faults: Callable[[int], str | None] | None = None, slow_s: float = 0.5, hang_s: float = 3.0,
                 retry_after: str = "1", log_path: str | None = None, models: tuple[str, ...] = ("m",),
                 version: str | None = None, keep_requests: bool = True, hold_until_in_flight: int | None = None,
                 read_images: bool = True):
        self.models = models  # what GET /v1/models and /api/tags list (the client's preflight)
        self.version = version  # what GET /version answers (vLLM's; None: 404 like other servers)
        self.answer_fn, self.delay_s, self.faults = answer_fn, delay_s, faults or (lambda i: None)
        self.slow_s, self.hang_s, self.retry_after = slow_s, hang_s, retry_after
        self.requests: list[dict[str, Any]] = []  # bodies and headers, for tests (not kept when keep_requests is off)
        self.keep_requests = keep_requests
        # off: data URLs reach answer_fn and the kept bodies without their base64 (most of a
        # body; JSON-decoding it was a third of this server's CPU), as the benchmarks run it
        self.read_images = read_images
        self.log_path = log_path
        self.headers: list[Headers] = []  # names looked up in any case
        self._count = 0
        self._lock = threading.Lock()
        # the server's view of a run: from the first request's arrival to the last answer sent
        self.first_arrival: float | None = None
        self.last_answer: float | None = None
        self.in_flight = self.most_in_flight = 0  # POSTs read and not yet answered
        # answers wait until this many requests were in flight at once (at most hang_s): a
        # test sees how many requests a client keeps in flight without racing a clock
        self.hold_until_in_flight = hold_until_in_flight
        self._changed = threading.Condition(self._lock)
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def parse_request(self):
                # the request line and headers read by the client's own parser: the standard
                # library's goes through the e-mail package, 40 % of this server's CPU at 64
                # requests in flight, on the cores a benchmark's client shares with it
                self.command, self.close_connection, self.request_version = None, True, "HTTP/1.1"
                self.requestline = self.raw_requestline.decode("latin-1").rstrip("\r\n")
                words = self.requestline.split()
                if len(words) != 3 or words[2] not in ("HTTP/1.0", "HTTP/1.1"):
                    self.send_error(400, "bad request line")
                    return False
                self.command, self.path, self.request_version = words
                try:
                    self.headers = read_headers(self.rfile)
                except TransportError as exc:
                    self.send_error(400, str(exc))
                    return False
                self.close_connection = not keeps_alive(self.request_version, self.headers)
                return True

            def setup(self):
                super().setup()
                # Headers and body go out in two writes: without TCP_NODELAY, Nagle's algorithm
                # and the client's delayed ACK add ~40 ms to every keep-alive response.
                self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

            def do_GET(self):  # the model list; not counted among the requests, no faults
                if self.path.startswith("/api/tags"):
                    body = {"models": [{"name": m, "model": m} for m in server.models]}
                elif self.path.startswith("/v1/models"):
                    body = {"object": "list", "data": [{"id": m, "object": "model"} for m in server.models]}
                elif self.path.startswith("/version") and server.version:
                    body = {"version": server.version}
                elif self.path.startswith("/_stats"):  # ours, for benchmarks: how busy it was kept
                    body = server.stats()
                else:
                    return self._send(404, b'{"error": "not found"}')
                self._send(200, json.dumps(body).encode())

            def do_POST(self):
                with server._lock:
                    server.in_flight += 1
                    server.most_in_flight = max(server.most_in_flight, server.in_flight)
                    server._changed.notify_all()
                try:
                    self._handle()
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (a timeout it was meant to hit)
                finally:
                    with server._lock:
                        server.in_flight -= 1

            def _handle(self):
                arrived = time.monotonic()  # the headers are in: the delay counts from here
                length = int(self.headers.get("Content-Length", 0))
                raw = self.rfile.read(length) or b"{}"
                body = json.loads(raw if server.read_images else without_image_data(raw))
                if server.log_path:
                    with open(server.log_path, "a") as log:
                        log.write(hashlib.sha1(raw).hexdigest() + "\n")
                with server._lock:
                    index = server._count
                    server._count += 1
                    if server.hold_until_in_flight:
                        server._changed.wait_for(lambda: server.most_in_flight >= server.hold_until_in_flight,
                                                 timeout=server.hang_s)
                    if server.first_arrival is None:
                        server.first_arrival = arrived
                    if server.keep_requests:
                        server.requests.append(body)
                        server.headers.append(self.headers)
                fault = server.faults(index)
                if server.delay_s:  # answering delay_s after the request came, however long it took to read
                    time.sleep(max(0.0, arrived + server.delay_s - time.monotonic()))
                if fault == "slow":
                    time.sleep(server.slow_s)
                if fault == "hang":
                    time.sleep(server.hang_s)
                if fault == "500":
                    return self._send(500, b'{"error": {"message": "injected: engine dead", "code": 500}}')
                if fault == "429":
                    return self._send(429, b'{"error": "slow down"}', {"Retry-After": server.retry_after})
                if fault in REFUSALS:  # echoes the credentials, as some servers' messages do
                    message = f"injected: refused (Authorization: {self.headers.get('Authorization', 'none')})"
                    return self._send(int(fault), json.dumps({"error": {"message": message, "code": int(fault)}}).encode())
                content = server.answer_fn(body)
                finish = "stop"
                if fault in ("malformed", "length"):
                    content = content[: len(content) // 2]
                    finish = "length" if fault == "length" else finish
                elif fault == "wrong_material":
                    content = json.dumps({**json.loads(content), "material": "unobtainium"})
                payload = self._payload(content, finish)
                if fault == "truncated":
                    self.wfile.write(self._head(200, len(payload)) + payload[: len(payload) // 2])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self._send(200, payload)
                with server._lock:
                    server.last_answer = time.monotonic()

            def _payload(self, content: str, finish: str = "stop") -> bytes:
                if self.path.startswith("/api/chat"):
                    return json.dumps({"message": {"role": "assistant", "content": content}, "done_reason": finish,
                                       "prompt_eval_count": 100, "eval_count": 20, "done": True}).encode()
                return json.dumps({"choices": [{"index": 0, "message": {"role": "assistant", "content": content},
                                                "finish_reason": finish}],
                                   "usage": {"prompt_tokens": 100, "completion_tokens": 20}}).encode()

            def _head(self, code: int, length: int, headers: dict[str, str] | None = None) -> bytes:
                lines = [f"{self.protocol_version} {code} {self.responses.get(code, ('',))[0]}",
                         "Content-Type: application/json", f"Content-Length: {length}",
                         *(f"{k}: {v}" for k, v in (headers or {}).items())]
                return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")

            def _send(self, code: int, payload: bytes, headers: dict[str, str] | None = None):
                # status line, headers and body in one write: one segment for the client to read
                self.wfile.write(self._head(code, len(payload), headers) + payload)

        self._httpd = _Server(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True)

    def stats(self) -> dict[str, Any]:
        """POSTs received, the most in flight at once, and seconds from the first one's
        arrival to the last 200 answer."""
        with self._lock:
            span = None if self.first_arrival is None or self.last_answer is None else self.last_answer - self.first_arrival
            return {"posts": self._count, "most_in_flight": self.most_in_flight, "span_s": span}

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self._httpd.server_address[1]}"

    def __enter__(self) -> "FakeVLMServer":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()


def main() -> None:
    """`python -m physlabel.vlm.fake_server --delay 0.1`: serve until killed (benchmarks run
    the server in its own process, as a real server would be); prints the URL."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--delay", type=float, default=0.0, help="seconds before every answer")
    ap.add_argument("--log", default=None, help="append a hash of every request body to this file")
    ap.add_argument("--model", action="append", default=None, help="a model name it serves (repeatable; default m)")
    args = ap.parse_args()
    # a long benchmark would hold every request body otherwise; its answers need no image
    server = FakeVLMServer(delay_s=args.delay, log_path=args.log, models=tuple(args.model or ["m"]), keep_requests=False,
                           read_images=False)
    print(server.url, flush=True)
    server._httpd.serve_forever()


if __name__ == "__main__":
    main()
