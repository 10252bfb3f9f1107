"""The client's keep-alive connections (vlm/transport.py) against raw loopback sockets:
a connection the server closed is replaced without the caller seeing it, and the other
failures come back as the three transport errors."""
from __future__ import annotations

import socket
import threading

import pytest

from physlabel.vlm.transport import ConnectionRefused, Transport, TransportError, TransportTimeout

ANSWER = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: 2\r\n\r\n{}"


def _read_request(conn: socket.socket) -> bytes:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = conn.recv(65536)
        if not chunk:
            return data
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")), 0)
    while len(rest) < length:
        rest += conn.recv(65536)
    return head


def _serve(handle) -> tuple[str, list[int]]:
    """A loopback server calling handle(conn, index) per accepted connection."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    accepted: list[int] = []

    def loop():
        while True:
            conn, _ = listener.accept()
            accepted.append(len(accepted))
            threading.Thread(target=handle, args=(conn, len(accepted) - 1), daemon=True).start()

    threading.Thread(target=loop, daemon=True).start()
    return f"http://127.0.0.1:{listener.getsockname()[1]}/v1/chat/completions", accepted


def test_a_connection_closed_while_idle_is_replaced():
    def one_answer_then_close(conn, _):
        _read_request(conn)
        conn.sendall(ANSWER)  # keep-alive promised, then closed while the client is idle
        conn.close()

    url, accepted = _serve(one_answer_then_close)
    transport = Transport(connect_timeout=2, read_timeout=5)
    for _ in range(3):
        resp = transport.request("POST", url, body=b"{}", headers={"Content-Type": "application/json"})
        assert resp.status == 200 and resp.data == b"{}"
    assert len(accepted) == 3  # a new connection each time, none of them an error


def test_keep_alive_reuses_one_connection():
    def answer_forever(conn, _):
        while _read_request(conn):
            conn.sendall(ANSWER)

    url, accepted = _serve(answer_forever)
    transport = Transport(connect_timeout=2, read_timeout=5)
    for _ in range(5):
        assert transport.request("POST", url, body=b"{}", headers={}).status == 200
    assert len(accepted) == 1


def test_a_cut_off_answer_a_silent_server_and_no_server_are_errors():
    def half_answer(conn, _):
        _read_request(conn)
        conn.sendall(ANSWER.replace(b"Content-Length: 2", b"Content-Length: 20"))
        conn.close()

    url, _ = _serve(half_answer)
    transport = Transport(connect_timeout=2, read_timeout=5)
    with pytest.raises(TransportError) as err:
        transport.request("POST", url, body=b"{}", headers={})
    assert type(err.value) is TransportError  # neither refused nor a timeout

    silent, _ = _serve(lambda conn, _: (_read_request(conn), threading.Event().wait(5)))
    with pytest.raises(TransportTimeout):
        Transport(connect_timeout=2, read_timeout=0.2).request("POST", silent, body=b"{}", headers={})

    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()  # nothing listens there now
    with pytest.raises(ConnectionRefused):
        transport.request("GET", f"http://127.0.0.1:{port}/v1/models", headers={})


# Answers as real servers frame them (uvicorn, Go's net/http, llama.cpp's httplib send
# Content-Length; streaming and some proxies send chunks; HTTP/1.0 proxies close instead).
FRAMINGS = {
    "chunked, with a chunk extension and a trailer":
        (b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\nretry-after: 3\r\n\r\n"
         b"4;x=y\r\n{\"a\"\r\n5\r\n: 12}\r\n0\r\nX-Trailer: t\r\n\r\n", True),
    "an interim 100 Continue first":
        (b"HTTP/1.1 100 Continue\r\n\r\nHTTP/1.1 200 OK\r\nContent-Length: 9\r\nRetry-After: 3\r\n\r\n{\"a\": 12}", True),
    "Connection: close":
        (b"HTTP/1.1 200 OK\r\nContent-Length: 9\r\nConnection: close\r\nRetry-After: 3\r\n\r\n{\"a\": 12}", False),
    "HTTP/1.0, no length: the body runs to the close":
        (b"HTTP/1.0 200 OK\r\nRetry-After: 3\r\n\r\n{\"a\": 12}", False),
}


@pytest.mark.parametrize("framing", FRAMINGS)
def test_answers_framed_every_way_servers_frame_them(framing):
    answer, keeps = FRAMINGS[framing]
    requests: list[bytes] = []

    def serve(conn, _):
        while head := _read_request(conn):
            requests.append(head)
            conn.sendall(answer)
            if not keeps:
                conn.close()
                return

    url, accepted = _serve(serve)
    transport = Transport(connect_timeout=2, read_timeout=5)
    for _ in range(2):
        resp = transport.request("POST", url, body=b"{}", headers={"Authorization": "Bearer k"})
        assert (resp.status, resp.data, resp.headers.get("RETRY-AFTER")) == (200, b'{"a": 12}', "3")
    assert len(accepted) == (1 if keeps else 2)  # kept alive only when the answer allows it
    head = requests[0].split(b"\r\n")
    assert head[0] == b"POST /v1/chat/completions HTTP/1.1"
    assert b"Host: " + url.split("/")[2].encode() in head and b"Content-Length: 2" in head


def test_a_header_with_a_line_break_is_refused_before_sending():
    url, accepted = _serve(lambda conn, _: conn.close())
    with pytest.raises(ValueError, match="line break"):
        Transport(connect_timeout=2, read_timeout=1).request("GET", url, headers={"X-Key": "a\r\nX-Evil: 1"})
