"""A loopback tile server over any tile source (a pyramid folder, the synthetic city...).

URLs (any extension; the body's type is sniffed and sent as Content-Type):

``/{z}/{x}/{y}.jpg``      XYZ (y from the north)
``/tms/{z}/{x}/{y}.jpg``  TMS (y from the south)
``/quadkey/{q}.jpg``      Bing quadkey

Anything else, or a tile where there is no imagery, answers 404.
"""

from __future__ import annotations

import re
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import mercantile

from .errors import InvalidZoom, ServerError
from .imaging import sniff
from .tilemath import MAX_ZOOM, quadkey_to_tile

_XYZ = re.compile(r"^/(?P<tms>tms/)?(?P<z>\d{1,2})/(?P<x>\d+)/(?P<y>\d+)(\.[A-Za-z0-9]+)?$")
_QUAD = re.compile(r"^/quadkey/(?P<q>[0-3]{1,23})(\.[A-Za-z0-9]+)?$")
_CONTENT_TYPES = {"jpeg": "image/jpeg", "png": "image/png", "webp": "image/webp", "gif": "image/gif", "tiff": "image/tiff"}


@dataclass
class Reply:
    """A non-tile answer a source may give (tests use it to play a faulty server).

    ``status`` :data:`RESET` drops the connection without an answer; ``delay_s`` waits
    before answering (a server slower than the client's time-out)."""

    status: int
    body: bytes = b""
    headers: dict[str, str] = field(default_factory=dict)
    delay_s: float = 0.0


#: The :class:`Reply` status that resets the connection instead of answering.
RESET = 0
#: The kinds of fault :class:`FaultySource` plays.
FAULTS = ("429-retry-after", "429", "503", "reset", "slow", "truncated", "corrupt", "html")


class FaultySource:
    """A tile source that fails a seeded share of requests, every way a real server does.

    Each request for a tile fails with probability ``rate`` (seeded by the tile and how
    often it was asked for), up to ``max_faults`` times per tile, with the next of :data:`FAULTS`:
    429 with and without Retry-After, 503, a reset connection, an answer slower than
    ``slow_s``, a truncated body, a corrupt image, an HTML page with 200. ``rate`` 1 and
    ``max_faults`` None fail every request. Requests per tile (``asked``) and faults by kind are kept.
    """

    def __init__(self, source: Callable[[mercantile.Tile], bytes | None], rate: float = 0.3, seed: int = 0,
                 max_faults: int | None = 3, slow_s: float = 1.0) -> None:
        self.source, self.rate, self.seed, self.max_faults, self.slow_s = source, rate, seed, max_faults, slow_s
        self.asked: dict[mercantile.Tile, int] = {}
        self.faults: dict[str, int] = dict.fromkeys(FAULTS, 0)
        self.lock = threading.Lock()

    def __call__(self, tile: mercantile.Tile) -> bytes | None | Reply:
        import numpy as np

        with self.lock:
            n = self.asked.get(tile, 0)
            self.asked[tile] = n + 1
        rng = np.random.default_rng([self.seed, tile.z, tile.x, tile.y, n])
        if rng.random() >= self.rate or (self.max_faults is not None and n >= self.max_faults):
            return self.source(tile)
        with self.lock:  # the kinds in turn, so a few dozen faults play every one
            kind = FAULTS[sum(self.faults.values()) % len(FAULTS)]
            self.faults[kind] += 1
        body = self.source(tile) or b""
        return {
            "429-retry-after": lambda: Reply(429, b"slow down", {"Retry-After": "0"}),
            "429": lambda: Reply(429, b"slow down"),
            "503": lambda: Reply(503, b"busy"),
            "reset": lambda: Reply(RESET),
            "slow": lambda: Reply(200, body, delay_s=self.slow_s),
            "truncated": lambda: Reply(200, body[: max(1, len(body) // 3)]),
            "corrupt": lambda: Reply(200, body[:16] + bytes(rng.integers(0, 256, 2048, dtype=np.uint8))),
            "html": lambda: Reply(200, b"<html><body>Rate limit exceeded</body></html>",
                                  {"Content-Type": "text/html"}),
        }[kind]()


#: What the server serves: a tile source (:mod:`geotiles.sources`), which may also answer a
#: :class:`Reply` to play a faulty server.
ServedSource = Callable[[mercantile.Tile], "bytes | None | Reply"]


def parse_tile_path(path: str) -> mercantile.Tile | None:
    """The tile a URL path names, or None if it names none."""
    path = path.split("?", 1)[0]
    m = _XYZ.match(path)
    if m:
        z, x, y = int(m["z"]), int(m["x"]), int(m["y"])
        if z > MAX_ZOOM or x >= (1 << z) or y >= (1 << z):
            return None
        if m["tms"]:
            y = (1 << z) - 1 - y
        return mercantile.Tile(x, y, z)
    m = _QUAD.match(path)
    if m:
        try:
            return quadkey_to_tile(m["q"])
        except InvalidZoom:
            return None
    return None


class _Handler(BaseHTTPRequestHandler):
    server: _TileHTTPServer
    protocol_version = "HTTP/1.1"

    def setup(self) -> None:
        super().setup()
        # Headers and body go out as separate writes: without TCP_NODELAY, Nagle's algorithm and
        # the client's delayed ACK stall every keep-alive response by about 40 ms.
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def log_message(self, format: str, *args) -> None:  # quiet unless asked
        if self.server.verbose:
            super().log_message(format, *args)

    def _send(self, status: int, body: bytes = b"", headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        if status != 204:
            self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if body and self.command != "HEAD":
            self.wfile.write(body)

    def do_GET(self) -> None:  # noqa: N802
        tile = parse_tile_path(self.path)
        if tile is None:
            self._send(404, b"not a tile path", {"Content-Type": "text/plain"})
            return
        try:
            body = self.server.source(tile)
        except Exception as exc:  # a broken source is a 500, not a dead server
            self._send(500, str(exc).encode(), {"Content-Type": "text/plain"})
            return
        self.server.count += 1
        if isinstance(body, Reply):
            if body.delay_s:
                time.sleep(body.delay_s)
            if body.status == RESET:
                self.close_connection = True
                self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                return
            self._send(body.status, body.body, body.headers)
        elif body is None:
            self._send(404, b"no tile here", {"Content-Type": "text/plain"})
        elif (ctype := _CONTENT_TYPES.get(sniff(body) or "")) is None:  # a file that is no image is no tile
            self._send(404, b"not an image", {"Content-Type": "text/plain"})
        else:
            self._send(200, body, {"Content-Type": ctype, "Cache-Control": "max-age=3600"})

    do_HEAD = do_GET


class _TileHTTPServer(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request, client_address) -> None:
        # a client that gave up (timeout, retry, shutdown) is not the server's error
        if isinstance(sys.exc_info()[1], ConnectionError):
            return
        super().handle_error(request, client_address)
    allow_reuse_address = True

    def __init__(self, addr, source: ServedSource, verbose: bool) -> None:
        super().__init__(addr, _Handler)
        self.source, self.verbose, self.count = source, verbose, 0


class TileServer:
    """A tile server on a background thread; use as a context manager.

    >>> with TileServer(directory_source("tiles")) as srv:   # doctest: +SKIP
    ...     srv.template()
    'http://127.0.0.1:40123/{z}/{x}/{y}.jpg'
    """

    def __init__(self, source: ServedSource, host: str = "127.0.0.1", port: int = 0, verbose: bool = False) -> None:
        try:
            self._httpd = _TileHTTPServer((host, port), source, verbose)
        except (OSError, OverflowError) as exc:
            raise ServerError(f"cannot listen on {host}:{port}: {exc.strerror or exc} (pick another --port, or 0 for "
                              "any free one; --host must be an address of this machine)") from None
        self._thread: threading.Thread | None = None

    @property
    def host(self) -> str:
        return self._httpd.server_address[0]

    @property
    def port(self) -> int:
        return self._httpd.server_address[1]

    @property
    def requests(self) -> int:
        """Tile requests answered so far."""
        return self._httpd.count

    def template(self, scheme: str = "xyz", ext: str = "jpg") -> str:
        """A URL template for this server: scheme ``xyz``, ``tms`` or ``quadkey``."""
        base = f"http://{self.host}:{self.port}"
        return {
            "xyz": f"{base}/{{z}}/{{x}}/{{y}}.{ext}",
            "tms": f"{base}/tms/{{z}}/{{x}}/{{-y}}.{ext}",
            "quadkey": f"{base}/quadkey/{{q}}.{ext}",
        }[scheme]

    def start(self) -> TileServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="tile-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve on the calling thread until interrupted."""
        self._httpd.serve_forever()

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread:
            self._thread.join(timeout=5)

    def __enter__(self) -> TileServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
