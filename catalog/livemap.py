"""The live map: a page that follows the drone while ``dus track --web`` runs.

:class:`LiveMap` serves two things and nothing else: ``GET /``, the page (the catalog's
districts and reference maps, Leaflet and the drawing code inside it, as every page of
:mod:`catalog.webmap`), and ``GET /events``, server-sent events: ``frame`` (the track's state,
district, confidence after each frame) and ``fix`` (each message the loop sends: position,
accuracy, latency). It reads, it never controls: every other path is 404, every other method
405; bound to loopback, it answers only requests addressed to loopback (a page elsewhere that
rebinds its name to 127.0.0.1 gets 403). A viewer joining late gets the last frame and the trail so far. The track publishes by
appending to each viewer's bounded queue (:meth:`LiveMap.frame`, :meth:`LiveMap.message`):
a slow viewer loses its oldest events, a gone one is dropped, and neither waits on the other
nor slows the track.
"""

from __future__ import annotations

import errno
import functools
import io
import ipaddress
import json
import math
import threading
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from geotiles.server import parse_tile_path
from geotiles.sources import maps_source

from .errors import AddressInUse, ViewError

#: Seconds between keep-alive comments on an idle event stream.
KEEPALIVE_S = 10.0


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (``8080``, ``127.0.0.1:8080``, ``[::1]:8080``) as (host, port); the host
    is loopback (127.0.0.1) unless given."""
    text = text.strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        n = int(port)
    except ValueError:
        raise ViewError(f"--web takes [HOST:]PORT (8080, 127.0.0.1:8080), got {text!r}") from None
    if not 0 <= n <= 65535:
        raise ViewError(f"a port lies in 0-65535, got {n}")
    return host, n


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@functools.cache
def _empty_tile() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGBA", (256, 256), (0, 0, 0, 0)).save(buf, format="PNG")
    return buf.getvalue()


def _host_of(header: str) -> str:
    """The host of a Host header (``127.0.0.1:8080``, ``[::1]:8080``, ``localhost``)."""
    if header.startswith("["):
        return header[1:].split("]", 1)[0]
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


class _Viewer:
    def __init__(self, size: int) -> None:
        self.queue: deque[bytes] = deque(maxlen=size)
        self.ready = threading.Event()
        self.dropped = 0


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args) -> None:  # quiet: the track prints its own progress
        pass

    def _reply(self, status: int, body: bytes, ctype: str = "text/plain; charset=utf-8") -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def do_GET(self) -> None:  # noqa: N802
        path = self.path.split("?", 1)[0]
        live = self.server.live
        if live.loopback and not is_loopback(_host_of(self.headers.get("Host", ""))):
            # a page elsewhere that renamed itself to this address (DNS rebinding) reads nothing
            self._reply(403, b"the live map answers requests for its own loopback address only\n")
        elif path in ("/", "/index.html"):
            self._reply(200, live.page, "text/html; charset=utf-8")
        elif path == "/events" and self.command == "GET":
            self._events()
        elif path.startswith("/tiles/") and live.tiles is not None:
            tile = parse_tile_path(path[len("/tiles"):])
            if tile is None:
                self._reply(404, b"not a tile path\n")
            else:  # where no map is, a transparent tile: the page shows nothing there, and no error
                self._reply(200, live.tiles(tile) or _empty_tile(), "image/png")
        else:
            self._reply(404, b"not found: the live map serves /, /events and the catalog's tiles only\n")

    def do_HEAD(self) -> None:  # noqa: N802
        self.do_GET()

    def _refuse(self) -> None:
        self._reply(405, b"the live map is read-only\n")

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _refuse  # noqa: N815

    def _events(self) -> None:
        live = self.server.live
        viewer = live._join()
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        try:
            while not live.closed:
                if not viewer.ready.wait(KEEPALIVE_S):
                    self.wfile.write(b": keep-alive\n\n")
                    self.wfile.flush()
                    continue
                viewer.ready.clear()
                while viewer.queue:
                    self.wfile.write(viewer.queue.popleft())
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, TimeoutError, OSError):
            pass
        finally:
            live._leave(viewer)


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = False

    def __init__(self, addr, live: LiveMap) -> None:
        self.live = live
        if ":" in addr[0]:
            import socket

            self.address_family = socket.AF_INET6
        super().__init__(addr, _Handler)

    def handle_error(self, request, client_address) -> None:  # a viewer gone mid-reply is no error
        pass


class LiveMap:
    """Serve ``page`` (HTML bytes or text) at ``http://HOST:PORT/``, the track's events at
    ``/events`` (see the module's docstring) and, given ``tiles`` (map files: the catalog's
    reference maps), their tiles at ``/tiles/{z}/{x}/{y}.png``; ``trail``: fixes a late viewer
    gets; ``queue``: events kept for a viewer that reads slower than they come."""

    def __init__(self, page: str | bytes, host: str = "127.0.0.1", port: int = 0, *, tiles=None, trail: int = 50,
                 queue: int = 512) -> None:
        self.page = page.encode("utf-8") if isinstance(page, str) else page
        self.tiles = maps_source(list(tiles.values() if isinstance(tiles, dict) else tiles)) if tiles else None
        self.closed = False
        self._viewers: set[_Viewer] = set()
        self._lock = threading.Lock()
        self._last_frame: bytes | None = None
        self._trail: deque[bytes] = deque(maxlen=trail)
        self._queue = queue
        self.events = 0
        try:
            self._server = _Server((host, port), self)
        except OSError as exc:
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                raise AddressInUse(f"cannot serve the live map on {host}:{port}: "
                                   f"{'the port is taken' if exc.errno == errno.EADDRINUSE else 'not allowed'} "
                                   "(give --web another port, or 0 for any free one)") from None
            raise AddressInUse(f"cannot serve the live map on {host}:{port}: {exc.strerror or exc}") from None
        self.loopback = is_loopback(host)
        self._thread = threading.Thread(target=self._server.serve_forever, name="live-map", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{'[' + host + ']' if ':' in host else host}:{port}/"

    @property
    def viewers(self) -> int:
        with self._lock:
            return len(self._viewers)

    def _join(self) -> _Viewer:
        v = _Viewer(self._queue)
        with self._lock:
            if self._last_frame is not None:
                v.queue.append(self._last_frame)
            v.queue.extend(self._trail)
            self._viewers.add(v)
            v.ready.set()
        return v

    def _leave(self, v: _Viewer) -> None:
        with self._lock:
            self._viewers.discard(v)

    def publish(self, kind: str, data: dict) -> None:
        """Send one event to every viewer (never blocks: a full queue drops its oldest event)."""
        body = json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                           for k, v in data.items()}, allow_nan=False, separators=(",", ":"), default=float)
        msg = f"event: {kind}\ndata: {body}\n\n".encode()
        with self._lock:
            self.events += 1
            if kind == "frame":
                self._last_frame = msg
            elif kind == "fix" and data.get("fix_type", 0) >= 2:
                self._trail.append(msg)
            for v in self._viewers:
                if len(v.queue) == v.queue.maxlen:
                    v.dropped += 1
                v.queue.append(msg)
                v.ready.set()

    # -- what the loop calls (localize.loop.DroneLoop's watchers) ----------------------------------
    def frame(self, ft) -> None:
        """After each frame: its state, district, confidence, position and truth."""
        self.publish("frame", {k: getattr(ft, k) for k in (
            "frame", "time_s", "state", "mode", "fix", "district", "confidence", "lon", "lat", "sigma_m",
            "radius95_m", "true_lon", "true_lat", "error_m", "seconds")})

    def message(self, fix, latency_s: float | None = None) -> None:
        """Each message sent: the fix (or no fix) and, for a frame's first, its latency (s)."""
        self.publish("fix", {"unix_s": fix.unix_s, "flight_s": fix.flight_s, "fix_type": fix.fix_type,
                             "lat": fix.lat, "lon": fix.lon, "horiz_accuracy_m": fix.horiz_accuracy_m,
                             "frame": fix.frame, "latency_s": latency_s})

    def end(self) -> None:
        """Say the track has ended (the page stops listening)."""
        self.publish("end", {})

    def close(self) -> None:
        self.closed = True
        with self._lock:
            for v in self._viewers:
                v.ready.set()
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> LiveMap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: Where the live map serves the catalog's reference maps as tiles.
LIVE_TILES = "/tiles/{z}/{x}/{y}.png"


def live_page(catalog=None, *, trail: int = 50, tiles: bool = True) -> str:
    """The live map's page: the catalog's districts (when given) and its reference maps (tiles
    that :class:`LiveMap` serves at :data:`LIVE_TILES`, or with ``tiles`` False, overlays in the
    page) under the drone's position, accuracy circle, trail of ``trail`` fixes and a state panel."""
    from .resultmap import DISTRICT, catalog_layers
    from .webmap import Layer, MapView, page_html

    layers = catalog_layers(catalog, 0 if tiles else 640) if catalog is not None else []
    if catalog is not None and tiles:
        layers.insert(0, Layer("reference maps", "tiles", url=LIVE_TILES, attribution="the catalog's reference maps",
                               max_zoom=20))
    view = MapView("live: the track as it flies", layers,
                   [{"label": "position (last fix)", "colour": "#2166ac", "shape": "point"},
                    {"label": "accuracy circle", "colour": "#2166ac", "shape": "circle"},
                    {"label": "trail", "colour": "#2166ac", "shape": "line"},
                    {"label": "district", "colour": DISTRICT, "shape": "area"}],
                   note="Read-only: this page shows the track, it never controls it.",
                   live={"events": "/events", "trail": trail})
    return page_html("dus track: live map", [view])
