"""The loopback mock server's own HTTP handling (vlm/fake_server.py): it reads requests with
the client's header parser, so bad requests, connection reuse and the bodies its answer
function sees are checked here against raw sockets and the real client."""
from __future__ import annotations

import base64
import json
import socket

from physlabel.vlm.base import VLMRequest
from physlabel.vlm.fake_server import FakeVLMServer, without_image_data
from physlabel.vlm.http import HttpBackend


def _exchange(url: str, raw: bytes, *, keep_open: bool = False) -> tuple[bytes, socket.socket]:
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=5)
    sock.sendall(raw)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n")
                   if line.lower().startswith(b"content-length")), 0)
    while len(body) < length:
        body += sock.recv(65536)
    if not keep_open:
        sock.close()
    return data.split(b"\r\n", 1)[0] + b"\n" + body, sock


def test_a_bad_request_line_or_header_gets_400_and_the_server_goes_on():
    with FakeVLMServer() as server:
        status, _ = _exchange(server.url, b"NONSENSE\r\n\r\n")
        assert status.startswith(b"HTTP/1.1 400") or status.startswith(b"HTTP/1.0 400")
        status, _ = _exchange(server.url, b"GET /v1/models HTTP/1.1\r\nno colon here\r\n\r\n")
        assert b" 400 " in status.split(b"\n")[0]
        answer, _ = _exchange(server.url, b"GET /v1/models HTTP/1.1\r\nHost: x\r\n\r\n")
        assert answer.startswith(b"HTTP/1.1 200") and json.loads(answer.split(b"\n", 1)[1])["data"][0]["id"] == "m"


def test_keep_alive_on_http_1_1_and_closed_after_an_http_1_0_answer():
    with FakeVLMServer() as server:
        _, sock = _exchange(server.url, b"GET /v1/models HTTP/1.1\r\nHost: x\r\n\r\n", keep_open=True)
        sock.sendall(b"GET /v1/models HTTP/1.1\r\nHost: x\r\n\r\n")
        assert sock.recv(65536).startswith(b"HTTP/1.1 200")  # the same connection answers again
        sock.close()
        _, sock = _exchange(server.url, b"GET /v1/models HTTP/1.0\r\n\r\n", keep_open=True)
        sock.settimeout(5)
        assert sock.recv(65536) == b""  # closed by the server
        sock.close()
        _, sock = _exchange(server.url, b"GET /v1/models HTTP/1.1\r\nConnection: close\r\n\r\n", keep_open=True)
        sock.settimeout(5)
        assert sock.recv(65536) == b""
        sock.close()


def _ask(server: FakeVLMServer, image: bytes) -> str:
    backend = HttpBackend(url=server.url, model="m", max_retries=0)
    return backend.complete(VLMRequest(images=[image], prompt="which material?", schema=None, task="ask")).text


def test_with_read_images_off_answers_see_the_request_without_the_images_base64():
    seen = []
    image = bytes(range(256)) * 40

    def answer(body):
        seen.append(body)
        return "ok"

    with FakeVLMServer(answer_fn=answer) as server:
        assert _ask(server, image) == "ok"
    with FakeVLMServer(answer_fn=answer, read_images=False) as server:
        assert _ask(server, image) == "ok"
        assert server.headers[0]["content-type"] == "application/json"  # looked up in any case
    full, short = [[c for c in body["messages"][0]["content"] if c["type"] == "image_url"][0]["image_url"]["url"]
                   for body in seen]
    assert base64.b64decode(full.split(",", 1)[1]) == image
    assert short == "data:image/jpeg;base64,"
    texts = [[c["text"] for c in body["messages"][0]["content"] if c["type"] == "text"] for body in seen]
    assert texts[0] == texts[1] == ["which material?"]


def test_without_image_data_leaves_everything_but_the_base64():
    body = json.dumps({"a": "data:image/png;base64,QUJD", "b": ["data:image/jpeg;base64,REVG", "plain"],
                       "images": ["R0hJ"]}).encode()
    assert json.loads(without_image_data(body)) == {"a": "data:image/png;base64,", "b": ["data:image/jpeg;base64,", "plain"],
                                                    "images": ["R0hJ"]}  # Ollama's bare base64 is kept
    assert without_image_data(b'{"x": 1}') == b'{"x": 1}'
    text = json.dumps({"prompt": 'say "data:x;base64,QUJD" back', "url": "data:image/png;base64,QUJD"}).encode()
    assert json.loads(without_image_data(text)) == {"prompt": 'say "data:x;base64,QUJD" back', "url": "data:image/png;base64,"}
