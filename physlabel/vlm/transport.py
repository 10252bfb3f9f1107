"""Keep-alive HTTP/1.1 connections for the model client: one per thread and server.

The standard library's http.client, with no pool manager above it: each request costs
about half of urllib3's client CPU (0.58 against 1.0 ms for an 80 kB body at 16 in flight
on this project's 2-core machine, benchmarks/bench_query.py's setting), and the process
that keeps hundreds of requests in flight spends most of its time here. A connection the
server closed while idle is noticed before reuse, or on the first byte of the answer,
and the request goes once more on a fresh one; every other failure reaches the caller as
one of the three errors below, which the backend retries with backoff.
"""
from __future__ import annotations

import http.client
import select
import socket
import ssl
import threading
from dataclasses import dataclass
from email.message import Message
from urllib.parse import urlsplit


class TransportError(Exception):
    """The exchange broke off (reset, closed mid-answer, not HTTP)."""


class ConnectionRefused(TransportError):
    """No connection could be made: nothing listens there, or the host is unreachable."""


class TransportTimeout(TransportError):
    """No connection, or no answer, within the timeout."""


@dataclass(frozen=True)
class Response:
    status: int
    headers: Message
    data: bytes


class Transport:
    def __init__(self, *, connect_timeout: float, read_timeout: float):
        self.connect_timeout, self.read_timeout = connect_timeout, read_timeout
        self._local = threading.local()  # (scheme, netloc) -> this thread's connection
        self._tls: ssl.SSLContext | None = None

    def request(self, method: str, url: str, *, body: bytes | None = None, headers: dict[str, str],
                read_timeout: float | None = None) -> Response:
        parts = urlsplit(url)
        target = parts.path + (f"?{parts.query}" if parts.query else "")
        key = (parts.scheme, parts.netloc)
        conns = self._local.__dict__.setdefault("conns", {})
        conn = conns.pop(key, None)
        if conn is not None and _closed_by_peer(conn):
            conn.close()
            conn = None
        reused = conn is not None
        while True:
            if conn is None:
                conn = self._connect(parts.scheme, parts.hostname or "", parts.port)
            try:
                conn.sock.settimeout(self.read_timeout if read_timeout is None else read_timeout)
                conn.request(method, target or "/", body=body, headers=headers)
                resp = conn.getresponse()
                data = resp.read()
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError) as exc:
                conn.close()
                if reused:  # closed while idle, just as we sent: once more, on a new connection
                    conn, reused = None, False
                    continue
                raise TransportError(type(exc).__name__) from None
            except socket.timeout:
                conn.close()
                raise TransportTimeout("no answer in time") from None
            except (http.client.HTTPException, OSError) as exc:
                conn.close()
                raise TransportError(type(exc).__name__) from None
            if resp.will_close:
                conn.close()
            else:
                conns[key] = conn
            return Response(status=resp.status, headers=resp.headers, data=data)

    def _connect(self, scheme: str, host: str, port: int | None) -> http.client.HTTPConnection:
        if scheme == "https":
            if self._tls is None:
                self._tls = ssl.create_default_context()
            conn: http.client.HTTPConnection = http.client.HTTPSConnection(
                host, port, timeout=self.connect_timeout, context=self._tls)
        else:
            conn = http.client.HTTPConnection(host, port, timeout=self.connect_timeout)
        try:
            conn.connect()
        except socket.timeout:
            conn.close()
            raise TransportTimeout(f"no connection to {host} within {self.connect_timeout:g} s") from None
        except ssl.SSLError as exc:
            conn.close()
            raise TransportError(f"TLS: {exc.reason or exc}") from None
        except OSError as exc:  # refused, unreachable, unknown host
            conn.close()
            raise ConnectionRefused(f"{type(exc).__name__}: {exc.strerror or exc}") from None
        # headers and body go in one write, but a server's reply may not: no Nagle delays
        conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return conn

    def __getstate__(self):  # sockets stay in the process that opened them
        return {"connect_timeout": self.connect_timeout, "read_timeout": self.read_timeout}

    def __setstate__(self, state):
        self.__init__(**state)


def _closed_by_peer(conn: http.client.HTTPConnection) -> bool:
    """An idle keep-alive socket that is readable has been closed by the server (or holds
    bytes nobody asked for): either way it must not carry the next request."""
    sock = conn.sock
    if sock is None:
        return True
    try:
        return bool(select.select([sock], [], [], 0)[0])
    except (OSError, ValueError):
        return True
