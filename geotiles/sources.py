"""Tile sources: functions from a tile to its image bytes, for providers that are not HTTP.

A tile source is any callable ``tile -> bytes | None`` (None: no imagery there). The
downloader reads non-HTTP providers through one (a local pyramid folder, the synthetic
city), and :mod:`geotiles.server` serves any of them over loopback HTTP.

Pattern tiles (:func:`pattern_rgb`) encode in every pixel its own global pixel column
and row, so a mosaic read back says exactly where each pixel came from
(:func:`expected_pattern`): the tests and the ingest benchmark check georeferencing with them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import mercantile
import numpy as np

from .errors import ProviderError
from .tilemath import ORIGIN_SHIFT, mercator_m_per_px

#: A tile source: tile -> body bytes, or None where there is no tile.
TileSource = Callable[[mercantile.Tile], "bytes | None"]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".tif", ".tiff")


def directory_source(root: str | Path) -> TileSource:
    """Tiles of a local pyramid ``ROOT/{z}/{x}/{y}.*`` (any image extension; the last one found
    is tried first next time). A link that leads out of ``ROOT`` is no tile."""
    root = Path(root)
    if not root.is_dir():
        raise ProviderError(f"tile directory does not exist: {root}")
    real_root = root.resolve()
    suffixes = list(IMAGE_SUFFIXES)

    def source(tile: mercantile.Tile) -> bytes | None:
        base = root / str(tile.z) / str(tile.x) / str(tile.y)
        for i, ext in enumerate(suffixes):
            path = base.with_suffix(ext)
            try:
                if not path.resolve().is_relative_to(real_root):
                    continue
                data = path.read_bytes()
            except (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError):
                continue
            if i:  # most pyramids use one extension: try it first next time
                suffixes.insert(0, suffixes.pop(i))
            return data
        return None

    return source


def is_pyramid(root: Path) -> bool:
    """Whether ``root`` holds at least one tile ``{z}/{x}/{y}.ext``."""
    for zdir in (p for p in root.iterdir() if p.is_dir() and p.name.isdigit()):
        for xdir in (p for p in zdir.iterdir() if p.is_dir() and p.name.isdigit()):
            if any(f.suffix.lower() in IMAGE_SUFFIXES for f in xdir.iterdir()):
                return True
    return False


def pattern_rgb(tile: mercantile.Tile, size: int = 256) -> np.ndarray:
    """A tile (size, size, 3) uint8 whose every pixel encodes its own global pixel column and row:
    R = column mod 251, G = row mod 241, B = (column // 251 + 3 * (row // 241)) mod 256."""
    cols = tile.x * size + np.arange(size)
    rows = tile.y * size + np.arange(size)
    c, r = np.meshgrid(cols, rows)
    return np.stack([c % 251, r % 241, (c // 251 + 3 * (r // 241)) % 256], -1).astype(np.uint8)


def expected_pattern(transform, width: int, height: int, zoom: int, size: int = 256) -> np.ndarray:
    """The pattern (3, height, width) a correctly georeferenced EPSG:3857 raster of pattern tiles
    at ``zoom`` holds (sampled at pixel centres)."""
    step = mercator_m_per_px(zoom, size)
    xs = transform.c + (np.arange(width) + 0.5) * transform.a
    ys = transform.f + (np.arange(height) + 0.5) * transform.e
    c = np.floor((xs + ORIGIN_SHIFT) / step).astype(np.int64)
    r = np.floor((ORIGIN_SHIFT - ys) / step).astype(np.int64)
    c, r = np.meshgrid(c, r)
    return np.stack([c % 251, r % 241, (c // 251 + 3 * (r // 241)) % 256], 0).astype(np.uint8)


def maps_source(paths: list[str | Path], tile_size: int = 256) -> TileSource:
    """Tiles rendered from district maps (GeoTIFFs in any CRS, read as :class:`~geotiles.maps.DistrictMap`
    reads them), warped to the Web Mercator tile grid: PNG with transparency where no map has a
    valid pixel, None where no map touches the tile. Each server thread opens the maps once, for
    itself (a rasterio dataset is not shared between threads)."""
    import io
    import threading

    from PIL import Image

    from .maps import DistrictMap

    boxes = []
    for p in paths:
        with DistrictMap(p) as m:
            boxes.append((Path(p), m.mercator_bounds()))
    local = threading.local()

    def opened(p: Path) -> DistrictMap:
        maps = local.__dict__.setdefault("maps", {})
        if p not in maps:
            maps[p] = DistrictMap(p)
        return maps[p]

    def source(tile: mercantile.Tile) -> bytes | None:
        b = mercantile.xy_bounds(tile)
        hits = [p for p, (w, s, e, n) in boxes if w < b.right and e > b.left and s < b.top and n > b.bottom]
        if not hits:
            return None
        rgba = np.zeros((4, tile_size, tile_size), np.uint8)
        for p in hits:
            rgb, valid = opened(p).mercator((b.left, b.bottom, b.right, b.top), tile_size, tile_size)
            take = valid & (rgba[3] == 0)  # where maps overlap, the first listed wins
            rgba[:3, take] = rgb[:, take]
            rgba[3, take] = 255
        if not rgba[3].any():
            return None
        buf = io.BytesIO()
        Image.fromarray(np.moveaxis(rgba, 0, -1), "RGBA").save(buf, format="PNG")
        return buf.getvalue()

    return source
