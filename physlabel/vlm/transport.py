"""Keep-alive HTTP/1.1 connections for the model client: one per thread and server.

A request is one write of its head and body on a socket of our own, and the answer is
read with a small parser of the status line, the headers (Content-Length, chunked
transfer coding, Connection) and the body. The standard library's http.client cost
about half of urllib3's client CPU (0.58 against 1.0 ms for an 80 kB body at 16 in flight
on this project's 2-core machine, benchmarks/bench_query.py's setting); under a profiler
a quarter of what remained was its e-mail header parser, which the process that keeps
hundreds of requests in flight ran for every answer. A connection the server closed while
idle is noticed before reuse, or on the first byte of the answer, and the request goes
once more on a fresh one; every other failure reaches the caller as one of the three
errors below, which the backend retries with backoff.
"""
from __future__ import annotations

import select
import socket
import ssl
import threading
from dataclasses import dataclass
from typing import Mapping
from urllib.parse import urlsplit

MAX_LINE = 65536  # bytes of a status or header line
MAX_HEADERS = 100


class TransportError(Exception):
    """The exchange broke off (reset, closed mid-answer, not HTTP)."""


class ConnectionRefused(TransportError):
    """No connection could be made: nothing listens there, or the host is unreachable."""


class TransportTimeout(TransportError):
    """No connection, or no answer, within the timeout."""


class Headers(dict):
    """An answer's headers: names lower-cased, looked up in any case."""

    def get(self, name: str, default=None):
        return super().get(name.lower(), default)

    def __getitem__(self, name: str) -> str:
        return super().__getitem__(name.lower())

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and super().__contains__(name.lower())


@dataclass(frozen=True)
class Response:
    status: int
    headers: Mapping[str, str]
    data: bytes


class _ClosedBeforeAnswer(Exception):
    """The server closed the connection before a status line (an idle keep-alive timeout)."""


class _Connection:
    """One socket and its buffered reader."""

    def __init__(self, sock: socket.socket, host_header: str):
        self.sock, self.host_header = sock, host_header
        self.rfile = sock.makefile("rb")

    def close(self) -> None:
        for closeable in (self.rfile, self.sock):
            try:
                closeable.close()
            except OSError:
                pass

    def exchange(self, method: str, target: str, body: bytes | None, headers: dict[str, str]) -> tuple[Response, bool]:
        """(the answer, whether the connection may carry another request)."""
        lines = [f"{method} {target} HTTP/1.1", f"Host: {self.host_header}", "Accept-Encoding: identity"]
        for name, value in headers.items():
            if any(c in f"{name}{value}" for c in "\r\n\0"):
                raise ValueError(f"header {name!r} holds a line break")
            lines.append(f"{name}: {value}")
        if body is not None or method in ("POST", "PUT"):
            lines.append(f"Content-Length: {len(body or b'')}")
        self.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + (body or b""))
        while True:
            line = self.rfile.readline(MAX_LINE + 1)
            if not line:
                raise _ClosedBeforeAnswer
            version, status = _status(line)
            headers_in = read_headers(self.rfile)
            if not 100 <= status < 200:  # interim answers (100 Continue, 103) come before the real one
                break
        keep = keeps_alive(version, headers_in)
        if method == "HEAD" or status in (204, 304):
            data = b""
        elif "chunked" in headers_in.get("transfer-encoding", "").lower():
            data = self._chunked()
        elif "content-length" in headers_in:
            try:
                length = int(headers_in["content-length"])
            except ValueError:
                raise TransportError("bad Content-Length") from None
            data = self.rfile.read(length)
            if len(data) < length:
                raise TransportError(f"answer cut off after {len(data)} of {length} bytes")
        else:  # the body runs to the end of the connection
            data, keep = self.rfile.read(), False
        return Response(status=status, headers=headers_in, data=data), keep

    def _chunked(self) -> bytes:
        pieces = []
        while True:
            line = self.rfile.readline(MAX_LINE + 1)
            try:
                size = int(line.split(b";", 1)[0].strip(), 16)
            except ValueError:
                raise TransportError("malformed chunk size") from None
            if size == 0:
                read_headers(self.rfile)  # trailers, up to the blank line
                return b"".join(pieces)
            piece = self.rfile.read(size + 2)  # the chunk and its CRLF
            if len(piece) < size + 2:
                raise TransportError("answer cut off inside a chunk")
            pieces.append(piece[:size])


def read_headers(rfile) -> Headers:
    """Header lines up to the blank one, from a binary file: an answer's here, a request's
    in the mock server (physlabel/vlm/fake_server.py)."""
    headers = Headers()
    for _ in range(MAX_HEADERS):
        line = rfile.readline(MAX_LINE + 1)
        if len(line) > MAX_LINE:
            raise TransportError("header line too long")
        if line in (b"\r\n", b"\n", b""):
            return headers
        name, sep, value = line.partition(b":")
        if not sep:
            raise TransportError("malformed header line")
        key = name.strip().decode("latin-1").lower()
        text = value.strip().decode("latin-1")
        headers[key] = f"{headers[key]}, {text}" if key in headers else text
    raise TransportError(f"more than {MAX_HEADERS} headers")


def keeps_alive(version: str, headers: Headers) -> bool:
    """Whether a connection carries another message after this one (either side's view):
    HTTP/1.1 unless it says close, HTTP/1.0 only when it says keep-alive."""
    connection = headers.get("connection", "").lower()
    return connection != "close" if version == "HTTP/1.1" else connection == "keep-alive"


def _status(line: bytes) -> tuple[str, int]:
    """(HTTP version, status code) of a status line."""
    if len(line) > MAX_LINE:
        raise TransportError("status line too long")
    parts = line.decode("latin-1").split(None, 2)
    if len(parts) < 2 or not parts[0].startswith("HTTP/") or not parts[1].isdigit() or len(parts[1]) != 3:
        raise TransportError("not an HTTP answer")
    return parts[0], int(parts[1])


class Transport:
    def __init__(self, *, connect_timeout: float, read_timeout: float):
        self.connect_timeout, self.read_timeout = connect_timeout, read_timeout
        self._local = threading.local()  # (scheme, netloc) -> this thread's connection
        self._tls: ssl.SSLContext | None = None

    def request(self, method: str, url: str, *, body: bytes | None = None, headers: dict[str, str],
                read_timeout: float | None = None) -> Response:
        parts = urlsplit(url)
        target = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        key = (parts.scheme, parts.netloc)
        conns = self._local.__dict__.setdefault("conns", {})
        conn = conns.pop(key, None)
        if conn is not None and _closed_by_peer(conn.sock):
            conn.close()
            conn = None
        reused = conn is not None
        while True:
            if conn is None:
                conn = self._connect(parts.scheme, parts.hostname or "", parts.port)
            try:
                conn.sock.settimeout(self.read_timeout if read_timeout is None else read_timeout)
                resp, keep = conn.exchange(method, target, body, headers)
            except (_ClosedBeforeAnswer, BrokenPipeError, ConnectionResetError) as exc:
                conn.close()
                if reused:  # closed while idle, just as we sent: once more, on a new connection
                    conn, reused = None, False
                    continue
                name = "closed before answering" if isinstance(exc, _ClosedBeforeAnswer) else type(exc).__name__
                raise TransportError(name) from None
            except socket.timeout:
                conn.close()
                raise TransportTimeout("no answer in time") from None
            except (TransportError, ValueError):  # ValueError: a header we were given breaks a line
                conn.close()
                raise
            except (OSError, UnicodeError) as exc:
                conn.close()
                raise TransportError(type(exc).__name__) from None
            if keep:
                conns[key] = conn
            else:
                conn.close()
            return resp

    def _connect(self, scheme: str, host: str, port: int | None) -> _Connection:
        # Host: the name and the port as given, never any user:password@ of the URL
        host_header = (f"[{host}]" if ":" in host else host) + (f":{port}" if port else "")
        port = port or (443 if scheme == "https" else 80)
        try:
            sock = socket.create_connection((host, port), timeout=self.connect_timeout)
        except socket.timeout:
            raise TransportTimeout(f"no connection to {host} within {self.connect_timeout:g} s") from None
        except OSError as exc:  # refused, unreachable, unknown host
            raise ConnectionRefused(f"{type(exc).__name__}: {exc.strerror or exc}") from None
        # head and body go in one write, but a server's reply may not: no Nagle delays
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if scheme == "https":
            if self._tls is None:
                self._tls = ssl.create_default_context()
            try:
                sock = self._tls.wrap_socket(sock, server_hostname=host)
            except ssl.SSLError as exc:
                sock.close()
                raise TransportError(f"TLS: {exc.reason or exc}") from None
            except socket.timeout:
                sock.close()
                raise TransportTimeout(f"no TLS handshake with {host} within {self.connect_timeout:g} s") from None
            except OSError as exc:
                sock.close()
                raise TransportError(f"TLS: {type(exc).__name__}") from None
        return _Connection(sock, host_header)

    def __getstate__(self):  # sockets stay in the process that opened them
        return {"connect_timeout": self.connect_timeout, "read_timeout": self.read_timeout}

    def __setstate__(self, state):
        self.__init__(**state)


def _closed_by_peer(sock: socket.socket) -> bool:
    """An idle keep-alive socket that is readable has been closed by the server (or holds
    bytes nobody asked for): either way it must not carry the next request."""
    try:
        return bool(select.select([sock], [], [], 0)[0])
    except (OSError, ValueError):
        return True
