"""Benchmark: stitch tiles from a loopback server to GeoTIFF; dus fetch side by side with contextily.

Prints one JSON object: tiles/s, MB/s and peak RSS for `geotiles.fetch` at two area sizes (to show
memory does not grow with the tile count), and for contextily's `bounds2raster` on the same server
and area, with both outputs' georeferencing checked against the truth (pattern tiles whose pixels
encode their own global position). contextily is installed only for this benchmark:
`.venv/bin/pip install contextily`.

Run: .venv/bin/python benchmarks/ingest.py [--tiles 1024]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mercantile
import numpy as np

from geotiles.imaging import encode_jpeg
from geotiles.sources import expected_pattern, pattern_rgb

ZOOM = 16
LON0, LAT0 = 31.20, 30.00


def make_pyramid(root: Path, n_side: int) -> tuple[float, float, float, float]:
    """Write n_side x n_side JPEG pattern tiles; return the lon/lat bbox strictly inside them."""
    t0 = mercantile.tile(LON0, LAT0, ZOOM)
    for dx in range(n_side):
        for dy in range(n_side):
            t = mercantile.Tile(t0.x + dx, t0.y + dy, ZOOM)
            d = root / str(ZOOM) / str(t.x)
            d.mkdir(parents=True, exist_ok=True)
            (d / f"{t.y}.jpg").write_bytes(encode_jpeg(pattern_rgb(t), 92))
    ul = mercantile.bounds(t0)
    lr = mercantile.bounds(mercantile.Tile(t0.x + n_side - 1, t0.y + n_side - 1, ZOOM))
    e = 1e-7
    return (ul.west + e, lr.south + e, lr.east - e, ul.north - e)


def georef_error(path: str) -> dict:
    """Where a raster's transform puts its pixels, against where their content says they are.

    The pattern names each pixel's global column and row; the offset that best explains the
    content, plus the transform's sub-pixel misalignment with the tile grid, is the error.
    """
    import rasterio

    from geotiles.tilemath import ORIGIN_SHIFT, mercator_m_per_px

    res = mercator_m_per_px(ZOOM)
    with rasterio.open(path) as ds:
        t = ds.transform
        data = ds.read(indexes=[1, 2, 3], window=((64, 192), (64, 192))).astype(int)
        col0 = (t.c + ORIGIN_SHIFT) / res  # global pixel column the transform gives pixel (0, 0)'s corner
        row0 = (ORIGIN_SHIFT - t.f) / res
        scores = {}
        for dc in range(-3, 4):
            for dr in range(-3, 4):
                from affine import Affine

                cand = Affine(res, 0, (round(col0) + dc) * res - ORIGIN_SHIFT, 0, -res, ORIGIN_SHIFT - (round(row0) + dr) * res)
                exp = expected_pattern(cand, ds.width, ds.height, ZOOM)[:, 64:192, 64:192].astype(int)
                scores[dc, dr] = float(np.abs(data - exp).mean())
        (dc, dr) = min(scores, key=scores.get)
    true_col, true_row = round(col0) + dc, round(row0) + dr
    return {"crs": ds.crs.to_string() if ds.crs else None,
            "origin_error_px": [round(col0 - true_col, 3), round(row0 - true_row, 3)],
            "origin_error_m": round(float(np.hypot(col0 - true_col, row0 - true_row)) * res, 3)}


def run_ours(template: str, bbox, out: str, compress: str, q: mp.Queue) -> None:
    from geotiles import fetch
    from geotiles.downloader import DownloadOptions

    t0 = time.perf_counter()
    s = fetch(template, out, bbox=bbox, zoom=ZOOM, compress=compress, options=DownloadOptions(cache_dir=None))
    q.put({"seconds": time.perf_counter() - t0, "tiles": s.tiles_fetched,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def run_contextily(template: str, bbox, out: str, q: mp.Queue) -> None:
    import contextily as cx

    t0 = time.perf_counter()
    cx.bounds2raster(*bbox, out, zoom=ZOOM, source=template, ll=True, use_cache=False)
    q.put({"seconds": time.perf_counter() - t0,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def in_process(fn, *args) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=fn, args=(*args, q))
    p.start()
    res = q.get()
    p.join()
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tiles", type=int, default=1024, help="tiles in the large run (a square number is used)")
    args = ap.parse_args()
    n_big = int(math.isqrt(args.tiles))
    n_big = n_big if n_big * n_big >= args.tiles else n_big + 1
    tmp = Path(tempfile.mkdtemp(prefix="dus-bench-"))
    try:
        bbox_big = make_pyramid(tmp / "tiles", n_big)
        n_small = max(2, n_big // 4)
        t0 = mercantile.tile(LON0, LAT0, ZOOM)
        lr = mercantile.bounds(mercantile.Tile(t0.x + n_small - 1, t0.y + n_small - 1, ZOOM))
        ul = mercantile.bounds(t0)
        bbox_small = (ul.west + 1e-7, lr.south + 1e-7, lr.east - 1e-7, ul.north - 1e-7)
        port = 8765
        srv = subprocess.Popen([sys.executable, "-m", "catalog", "serve", str(tmp / "tiles"), "--port", str(port)],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        srv.stdout.readline()
        template = f"http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.jpg"
        tile_bytes = sum(f.stat().st_size for f in (tmp / "tiles").rglob("*.jpg"))
        result: dict = {"zoom": ZOOM, "tiles": n_big * n_big, "tile_mb": round(tile_bytes / 1e6, 2)}
        try:
            small = in_process(run_ours, template, bbox_small, str(tmp / "ours_small.tif"), "deflate")
            ours = in_process(run_ours, template, bbox_big, str(tmp / "ours.tif"), "deflate")
            # contextily writes an uncompressed GeoTIFF: the like-for-like run
            plain = in_process(run_ours, template, bbox_big, str(tmp / "ours_plain.tif"), "none")
            result["dus_fetch"] = {
                "tiles_per_s": round(n_big * n_big / ours["seconds"], 1),
                "mb_per_s": round(tile_bytes / 1e6 / ours["seconds"], 2),
                "seconds": round(ours["seconds"], 2),
                "peak_rss_mb": round(ours["peak_rss_mb"], 1),
                "peak_rss_mb_at_1_16th_of_the_tiles": round(small["peak_rss_mb"], 1),
                "output_mb_uncompressed": round(n_big * n_big * 256 * 256 * 3 / 1e6, 1),
                "georeferencing": georef_error(str(tmp / "ours.tif")),
                "uncompressed_like_contextily": {
                    "tiles_per_s": round(n_big * n_big / plain["seconds"], 1),
                    "peak_rss_mb": round(plain["peak_rss_mb"], 1),
                    "georeferencing": georef_error(str(tmp / "ours_plain.tif")),
                },
            }
            try:
                import contextily  # noqa: F401

                theirs = in_process(run_contextily, template, bbox_big, str(tmp / "ctx.tif"))
                result["contextily_bounds2raster"] = {
                    "tiles_per_s": round(n_big * n_big / theirs["seconds"], 1),
                    "seconds": round(theirs["seconds"], 2),
                    "peak_rss_mb": round(theirs["peak_rss_mb"], 1),
                    "georeferencing": georef_error(str(tmp / "ctx.tif")),
                }
                result["throughput_ratio_dus_over_contextily"] = {
                    "deflate_output": round(theirs["seconds"] / ours["seconds"], 2),
                    "uncompressed_output_like_for_like": round(theirs["seconds"] / plain["seconds"], 2),
                }
            except ImportError:
                result["contextily_bounds2raster"] = "not installed (pip install contextily)"
        finally:
            srv.terminate()
            srv.wait()
        print(json.dumps(result, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
