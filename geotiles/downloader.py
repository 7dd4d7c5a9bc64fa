"""Concurrent tile downloads: rate limit, time-outs, retries with backoff and jitter, a cache.

:class:`TileDownloader` turns tiles into decoded arrays. Results come back in
completion order, with at most ``4 * workers`` tiles in flight, so memory
stays bounded however many tiles are asked for.
"""

from __future__ import annotations

import email.utils
import random
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import mercantile
import numpy as np
import urllib3
from urllib3.exceptions import HTTPError as Urllib3Error

from . import __version__
from .cache import TileCache
from .errors import ProviderUnreachable, RasterError
from .imaging import decode_tile
from .providers import Provider

DEFAULT_USER_AGENT = f"deep-urban-signatures/{__version__} (+https://github.com/; dus fetch)"
RETRY_STATUS = frozenset({429, 500, 502, 503, 504})
MISSING_STATUS = frozenset({204, 404, 410})


@dataclass(frozen=True)
class DownloadOptions:
    """How tiles are downloaded.

    ``rate`` is requests per second over all workers (None: unlimited);
    ``timeout`` seconds per request; ``retries`` extra attempts after the
    first, waiting ``backoff * 2**attempt`` seconds (times a jitter in
    [0.5, 1.5], at most ``max_backoff``) or the server's ``Retry-After``.
    """

    workers: int = 8
    rate: float | None = None
    timeout: float = 15.0
    retries: int = 4
    backoff: float = 0.25
    max_backoff: float = 30.0
    user_agent: str = DEFAULT_USER_AGENT
    cache_dir: Path | None = None
    seed: int | None = None


@dataclass
class TileResult:
    """The outcome for one tile: ``status`` is fetched, cached, missing or failed."""

    tile: mercantile.Tile
    status: str
    rgb: np.ndarray | None = None
    valid: np.ndarray | None = None
    error: str = ""
    unreachable: bool = False


class RateLimiter:
    """A token bucket shared by all worker threads (``rate`` tokens per second)."""

    def __init__(self, rate: float | None) -> None:
        self.interval = 1.0 / rate if rate else 0.0
        self._next = time.monotonic()
        self._lock = threading.Lock()

    def acquire(self) -> None:
        """Block until the next request may go."""
        if not self.interval:
            return
        with self._lock:
            now = time.monotonic()
            start = max(now, self._next)
            self._next = start + self.interval
        if start > now:
            time.sleep(start - now)


def retry_after_seconds(value: str | None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (delta-seconds or an HTTP date)."""
    if not value:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


class TileDownloader:
    """Fetch and decode tiles of one provider."""

    def __init__(self, provider: Provider, options: DownloadOptions | None = None) -> None:
        self.provider = provider
        self.options = options or DownloadOptions()
        # only HTTP tiles are cached: a folder or the synthetic city is already at hand
        self.cache = (
            TileCache(self.options.cache_dir, provider.cache_key)
            if self.options.cache_dir is not None and provider.is_http
            else None
        )
        self._limiter = RateLimiter(self.options.rate)
        # urllib3 directly: requests' per-call overhead was a third of a tile's CPU time here
        self._pool = urllib3.PoolManager(
            num_pools=16, maxsize=max(1, self.options.workers), block=False, retries=False,
            headers={"User-Agent": self.options.user_agent, **self.provider.headers},
            timeout=urllib3.Timeout(total=self.options.timeout),
        )
        self._rng = random.Random(self.options.seed)

    # -- one tile -------------------------------------------------------

    def _delay(self, attempt: int, retry_after: float | None) -> float:
        if retry_after is not None:
            return min(retry_after, self.options.max_backoff)
        base = min(self.options.backoff * (2**attempt), self.options.max_backoff)
        return base * (0.5 + self._rng.random())

    def _get_bytes(self, tile: mercantile.Tile) -> tuple[bytes | None, str, bool, tuple | None]:
        """Body of ``tile`` or None, an error text, whether the host was unreachable, and the
        decoded ``(rgb, valid)`` when the body was already decoded (HTTP bodies are, to check them)."""
        if self.provider.source is not None:
            return self.provider.source(tile), "", False, None
        url = self.provider.url(tile)
        error, unreachable = "", False
        for attempt in range(self.options.retries + 1):
            self._limiter.acquire()
            retry_after = None
            try:
                resp = self._pool.request("GET", url, preload_content=True, redirect=True)
            except (Urllib3Error, OSError) as exc:
                error, unreachable = f"{type(exc).__name__}: {exc}", True
            else:
                unreachable = False
                status, body = resp.status, resp.data
                if status in MISSING_STATUS or (status == 200 and not body):
                    return None, "", False, None
                if status == 200:
                    try:  # a truncated or corrupt body is retried, and never cached
                        return body, "", False, decode_tile(body, self.provider.tile_size)
                    except RasterError as exc:
                        error = str(exc)
                elif status in RETRY_STATUS:
                    error = f"HTTP {status}"
                    retry_after = retry_after_seconds(resp.headers.get("Retry-After"))
                else:
                    return None, f"HTTP {status}", False, None
            if attempt < self.options.retries:
                time.sleep(self._delay(attempt, retry_after))
        return None, error or "failed", unreachable, None

    def fetch_one(self, tile: mercantile.Tile) -> TileResult:
        """Fetch, decode and cache one tile."""
        if self.cache is not None:
            data = self.cache.get(tile)
            if data is not None:
                try:
                    rgb, valid = decode_tile(data, self.provider.tile_size)
                    return TileResult(tile, "cached", rgb, valid)
                except RasterError:
                    pass  # a damaged cache entry is fetched again
        data, error, unreachable, decoded = self._get_bytes(tile)
        if data is None:
            if error:
                return TileResult(tile, "failed", error=error, unreachable=unreachable)
            return TileResult(tile, "missing")
        try:
            rgb, valid = decoded or decode_tile(data, self.provider.tile_size)
        except RasterError as exc:
            return TileResult(tile, "failed", error=str(exc))
        if self.cache is not None:
            self.cache.put(tile, data)
        return TileResult(tile, "fetched", rgb, valid)

    # -- many tiles -----------------------------------------------------
    def iter_results(
        self, tiles: Iterable[mercantile.Tile], prepare: Callable[[TileResult], TileResult] | None = None
    ) -> Iterator[TileResult]:
        """Yield one :class:`TileResult` per tile, in the order of ``tiles``.

        Up to four tiles per worker are in flight, and up to sixteen per worker are held until
        the ones before them arrive: results are handed on in order, so what is written from
        them (a GeoTIFF's block layout) is the same byte for byte on every run, while one slow
        tile does not stall the others. ``prepare``, if given, runs on each result in the worker thread (array work that
        would otherwise hold up the consumer).

        Raises
        ------
        ProviderUnreachable
            When the first tiles all fail to connect: the server is down or the
            address is wrong, and waiting on every tile would only waste time.
        """
        tiles = list(tiles)
        workers = max(1, min(self.options.workers, len(tiles) or 1))
        in_flight, ahead = 4 * workers, 16 * workers  # downloads at once; results held for order
        probe = min(3, len(tiles))
        reached, unreachable = False, 0
        pending: dict[Future[TileResult], int] = {}
        done: dict[int, TileResult] = {}
        submitted = handed = 0
        work = self.fetch_one if prepare is None else (lambda t: prepare(self.fetch_one(t)))
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="tile") as pool:
            try:
                while handed < len(tiles):
                    while submitted < len(tiles) and len(pending) < in_flight and submitted - handed < ahead:
                        pending[pool.submit(work, tiles[submitted])] = submitted
                        submitted += 1
                    if handed not in done:
                        finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in finished:
                            done[pending.pop(fut)] = fut.result()
                        continue
                    result = done.pop(handed)
                    handed += 1
                    if result.unreachable and not reached:
                        unreachable += 1
                        if unreachable >= probe:
                            raise ProviderUnreachable(f"cannot reach {self.provider.name}: {result.error}")
                    else:
                        reached = True
                    yield result
            finally:
                for fut in pending:
                    fut.cancel()
