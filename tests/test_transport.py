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
