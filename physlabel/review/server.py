"""`physlabel review WS`: the review pages served from the standard library's http.server.

One process, loopback by default, no dependency: the pages are rendered per request from
the workspace records (so a stage finishing elsewhere shows up on the next load), and the
two write endpoints take the workspace lock per write. Cross-site requests cannot write:
a write must be a JSON POST (a browser sends that cross-origin only after a preflight we
never answer), its Origin, when sent, must be this server, and on loopback the Host
header must name loopback (no DNS rebinding).
"""
from __future__ import annotations

import json
import logging
import re
import socket
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import unquote, urlsplit

from physlabel.errors import ItemError, UserError
from physlabel.review import media, pages
from physlabel.review.corrections import WorkspaceBusy, remove_corrections, write_corrections
from physlabel.review.data import object_parts
from physlabel.workspace import Workspace, check_id

log = logging.getLogger(__name__)
LOOPBACK = ("127.0.0.1", "localhost", "::1")
MAX_BODY = 64 * 1024
_VIEW = re.compile(r"^/media/([^/]+)/views/([^/]+?)(\.[A-Za-z]+)$")
_PANEL = re.compile(r"^/media/([^/]+)/panels/([^/]+)_p(\d+)\.(?:jpg|png)$")
_OBJECT = re.compile(r"^/objects/([^/]+)\.html$")


def _targets(ws: Workspace, object_id: str, view: str, part: int, track: bool) -> tuple[list, dict, str | None]:
    """The parts a correction goes to (the part, or every member of its track when asked),
    their labels before it, and the track id."""
    infos, _ = object_parts(ws, object_id)
    chosen = next((p for p in infos if p.view == view and p.part == part), None)
    if chosen is None:
        raise UserError(f"{object_id} has no part {part} in view {view}")
    members = [p for p in infos if track and chosen.track and p.track == chosen.track] or [chosen]
    before = {(p.view, p.part): {"material": (p.final or {}).get("material"), "source": (p.final or {}).get("source")}
              for p in members}
    return [(p.view, p.part) for p in members], before, chosen.track if len(members) > 1 else None


def apply_correction(ws: Workspace, body: dict[str, Any], reviewer: str | None = None) -> dict[str, Any]:
    """The /api/correct request: checks it, writes the correction(s), says what was done."""
    object_id, view, part = _where(ws, body)
    reviewer = _reviewer(body, reviewer)
    targets, before, track = _targets(ws, object_id, view, part, _track_wanted(body))
    written = write_corrections(ws, object_id, targets, material=body.get("material"),
                                shore_scale=body.get("shore_scale"), shore_min=body.get("shore_min"),
                                shore_max=body.get("shore_max"), reviewer=reviewer,
                                scope="track" if track else "part", track=track, before=before)
    c = written[0]
    where = f"{len(written)} parts of track {track}" if track else f"view {view} part {part}"
    return {"ok": True, "written": len(written),
            "message": f"saved: {object_id} {where} → {c.material}, Shore {c.shore_scale} {c.shore_min:g}–{c.shore_max:g}"}


def apply_removal(ws: Workspace, body: dict[str, Any]) -> dict[str, Any]:
    object_id, view, part = _where(ws, body)
    targets, _, track = _targets(ws, object_id, view, part, _track_wanted(body))
    n = remove_corrections(ws, object_id, targets)
    return {"ok": True, "removed": n,
            "message": f"{object_id}: {n} correction{'s' if n != 1 else ''} removed; the model's label applies again"
            if n else f"{object_id}: no correction to remove there"}


def _where(ws: Workspace, body: Any) -> tuple[str, str, int]:
    if not isinstance(body, dict):
        raise UserError("the request must be a JSON object")
    try:
        object_id, view = check_id("object id", body.get("object_id")), check_id("view", body.get("view"))
    except ItemError as exc:
        raise UserError(f"bad part reference ({exc})") from None
    part = _part_number(body.get("part"))
    if not ws.has_record("ingest", object_id):
        raise UserError(f"no object {object_id!r} in this workspace")
    return object_id, view, part


def _part_number(value: Any) -> int:
    """`part` as the page sends it, a JSON integer (or its decimal text). Not a float: int()
    would quietly truncate 1.7 to part 1 and fail on 1e400; not a bool, which is an int."""
    if isinstance(value, str) and re.fullmatch(r"\s*[+-]?\d{1,18}\s*", value):
        return int(value)
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    raise UserError(f"bad part reference (part must be an integer, not {_shown(value)})")


def _track_wanted(body: dict[str, Any]) -> bool:
    """`track`: true, false or absent; anything else ("no" is truthy) is refused."""
    track = body.get("track")
    if track is not None and not isinstance(track, bool):
        raise UserError(f"track must be true or false, not {_shown(track)}")
    return bool(track)


def _reviewer(body: dict[str, Any], default: str | None) -> str | None:
    """The reviewer the request names (a string), else the one the server was started with."""
    given = body.get("reviewer")
    if given is None:
        return default
    if not isinstance(given, str):
        raise UserError(f"reviewer must be a string, not {_shown(given)}")
    return given.strip() or default


def _shown(value: Any) -> str:
    """A request value for a one-line error, cut short (a body can be 64 KiB)."""
    text = json.dumps(value) if isinstance(value, (bool, int, float, str, type(None))) else type(value).__name__
    return text if len(text) <= 40 else text[:37] + "..."


class ReviewServer(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, ws: Workspace, host: str = "127.0.0.1", port: int = 8765, reviewer: str | None = None):
        self.ws, self.reviewer = ws, reviewer
        # the socket's family follows the address: --host ::1 needs an IPv6 socket
        self.address_family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        super().__init__((host, port), ReviewHandler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{'[' + host + ']' if ':' in host else host}:{port}/"


class ReviewHandler(BaseHTTPRequestHandler):
    server: ReviewServer
    protocol_version = "HTTP/1.1"

    def log_message(self, fmt: str, *args: Any) -> None:  # one debug line per request, not stderr
        log.debug("%s " + fmt, self.address_string(), *args)

    def _send(self, status: int, data: bytes, mime: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", mime)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(data)

    def _json(self, status: int, value: dict[str, Any]) -> None:
        self._send(status, json.dumps(value).encode(), "application/json")

    def _host_ok(self) -> bool:
        bound = self.server.server_address[0]
        if bound not in ("127.0.0.1", "::1"):
            return True  # the user chose to listen elsewhere (--host)
        try:  # "127.0.0.1:8765", "[::1]:8765", "localhost"
            host = urlsplit("//" + (self.headers.get("Host") or "")).hostname
        except ValueError:
            return False
        return host in LOOPBACK

    def do_GET(self) -> None:
        if not self._host_ok():
            return self._send(HTTPStatus.FORBIDDEN, b"forbidden host", "text/plain")
        path = unquote(urlsplit(self.path).path)
        ws = self.server.ws
        try:
            if path in ("/", "/index.html"):
                return self._send(200, pages.queue_page(ws, live=True).encode(), "text/html; charset=utf-8")
            if path == "/summary.html":
                return self._send(200, pages.summary_page(ws, live=True).encode(), "text/html; charset=utf-8")
            if m := _OBJECT.match(path):
                object_id = check_id("object id", m.group(1))
                if not ws.has_record("ingest", object_id):
                    raise ItemError(f"no object {object_id}")
                text = pages.object_page(ws, object_id, live=True, reviewer=self.server.reviewer)
                return self._send(200, text.encode(), "text/html; charset=utf-8")
            if m := _PANEL.match(path):
                data, mime = media.panel_image(ws, check_id("object id", m.group(1)), check_id("view", m.group(2)),
                                               int(m.group(3)))
                return self._send(200, data, mime)
            if m := _VIEW.match(path):
                data, mime = media.view_image(ws, check_id("object id", m.group(1)), check_id("view", m.group(2)))
                return self._send(200, data, mime)
        except (ItemError, OSError, KeyError) as exc:
            return self._send(HTTPStatus.NOT_FOUND, f"not found: {exc}".encode(), "text/plain; charset=utf-8")
        self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")

    do_HEAD = do_GET

    def do_POST(self) -> None:
        path = urlsplit(self.path).path
        handlers = {"/api/correct": lambda b: apply_correction(self.server.ws, b, self.server.reviewer),
                    "/api/remove": lambda b: apply_removal(self.server.ws, b)}
        if path not in handlers:
            return self._json(HTTPStatus.NOT_FOUND, {"error": "no such endpoint"})
        host = self.headers.get("Host") or ""
        origin = self.headers.get("Origin")
        if not self._host_ok() or (origin and origin != f"http://{host}"):
            return self._json(HTTPStatus.FORBIDDEN, {"error": "cross-site request refused"})
        if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
            return self._json(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, {"error": "send JSON (Content-Type: application/json)"})
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            length = -1
        if not 0 < length <= MAX_BODY:
            return self._json(HTTPStatus.BAD_REQUEST, {"error": f"request body must be 1 to {MAX_BODY} bytes"})
        try:
            body = json.loads(self.rfile.read(length))
            return self._json(200, handlers[path](body))
        except WorkspaceBusy as exc:
            return self._json(HTTPStatus.CONFLICT, {"error": str(exc)})
        except UserError as exc:
            return self._json(HTTPStatus.BAD_REQUEST, {"error": str(exc)})
        except ValueError as exc:  # not JSON
            return self._json(HTTPStatus.BAD_REQUEST, {"error": f"request body is not JSON ({exc})"})
        except Exception:  # a bug: logged, and the browser still gets an answer, not a closed connection
            log.exception("review server: %s failed", path)
            return self._json(HTTPStatus.INTERNAL_SERVER_ERROR, {"error": "internal error (see the server's log)"})


def make_server(ws: Workspace, host: str = "127.0.0.1", port: int = 8765, reviewer: str | None = None) -> ReviewServer:
    """A bound server (port 0 = any free port); call serve_forever()."""
    try:
        return ReviewServer(ws, host, port, reviewer)
    except OSError as exc:
        raise UserError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); choose another --host or --port") from None
