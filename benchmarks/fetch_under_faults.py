"""Benchmark: `geotiles.fetch` through a tile server that fails 30% of requests, beside a clean one.

The faulty server (`geotiles.server.FaultySource`) answers a seeded 30% of requests with 429 (with
and without Retry-After), 503, a reset connection, an answer slower than the client's time-out, a
truncated body, a corrupt image or an HTML page with 200, at most three times per tile. Both runs
fetch the same tiles (JPEG pattern tiles, prepared once in memory) with 16 workers and no cache;
each runs in its own process, so peak RSS is its own. Prints one JSON object: seconds, tiles/s,
requests, retries, faults by kind, peak RSS, whether every tile arrived, whether both GeoTIFFs
are identical byte for byte, and the faulty/clean time ratio.

Run: .venv/bin/python benchmarks/fetch_under_faults.py [--tiles 5000] [--workers 16]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import resource
import tempfile
import time
from pathlib import Path

import mercantile

LON0, LAT0, ZOOM = 31.20, 30.00, 17


def area(n_tiles: int) -> tuple[tuple[float, float, float, float], int]:
    """A bbox strictly inside about ``n_tiles`` whole tiles at ZOOM, and the exact count."""
    side = max(1, round(math.sqrt(n_tiles)))
    t0 = mercantile.tile(LON0, LAT0, ZOOM)
    ul, lr = mercantile.bounds(t0), mercantile.bounds(mercantile.Tile(t0.x + side - 1, t0.y + side - 1, ZOOM))
    e = 1e-7
    return (ul.west + e, lr.south + e, lr.east - e, ul.north - e), side * side


def _run(kind: str, bbox, out: str, workers: int, queue) -> None:
    from geotiles import fetch
    from geotiles.downloader import DownloadOptions
    from geotiles.imaging import encode_jpeg
    from geotiles.server import FaultySource, TileServer
    from geotiles.sources import pattern_rgb

    tiles = {}

    def clean(tile):
        if tile not in tiles:
            tiles[tile] = encode_jpeg(pattern_rgb(tile), 90)
        return tiles[tile]

    for t in mercantile.tiles(*bbox, ZOOM):  # encode before the clock starts
        clean(t)
    src = FaultySource(clean, rate=0.3, seed=0, slow_s=1.5) if kind == "faulty" else clean
    with TileServer(src) as srv:
        t = time.perf_counter()
        s = fetch(srv.template(), out, bbox=bbox, zoom=ZOOM, compress="jpeg",
                  options=DownloadOptions(workers=workers, timeout=1.0, retries=4, backoff=0.05))
        seconds = time.perf_counter() - t
    res = {"seconds": round(seconds, 2), "tiles": s.tiles_requested, "tiles_per_s": round(s.tiles_requested / seconds, 1),
           "fetched": s.tiles_fetched, "failed": s.tiles_failed, "requests": srv.requests,
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    if kind == "faulty":
        res["retries"] = srv.requests - s.tiles_requested
        res["faults"] = dict(src.faults)
    queue.put(res)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiles", type=int, default=5000)
    ap.add_argument("--workers", type=int, default=16)
    a = ap.parse_args()
    bbox, n = area(a.tiles)
    out: dict = {"tiles": n, "workers": a.workers, "zoom": ZOOM, "fault_rate": 0.3}
    with tempfile.TemporaryDirectory() as tmp:
        ctx = mp.get_context("spawn")
        for kind in ("clean", "faulty"):
            q = ctx.Queue()
            p = ctx.Process(target=_run, args=(kind, bbox, str(Path(tmp) / f"{kind}.tif"), a.workers, q))
            p.start()
            out[kind] = q.get()
            p.join()
        out["nothing_lost"] = out["faulty"]["fetched"] == n and out["faulty"]["failed"] == 0
        out["identical_geotiffs"] = (Path(tmp) / "clean.tif").read_bytes() == (Path(tmp) / "faulty.tif").read_bytes()
    out["time_ratio_faulty_to_clean"] = round(out["faulty"]["seconds"] / out["clean"]["seconds"], 2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
