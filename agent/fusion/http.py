"""The fused map over HTTP (stdlib http.server, a thread per client), docs/http.md:

- ``GET /``: the map page (``agent/fusion/web``: its script and style served from
  ``/static/``, nothing from the internet);
- ``GET /view.json[?since=CURSOR]``: what the page draws, or what changed since the
  cursor it holds (``agent.fusion.mapview``);
- ``GET /free?lat=..&lon=..[&radius_m=..&eta_s=..&limit=..]``: the stalls near a point
  ranked by P(free) at now + eta (``agent.fusion.freespace``);
- ``GET /map.geojson[?t=EPOCH]``: the map as GeoJSON, now or at another time;
- ``GET /stats``: the counters and the sources; ``GET /healthz``: ``ok``.

A bad parameter is a 400 with the reason. Every client costs a thread, so they are
bounded: at most ``MAX_CONNECTIONS`` at once (more get a 503 at once), the request line
and headers at most ``MAX_HEAD_BYTES`` (431) and in by ``HEAD_DEADLINE_S`` however slowly
they trickle (a slow-loris client is cut off), one request per connection (HTTP/1.0), a
response written within ``WRITE_TIMEOUT_S``.

The handlers only read (through the ``views`` object the service gives), so they never
hold up ingestion. Bind to loopback or a private address and put a reverse proxy with TLS
in front for anything public.
"""

from __future__ import annotations

import contextlib
import gzip
import http.client
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Protocol
from urllib.parse import parse_qs, urlsplit

from agent.fusion.freespace import FreeQuery, parse_free_query
from agent.fusion.ingest import parse_udp_address
from agent.fusion.mapview import QueryError, parse_map_time, parse_view_params

# Browsers send well under 2 KB of request head; nginx's default buffers hold 4 x 8 KB.
MAX_HEAD_BYTES = 16 * 1024
# The whole request head must have arrived this long after the connection was accepted.
HEAD_DEADLINE_S = 10.0
# A response (a large map to a slow phone) must be written within this.
WRITE_TIMEOUT_S = 30.0
# Clients served at once: each holds a thread; a page polls with one at a time.
MAX_CONNECTIONS = 64
# How long a refused client's request is waited for before the 503, so that closing the
# socket does not reset the connection under the answer.
REFUSE_DRAIN_S = 0.1
# After an error answer to a request not read to its end (431), the rest is read and
# dropped for at most this long and this much, so that the client gets the answer
# instead of a reset (a "lingering close").
LINGER_S = 0.5
LINGER_BYTES = 4 << 20
GZIP_MIN_BYTES = 2048  # smaller bodies are not worth compressing
WEB_DIR = Path(__file__).with_name("web")
STATIC = {  # name -> content type: the only files served
    "app.js": "text/javascript; charset=utf-8",
    "app.css": "text/css; charset=utf-8",
}
PAGE_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
    "img-src 'self' data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)


class Views(Protocol):
    """What the server shows (``agent.fusion.service.FusionService`` implements it)."""

    def map_bytes(self, t: float | None = None) -> bytes: ...
    def stats(self) -> dict: ...
    def view(self, since: str | None) -> dict: ...
    def free(self, query: FreeQuery) -> dict: ...


class _HeadTooLarge(http.client.HTTPException):
    """The request head passed ``MAX_HEAD_BYTES`` (http.server answers 431)."""


class _HeadReader:
    """The connection's input as ``rfile``: ``readline`` bounded in bytes over the whole
    request head and in time by a deadline from the accept, whatever the client's pace
    (a socket timeout alone restarts at every byte a slow client sends)."""

    def __init__(self, sock: socket.socket, max_bytes: int, deadline_s: float):
        self.sock = sock
        self.max_bytes = max_bytes
        self.deadline = time.monotonic() + deadline_s
        self.buf = b""
        self.total = 0

    def _fill(self) -> bool:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("request head not in by the deadline")
        self.sock.settimeout(left)
        chunk = self.sock.recv(4096)
        if not chunk:
            return False
        self.total += len(chunk)
        if self.total > self.max_bytes:
            raise _HeadTooLarge(f"request head over {self.max_bytes} bytes")
        self.buf += chunk
        return True

    def readline(self, limit: int = -1) -> bytes:
        while b"\n" not in self.buf and (limit < 0 or len(self.buf) < limit):
            if not self._fill():
                break
        end = self.buf.find(b"\n") + 1 or len(self.buf)
        if limit >= 0:
            end = min(end, limit)
        line, self.buf = self.buf[:end], self.buf[end:]
        return line

    def read(self, n: int = -1) -> bytes:
        while (n < 0 or len(self.buf) < n) and self._fill():
            pass
        n = len(self.buf) if n < 0 else n
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def close(self) -> None:
        self.buf = b""


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 128

    def __init__(self, addr, family, handler, views: Views, max_connections: int):
        self.address_family = family
        self.views = views
        self.max_connections = max_connections
        self.active = 0
        self.refused = 0
        self.errors = 0
        self._count_lock = threading.Lock()
        super().__init__(addr, handler)

    def process_request(self, request, client_address) -> None:
        with self._count_lock:
            busy = self.active >= self.max_connections
            if not busy:
                self.active += 1
        if busy:
            self.refused += 1
            _refuse(request)
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            with self._count_lock:
                self.active -= 1
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._count_lock:
                self.active -= 1


def _refuse(sock: socket.socket) -> None:
    body = b"busy: too many clients, try again\n"
    with contextlib.suppress(OSError):
        sock.settimeout(REFUSE_DRAIN_S)
        with contextlib.suppress(OSError):
            sock.recv(MAX_HEAD_BYTES)
        sock.sendall(
            b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
            b"Retry-After: 1\r\nConnection: close\r\n"
            + f"Content-Length: {len(body)}\r\n\r\n".encode()
            + body
        )


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    server_version = "parkagent-fuse"
    protocol_version = "HTTP/1.0"  # one request per connection: a thread is never idle

    def log_message(self, format, *args) -> None:  # noqa: A002 - the base class's name
        """Quiet: a page polling every second would flood the journal."""

    def setup(self) -> None:
        super().setup()
        self.rfile.close()
        self.rfile = _HeadReader(self.connection, MAX_HEAD_BYTES, HEAD_DEADLINE_S)
        self._linger = False

    def send_error(self, code: int, message: str | None = None, explain: str | None = None):
        # Errors from http.server itself (431, 414, 400 for a broken request line) come
        # before the request was read to its end.
        self._linger = True
        super().send_error(code, message, explain)

    def finish(self) -> None:
        super().finish()
        if self._linger:
            with contextlib.suppress(OSError):
                self.connection.shutdown(socket.SHUT_WR)
                end = time.monotonic() + LINGER_S
                got = 0
                while got < LINGER_BYTES and (left := end - time.monotonic()) > 0:
                    self.connection.settimeout(left)
                    chunk = self.connection.recv(65536)
                    if not chunk:
                        break
                    got += len(chunk)

    def handle_one_request(self) -> None:
        try:
            super().handle_one_request()
        except _HeadTooLarge:  # in the request line (in the headers http.server answers)
            self.requestline, self.request_version, self.command = "", "HTTP/1.0", "GET"
            self.close_connection = True
            with contextlib.suppress(OSError):
                self.send_error(431, "request head too large")

    def _send(self, code: int, body: bytes, ctype: str, headers: dict | None = None) -> None:
        self.connection.settimeout(WRITE_TIMEOUT_S)
        gz = len(body) >= GZIP_MIN_BYTES and "gzip" in self.headers.get("Accept-Encoding", "")
        if gz:
            body = gzip.compress(body, compresslevel=5)
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        if gz:
            self.send_header("Content-Encoding", "gzip")
        self.send_header("Vary", "Accept-Encoding")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, doc: dict, code: int = 200, ctype: str = "application/json") -> None:
        self._send(code, (json.dumps(doc, separators=(",", ":")) + "\n").encode(), ctype)

    def _bad(self, why: str) -> None:
        self._json({"error": why}, 400)

    def do_HEAD(self) -> None:  # noqa: N802 - http.server's naming
        self.do_GET()

    def do_GET(self) -> None:  # noqa: N802
        url = urlsplit(self.path)
        views = self.server.views
        try:
            q = parse_qs(url.query, keep_blank_values=True, max_num_fields=32)
        except ValueError:
            self._bad("too many query parameters")
            return
        try:
            if url.path == "/":
                self._send(
                    200,
                    self.server.page,
                    "text/html; charset=utf-8",
                    {"Content-Security-Policy": PAGE_CSP},
                )
            elif url.path.startswith("/static/"):
                name = url.path[len("/static/") :]
                if name not in self.server.static:
                    self._send(404, b"not found\n", "text/plain")
                    return
                self._send(200, self.server.static[name], STATIC[name])
            elif url.path == "/map.geojson":
                self._send(200, views.map_bytes(parse_map_time(q)), "application/geo+json")
            elif url.path == "/view.json":
                self._json(views.view(parse_view_params(q)))
            elif url.path == "/free":
                self._json(views.free(parse_free_query(q)))
            elif url.path == "/stats":
                self._json(views.stats())
            elif url.path == "/healthz":
                self._send(200, b"ok\n", "text/plain")
            else:
                self._send(404, b"not found: try /, /free, /map.geojson or /stats\n", "text/plain")
        except QueryError as e:
            self._bad(str(e))
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            self.close_connection = True
        except Exception:  # noqa: BLE001 - one bad request must not end the server
            self.server.errors += 1
            with contextlib.suppress(OSError):
                self._send(500, b"internal error\n", "text/plain")


def _load_web() -> tuple[bytes, dict[str, bytes]]:
    page = (WEB_DIR / "index.html").read_bytes()
    return page, {name: (WEB_DIR / name).read_bytes() for name in STATIC}


class MapServer:
    """The HTTP endpoint on its own thread (each client on a thread of its own)."""

    def __init__(self, address: str, views: Views, max_connections: int = MAX_CONNECTIONS):
        family, addr = parse_udp_address(address)  # the same HOST:PORT syntax
        page, static = _load_web()
        self.httpd = _Server(addr[:2], family, _Handler, views, max_connections)
        self.httpd.page, self.httpd.static = page, static
        self._thread = threading.Thread(
            target=self.httpd.serve_forever,
            kwargs={"poll_interval": 0.2},
            daemon=True,
            name="fuse-http",
        )

    def counters(self) -> dict:
        """Clients being served, refused (over the cap), answered with an internal error."""
        h = self.httpd
        return {"active": h.active, "refused": h.refused, "errors": h.errors}

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{port}/"

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        # shutdown() waits for serve_forever to end: only when it ever ran.
        if self._thread.is_alive():
            self.httpd.shutdown()
            self._thread.join(timeout=5)
        self.httpd.server_close()
