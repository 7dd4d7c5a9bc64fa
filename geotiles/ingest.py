"""Provider tiles to a georeferenced GeoTIFF (EPSG:3857, or any CRS by warping).

Tiles stream into the output block by block as they arrive: no mosaic array
is ever held whole, so memory does not grow with the area.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import mercantile
import numpy as np
import rasterio
import rasterio.shutil
import shapely
from affine import Affine
from pyproj import Transformer
from rasterio.crs import CRS
from rasterio.enums import Resampling
from rasterio.features import geometry_mask
from rasterio.vrt import WarpedVRT
from rasterio.windows import Window
from shapely.geometry.base import BaseGeometry
from tqdm import tqdm

from .areas import bbox_of, read_geojson_area
from .downloader import DownloadOptions, TileDownloader
from .errors import InvalidParameter, TooManyTiles
from .files import check_output_path, temp_path
from .providers import Provider, resolve_provider
from .tilemath import (
    LngLatBbox,
    ground_resolution,
    mosaic_transform,
    tile_range,
    validate_bbox,
    validate_zoom,
    zoom_for_resolution,
)

#: A request above this many tiles is refused unless ``max_tiles`` is raised.
DEFAULT_MAX_TILES = 20_000
WEB_MERCATOR = CRS.from_epsg(3857)
_GDAL_ENV = {"GDAL_TIFF_INTERNAL_MASK": True, "GDAL_CACHEMAX": 256}


@dataclass
class FetchSummary:
    """What :func:`fetch` wrote and how it got the tiles."""

    path: str
    provider: str
    zoom: int
    crs: str
    width: int
    height: int
    transform: tuple[float, ...]
    ground_resolution_m: float
    tiles_requested: int
    tiles_fetched: int = 0
    tiles_cached: int = 0
    tiles_missing: int = 0
    tiles_failed: int = 0
    masked_pixels: int = 0
    seconds: float = 0.0
    errors: list[str] = field(default_factory=list)

    def line(self) -> str:
        """One summary line for the CLI."""
        return (
            f"{self.path}: {self.width}x{self.height} px, zoom {self.zoom} "
            f"({self.ground_resolution_m:.3f} m/px on the ground), {self.crs}; "
            f"{self.tiles_requested} tiles: {self.tiles_fetched} fetched, {self.tiles_cached} cached, "
            f"{self.tiles_missing} missing, {self.tiles_failed} failed (masked); {self.seconds:.1f} s"
        )

    def to_dict(self) -> dict:
        """A JSON-ready dict."""
        return asdict(self)


def _crop_window(transform: Affine, width: int, height: int, bbox: LngLatBbox) -> Window:
    """Whole pixels of the mosaic that cover ``bbox`` (rounded outward, so no pixel is split)."""
    left, bottom = mercantile.xy(bbox.west, bbox.south)
    right, top = mercantile.xy(bbox.east, bbox.north)
    res, eps = transform.a, 1e-6
    c0 = max(0, math.floor((left - transform.c) / res + eps))
    c1 = min(width, math.ceil((right - transform.c) / res - eps))
    r0 = max(0, math.floor((transform.f - top) / res + eps))
    r1 = min(height, math.ceil((transform.f - bottom) / res - eps))
    return Window(c0, r0, max(1, c1 - c0), max(1, r1 - r0))


def _area_in_mercator(area: BaseGeometry) -> BaseGeometry:
    to_xy = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True)
    return shapely.transform(area, lambda xy: np.column_stack(to_xy.transform(xy[:, 0], xy[:, 1])))


def _write_tiles(
    dst: rasterio.io.DatasetWriter,
    downloader: TileDownloader,
    tiles: list[mercantile.Tile],
    origin: tuple[int, int, int, int, int],
    area_xy: BaseGeometry | None,
    summary: FetchSummary,
    progress: tqdm,
) -> None:
    """Stream every tile into ``dst``.

    ``origin`` is (xmin, ymin, tile_size, col_shift, row_shift): the first tile
    column and row, and the crop offset in pixels of ``dst`` within the mosaic.
    """
    xmin, ymin, ts, col_shift, row_shift = origin
    full_mask = np.full((ts, ts), 255, np.uint8)

    def band_first(result):  # runs in the download threads
        if result.rgb is not None:
            result.rgb = np.ascontiguousarray(np.moveaxis(result.rgb, -1, 0))
        return result

    for result in downloader.iter_results(tiles, prepare=band_first):
        t = result.tile
        c0 = (t.x - xmin) * ts - col_shift
        r0 = (t.y - ymin) * ts - row_shift
        wc0, wr0 = max(c0, 0), max(r0, 0)
        wc1, wr1 = min(c0 + ts, dst.width), min(r0 + ts, dst.height)
        if wc1 <= wc0 or wr1 <= wr0:
            progress.update(1)
            continue
        window = Window(wc0, wr0, wc1 - wc0, wr1 - wr0)
        sl = (slice(wr0 - r0, wr1 - r0), slice(wc0 - c0, wc1 - c0))
        h, w = wr1 - wr0, wc1 - wc0
        if result.rgb is None:
            data, valid = np.zeros((3, h, w), np.uint8), np.zeros((h, w), bool)
        else:
            data = result.rgb[(slice(None), *sl)]
            valid = None if result.valid is None else result.valid[sl]
        if area_xy is not None and (valid is None or valid.any()):
            inside = geometry_mask([area_xy], (h, w), dst.window_transform(window), invert=True)
            valid = inside if valid is None else valid & inside
        if valid is None:  # the common case: a whole, opaque tile
            dst.write(data, window=window)
            dst.write_mask(full_mask[:h, :w], window=window)
        else:
            n_valid = int(valid.sum())
            dst.write(np.where(valid, data, 0).astype(np.uint8), window=window)
            dst.write_mask(valid.view(np.uint8) * np.uint8(255), window=window)
            summary.masked_pixels += h * w - n_valid
        if result.status == "fetched":
            summary.tiles_fetched += 1
        elif result.status == "cached":
            summary.tiles_cached += 1
        elif result.status == "missing":
            summary.tiles_missing += 1
        else:
            summary.tiles_failed += 1
            if len(summary.errors) < 10:
                summary.errors.append(f"{t.z}/{t.x}/{t.y}: {result.error}")
        progress.update(1)


def _copy_blocks(src: rasterio.io.DatasetReader, dst_path: Path, profile: dict) -> None:
    """Copy the RGB bands of ``src`` (a file or a VRT) to a new GeoTIFF block by block, masks included."""
    with rasterio.open(dst_path, "w", **profile) as dst:
        for _, window in dst.block_windows(1):
            dst.write(src.read((1, 2, 3), window=window), window=window)
            dst.write_mask(src.dataset_mask(window=window), window=window)


#: GeoTIFF compression choices. DEFLATE level 1 with the horizontal predictor writes about six
#: times faster than level 6 for a quarter more bytes; JPEG (YCbCr) is the smallest, lossy.
COMPRESSIONS = {
    "deflate": {"compress": "deflate", "predictor": 2, "zlevel": 1},
    "deflate9": {"compress": "deflate", "predictor": 2, "zlevel": 9},
    "zstd": {"compress": "zstd", "predictor": 2, "zstd_level": 3},
    "jpeg": {"compress": "jpeg", "photometric": "ycbcr", "jpeg_quality": 90},
    "none": {"compress": "none"},
}


def check_compression(compress: str) -> str:
    """Return ``compress`` if it names one of :data:`COMPRESSIONS`, else raise InvalidParameter."""
    if compress not in COMPRESSIONS:
        raise InvalidParameter(f"unknown compression {compress!r}: use one of {', '.join(COMPRESSIONS)}")
    return compress


def _tiff_profile(width: int, height: int, crs: CRS, transform: Affine, compress: str = "deflate") -> dict:
    return {
        "driver": "GTiff",
        "width": width,
        "height": height,
        "count": 3,
        "dtype": "uint8",
        "crs": crs,
        "transform": transform,
        "tiled": True,
        "blockxsize": 256,
        "blockysize": 256,
        "photometric": "RGB",
        "BIGTIFF": "IF_SAFER",
        "NUM_THREADS": "ALL_CPUS",
        **COMPRESSIONS[check_compression(compress)],
    }


def fetch(
    provider: str | Provider,
    output: str | Path,
    *,
    bbox: tuple[float, float, float, float] | None = None,
    area: str | Path | BaseGeometry | None = None,
    zoom: int | None = None,
    resolution: float | None = None,
    crs: str | None = None,
    crop: bool = False,
    cog: bool = False,
    compress: str = "deflate",
    max_tiles: int = DEFAULT_MAX_TILES,
    options: DownloadOptions | None = None,
    overwrite: bool = False,
    quiet: bool = True,
    log: Callable[[str], None] | None = None,
) -> FetchSummary:
    """Fetch the tiles over an area and write them as one GeoTIFF.

    Parameters
    ----------
    provider:
        A provider spec (see :func:`geotiles.resolve_provider`) or a :class:`Provider`.
    output:
        Path of the GeoTIFF to write (written to a temporary file, then renamed).
    bbox:
        (west, south, east, north) in degrees (WGS84). Exactly one of ``bbox``
        and ``area`` must be given.
    area:
        An RFC 7946 (Multi)Polygon (file path or shapely geometry, lon/lat):
        pixels whose centre falls outside it are masked.
    zoom, resolution:
        A tile zoom, or ground metres per pixel at the area's centre latitude
        (the coarsest zoom at least as fine is used).
    crs:
        Reproject to this CRS (``"EPSG:32636"``...); the default keeps EPSG:3857.
    crop:
        Cut to the exact bbox (whole pixels) instead of whole tiles.
    cog:
        Write a Cloud Optimized GeoTIFF with overviews.
    compress:
        One of :data:`COMPRESSIONS` (``deflate`` by default; ``jpeg`` is smallest, lossy).
    max_tiles:
        Refuse requests for more tiles than this.

    Returns
    -------
    FetchSummary
    """
    t_start = time.perf_counter()
    out = check_output_path(output, overwrite)
    if (bbox is None) == (area is None):
        raise InvalidParameter("give exactly one of bbox and area")
    geom: BaseGeometry | None = None
    if area is not None:
        geom = area if isinstance(area, BaseGeometry) else read_geojson_area(area)
        box = bbox_of(geom)
    else:
        box = validate_bbox(*bbox)  # type: ignore[misc]
    check_compression(compress)
    prov = provider if isinstance(provider, Provider) else resolve_provider(provider)
    if (zoom is None) == (resolution is None):
        raise InvalidParameter("give exactly one of zoom and resolution")
    centre_lat = 0.5 * (box.south + box.north)
    if zoom is None:
        zoom = zoom_for_resolution(centre_lat, float(resolution), prov.tile_size)  # type: ignore[arg-type]
        if log:
            log(
                f"resolution {resolution} m/px -> zoom {zoom} "
                f"({ground_resolution(centre_lat, zoom, prov.tile_size):.3f} m/px on the ground)"
            )
    zoom = validate_zoom(zoom)
    dst_crs = CRS.from_user_input(crs) if crs else None
    if max_tiles < 1:
        raise InvalidParameter(f"max_tiles must be positive, got {max_tiles}")

    trange = tile_range(box, zoom)
    if trange.count > max_tiles:
        raise TooManyTiles(
            f"{trange.count} tiles asked for at zoom {zoom} ({trange.width} x {trange.height}), "
            f"over the limit of {max_tiles}: use a smaller area or zoom, or raise --max-tiles"
        )
    ts = prov.tile_size
    transform = mosaic_transform(trange, ts)
    width, height = trange.width * ts, trange.height * ts
    col_shift = row_shift = 0
    if crop:
        win = _crop_window(transform, width, height, box)
        col_shift, row_shift = int(win.col_off), int(win.row_off)
        transform = transform @ Affine.translation(col_shift, row_shift)
        width, height = int(win.width), int(win.height)

    summary = FetchSummary(
        path=str(out),
        provider=prov.name,
        zoom=zoom,
        crs="EPSG:3857",
        width=width,
        height=height,
        transform=tuple(transform)[:6],
        ground_resolution_m=ground_resolution(centre_lat, zoom, ts),
        tiles_requested=trange.count,
    )
    downloader = TileDownloader(prov, options)
    area_xy = _area_in_mercator(geom) if geom is not None else None

    temps: list[Path] = []
    try:
        with rasterio.Env(**_GDAL_ENV):
            mosaic = temp_path(out, ".tif")
            temps.append(mosaic)
            with rasterio.open(mosaic, "w", **_tiff_profile(width, height, WEB_MERCATOR, transform, compress)) as dst:
                with tqdm(total=trange.count, disable=quiet, file=sys.stderr, unit="tile", desc="tiles") as bar:
                    _write_tiles(dst, downloader, trange.tiles(), (trange.xmin, trange.ymin, ts, col_shift, row_shift), area_xy, summary, bar)
            current = mosaic
            if dst_crs is not None and dst_crs != WEB_MERCATOR:
                current = _reproject(current, out, dst_crs, resolution, temps, compress)
                with rasterio.open(current) as ds:
                    summary.crs = ds.crs.to_string()
                    summary.width, summary.height = ds.width, ds.height
                    summary.transform = tuple(ds.transform)[:6]
            if cog:
                cog_path = temp_path(out, ".cog.tif")
                temps.append(cog_path)
                cog_opts = {"COMPRESS": "JPEG", "QUALITY": "90"} if compress == "jpeg" else {
                    "COMPRESS": "DEFLATE" if compress.startswith("deflate") else compress.upper(), "PREDICTOR": "2"}
                rasterio.shutil.copy(current, cog_path, driver="COG", BLOCKSIZE="256", OVERVIEW_RESAMPLING="AVERAGE",
                                     BIGTIFF="IF_SAFER", NUM_THREADS="ALL_CPUS", **cog_opts)
                current = cog_path
            os.replace(current, out)
    except BaseException:
        for p in temps:
            p.unlink(missing_ok=True)
        raise
    for p in temps:
        p.unlink(missing_ok=True)
    summary.seconds = time.perf_counter() - t_start
    return summary


def _reproject(src_path: Path, out: Path, dst_crs: CRS, resolution: float | None, temps: list[Path],
               compress: str) -> Path:
    """Warp ``src_path`` to ``dst_crs`` block by block; returns the new temporary file."""
    from rasterio.warp import calculate_default_transform

    with rasterio.open(src_path) as src:
        kwargs = {}
        if resolution is not None and dst_crs.is_projected and dst_crs.linear_units in ("metre", "meter"):
            kwargs["resolution"] = float(resolution)
        transform, width, height = calculate_default_transform(
            src.crs, dst_crs, src.width, src.height, *src.bounds, **kwargs
        )
        with WarpedVRT(
            src, crs=dst_crs, transform=transform, width=width, height=height, resampling=Resampling.bilinear
        ) as vrt:
            warped = temp_path(out, ".warp.tif")
            temps.append(warped)
            _copy_blocks(vrt, warped, _tiff_profile(width, height, dst_crs, transform, compress))
    return warped



def resample_map(src: str | Path, dst: str | Path, m_per_px: float, *, overwrite: bool = False,
                 compress: str = "deflate") -> Path:
    """Resample a district map to ``m_per_px`` true ground metres per pixel (geodesic, at its centre).

    The CRS is kept; the pixel size in CRS units is scaled by target / current ground
    resolution (so a Web Mercator map is not confused with metres). Area-averaged,
    block by block, masks included; written to a temporary file, then renamed.
    """
    from .patches import ground_m_per_px, open_map

    if not m_per_px > 0:
        raise InvalidParameter(f"m_per_px must be > 0, got {m_per_px}")
    out = check_output_path(dst, overwrite)
    with open_map(src) as ds:
        factor = m_per_px / ground_m_per_px(ds)
        width, height = max(1, round(ds.width / factor)), max(1, round(ds.height / factor))
        transform = ds.transform * Affine.scale(ds.width / width, ds.height / height)
        tmp = temp_path(out, ".tif")
        fx, fy = ds.width / width, ds.height / height
        try:
            with rasterio.open(tmp, "w", **_tiff_profile(width, height, ds.crs, transform, compress)) as dst:
                for _, w in dst.block_windows(1):
                    src = Window(w.col_off * fx, w.row_off * fy, w.width * fx, w.height * fy)
                    shape = (int(w.height), int(w.width))
                    dst.write(ds.read((1, 2, 3), window=src, out_shape=(3, *shape), boundless=True,
                                      resampling=Resampling.average), window=w)
                    # a pixel is valid only where all of its source pixels are
                    m = ds.read_masks(1, window=src, out_shape=shape, boundless=True, resampling=Resampling.min)
                    dst.write_mask(m, window=w)
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)
    return out
