"""Provider tiles to a georeferenced GeoTIFF (EPSG:3857, or any CRS by warping), and resampling.

:func:`fetch` runs in steps: :func:`plan_fetch` checks the request and works out the
tiles, the mosaic's exact geotransform and its size; the tiles then stream into the
mosaic block by block as they arrive (no mosaic array is ever held whole, so memory
does not grow with the area); the mosaic is optionally warped to another CRS and
copied to a Cloud Optimized GeoTIFF; the result is renamed over the output.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import mercantile
import numpy as np
import rasterio
import rasterio.shutil
import shapely
from affine import Affine
from rasterio.crs import CRS
from rasterio.enums import Resampling
from rasterio.features import geometry_mask
from rasterio.vrt import WarpedVRT
from rasterio.windows import Window
from shapely.geometry.base import BaseGeometry
from tqdm import tqdm

from .areas import bbox_of, read_geojson_area
from .downloader import DownloadOptions, TileDownloader, TileResult
from .errors import InvalidParameter, TilesFailed, TooManyTiles
from .files import atomic_output, check_output_path, temp_folder
from .geodesy import transformer
from .gtiff import WRITE_ENV, WRITE_THREADS, BlockRowWriter, check_compression, cog_options, rgb_profile
from .maps import DistrictMap
from .providers import Provider, resolve_provider
from .tilemath import (
    LngLatBbox,
    TileRange,
    gsd_m_at,
    mosaic_transform,
    tile_range,
    validate_bbox,
    validate_zoom,
    zoom_for_gsd,
)

#: A request above this many tiles is refused unless ``max_tiles`` is raised.
DEFAULT_MAX_TILES = 20_000
WEB_MERCATOR = CRS.from_epsg(3857)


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
    gsd_m: float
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
            f"({self.gsd_m:.3f} m/px on the ground), {self.crs}; "
            f"{self.tiles_requested} tiles: {self.tiles_fetched} fetched, {self.tiles_cached} cached, "
            f"{self.tiles_missing} missing, {self.tiles_failed} failed (masked); {self.seconds:.1f} s"
        )

    def to_dict(self) -> dict:
        """A JSON-ready dict."""
        return asdict(self)

    def count(self, result: TileResult) -> None:
        """Count one tile's outcome."""
        if result.status == "fetched":
            self.tiles_fetched += 1
        elif result.status == "cached":
            self.tiles_cached += 1
        elif result.status == "missing":
            self.tiles_missing += 1
        else:
            self.tiles_failed += 1
            if len(self.errors) < 10:
                t = result.tile
                self.errors.append(f"{t.z}/{t.x}/{t.y}: {result.error}")


@dataclass(frozen=True)
class FetchPlan:
    """A checked fetch request: which tiles, and the exact grid of the mosaic they make.

    ``transform`` is the mosaic's EPSG:3857 geotransform (after any crop); ``offset_px``
    is (col, row) of the mosaic's corner within the grid of whole tiles.
    """

    provider: Provider
    output: Path
    tiles: TileRange
    bbox: LngLatBbox
    area: BaseGeometry | None
    transform: Affine
    width: int
    height: int
    offset_px: tuple[int, int]
    crs: CRS | None
    gsd_m: float | None
    cog: bool
    compress: str
    max_missing: float = 0.0

    @property
    def zoom(self) -> int:
        return self.tiles.zoom

    @property
    def centre_gsd_m(self) -> float:
        """Ground metres per pixel of the tiles at the area's centre latitude."""
        return gsd_m_at(0.5 * (self.bbox.south + self.bbox.north), self.zoom, self.provider.tile_size)


def _crop_window(transform: Affine, width: int, height: int, bbox: LngLatBbox) -> Window:
    """Whole pixels of the mosaic that cover ``bbox`` (rounded outward, so no pixel is split)."""
    left, bottom = mercantile.xy(bbox.west, bbox.south)
    right, top = mercantile.xy(bbox.east, bbox.north)
    step, eps = transform.a, 1e-6
    c0 = max(0, math.floor((left - transform.c) / step + eps))
    c1 = min(width, math.ceil((right - transform.c) / step - eps))
    r0 = max(0, math.floor((transform.f - top) / step + eps))
    r1 = min(height, math.ceil((transform.f - bottom) / step - eps))
    return Window(c0, r0, max(1, c1 - c0), max(1, r1 - r0))


def plan_fetch(
    provider: str | Provider, output: str | Path, *, bbox: tuple[float, float, float, float] | None = None,
    area: str | Path | BaseGeometry | None = None, zoom: int | None = None, gsd_m: float | None = None,
    crs: str | None = None, crop: bool = False, cog: bool = False, compress: str = "deflate",
    max_tiles: int = DEFAULT_MAX_TILES, overwrite: bool = False, max_missing: float = 0.0,
) -> FetchPlan:
    """Check a fetch request (see :func:`fetch`) and work out its tiles and mosaic grid."""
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
    if (zoom is None) == (gsd_m is None):
        raise InvalidParameter("give exactly one of zoom and gsd_m (a resolution)")
    if zoom is None:
        zoom = zoom_for_gsd(0.5 * (box.south + box.north), float(gsd_m), prov.tile_size)  # type: ignore[arg-type]
    zoom = validate_zoom(zoom)
    if max_tiles < 1:
        raise InvalidParameter(f"max_tiles must be positive, got {max_tiles}")
    if not 0.0 <= max_missing <= 1.0:
        raise InvalidParameter(f"max_missing is a fraction of the tiles, 0 to 1, got {max_missing}")
    out_crs = _parse_crs(crs) if crs else None
    trange = tile_range(box, zoom)
    if trange.count > max_tiles:
        raise TooManyTiles(
            f"{trange.count} tiles asked for at zoom {zoom} ({trange.width} x {trange.height}), "
            f"over the limit of {max_tiles}: use a smaller area or zoom, or raise --max-tiles"
        )
    ts = prov.tile_size
    transform = mosaic_transform(trange, ts)
    width, height = trange.width * ts, trange.height * ts
    offset = (0, 0)
    if crop:
        win = _crop_window(transform, width, height, box)
        offset = (int(win.col_off), int(win.row_off))
        transform = transform @ Affine.translation(*offset)
        width, height = int(win.width), int(win.height)
    return FetchPlan(prov, out, trange, box, geom, transform, width, height, offset, out_crs, gsd_m, cog, compress,
                     max_missing)


def _parse_crs(crs: str) -> CRS:
    from rasterio.errors import CRSError

    try:
        out = CRS.from_user_input(crs)
    except (CRSError, ValueError, TypeError) as exc:
        raise InvalidParameter(f"unknown CRS {crs!r}: give an EPSG code such as EPSG:32636 ({exc})") from None
    if not (out.is_projected or out.is_geographic):
        raise InvalidParameter(f"CRS {crs!r} is neither projected nor geographic")
    return out


def fetch(
    provider: str | Provider,
    output: str | Path,
    *,
    bbox: tuple[float, float, float, float] | None = None,
    area: str | Path | BaseGeometry | None = None,
    zoom: int | None = None,
    gsd_m: float | None = None,
    crs: str | None = None,
    crop: bool = False,
    cog: bool = False,
    compress: str = "deflate",
    max_tiles: int = DEFAULT_MAX_TILES,
    max_missing: float = 0.0,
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
    zoom, gsd_m:
        A tile zoom, or ground metres per pixel at the area's centre latitude
        (the coarsest zoom at least as fine is used).
    crs:
        Reproject to this CRS (``"EPSG:32636"``...); the default keeps EPSG:3857.
    crop:
        Cut to the exact bbox (whole pixels) instead of whole tiles.
    cog:
        Write a Cloud Optimized GeoTIFF with overviews.
    compress:
        One of :data:`geotiles.gtiff.COMPRESSIONS` (``deflate`` by default; ``jpeg`` is smallest, lossy).
    max_tiles:
        Refuse requests for more tiles than this.
    max_missing:
        The fraction of tiles that may fail for good (after the retries) and be masked; above
        it :class:`~geotiles.errors.TilesFailed` is raised and ``output`` is left as it was.
        Tiles the server says it has not (404, 204) are masked gaps, never failures.

    Returns
    -------
    FetchSummary
    """
    t_start = time.perf_counter()
    plan = plan_fetch(provider, output, bbox=bbox, area=area, zoom=zoom, gsd_m=gsd_m, crs=crs, crop=crop,
                      cog=cog, compress=compress, max_tiles=max_tiles, overwrite=overwrite,
                      max_missing=max_missing)
    if log and gsd_m is not None:
        log(f"resolution {gsd_m} m/px -> zoom {plan.zoom} ({plan.centre_gsd_m:.3f} m/px on the ground)")
    summary = _summary_of(plan)

    def mosaic(path: Path) -> None:
        with tqdm(total=plan.tiles.count, disable=quiet, file=sys.stderr, unit="tile", desc="tiles") as bar:
            _write_mosaic(plan, TileDownloader(plan.provider, options), path, summary, bar)

    _finish(plan, summary, mosaic)
    summary.seconds = time.perf_counter() - t_start
    return summary


def _summary_of(plan: FetchPlan) -> FetchSummary:
    return FetchSummary(path=str(plan.output), provider=plan.provider.name, zoom=plan.zoom, crs="EPSG:3857",
                        width=plan.width, height=plan.height, transform=tuple(plan.transform)[:6],
                        gsd_m=plan.centre_gsd_m, tiles_requested=plan.tiles.count)


def _finish(plan: FetchPlan, summary: FetchSummary, mosaic: Callable[[Path], None]) -> None:
    """Write the plan's output atomically: ``mosaic(path)`` writes the EPSG:3857 mosaic (and counts
    into ``summary``), then failures are checked and the mosaic warped and made a COG as asked."""
    warp = plan.crs is not None and plan.crs != WEB_MERCATOR
    # RGB and the mask, at least: a compressed map may take a quarter, a warp or COG twice it
    least = plan.width * plan.height * 4 // (1 if plan.compress == "none" else 4)
    with rasterio.Env(**WRITE_ENV), atomic_output(plan.output, needed_bytes=least) as final, \
            temp_folder(plan.output) as scratch:
        last = final if not (warp or plan.cog) else Path(scratch) / "mosaic.tif"
        mosaic(last)
        _check_failures(summary, plan.max_missing)
        if warp:
            dst = final if not plan.cog else Path(scratch) / "warped.tif"
            _reproject(last, dst, plan.crs, plan.gsd_m, plan.compress)  # type: ignore[arg-type]
            last = dst
            with rasterio.open(last) as ds:
                summary.crs = ds.crs.to_string()
                summary.width, summary.height = ds.width, ds.height
                summary.transform = tuple(ds.transform)[:6]
        if plan.cog:
            rasterio.shutil.copy(last, final, driver="COG", BLOCKSIZE="256", OVERVIEW_RESAMPLING="AVERAGE",
                                 BIGTIFF="IF_SAFER", NUM_THREADS=WRITE_THREADS, **cog_options(plan.compress))


# -- in bands, for a cluster: each band of tile rows fetched on its own, one writer merges them --

def fetch_bands(plan: FetchPlan, tile_rows: int = 4) -> list[tuple[int, int]]:
    """The plan's tile rows cut into bands of ``tile_rows``: (first, last + 1) tile ``y`` of each."""
    if tile_rows < 1:
        raise InvalidParameter(f"tile_rows must be >= 1, got {tile_rows}")
    t = plan.tiles
    return [(y, min(y + tile_rows, t.ymax + 1)) for y in range(t.ymin, t.ymax + 1, tile_rows)]


def band_plan(plan: FetchPlan, band: tuple[int, int]) -> tuple[FetchPlan, int]:
    """The plan of tile rows ``band`` (first, last + 1) alone, and the mosaic row where it starts."""
    t, ts = plan.tiles, plan.provider.tile_size
    y0, y1 = band
    if not t.ymin <= y0 < y1 <= t.ymax + 1:
        raise InvalidParameter(f"tile rows {band} are outside the plan's {t.ymin}-{t.ymax}")
    col_shift, row_shift = plan.offset_px
    r0 = max(0, (y0 - t.ymin) * ts - row_shift)
    r1 = min(plan.height, (y1 - t.ymin) * ts - row_shift)
    sub = replace(plan, tiles=TileRange(t.zoom, t.xmin, y0, t.xmax, y1 - 1),
                  transform=plan.transform @ Affine.translation(0, r0), height=max(0, r1 - r0),
                  offset_px=(col_shift, r0 - (y0 - t.ymin) * ts + row_shift), crs=None, cog=False)
    return sub, r0


def fetch_band(plan: FetchPlan, band: tuple[int, int], part: str | Path,
               options: DownloadOptions | None = None) -> FetchSummary:
    """Fetch the tiles of one band (:func:`fetch_bands`) into the GeoTIFF ``part`` (EPSG:3857,
    pixels and mask, written atomically); returns its tile counts for :func:`merge_bands`."""
    sub, _ = band_plan(plan, band)
    summary = _summary_of(sub)
    if sub.height < 1:
        return summary
    with rasterio.Env(**WRITE_ENV), atomic_output(part) as tmp:
        with tqdm(disable=True) as bar:
            _write_mosaic(sub, TileDownloader(sub.provider, options), tmp, summary, bar)
    return summary


def merge_bands(plan: FetchPlan, bands: list[tuple[int, int]], parts: list[Path],
                summaries: list[FetchSummary]) -> FetchSummary:
    """Write the plan's output from the band GeoTIFFs of :func:`fetch_band` (one writer): the same
    pixels and mask as :func:`fetch`, then the same checks, warp and COG."""
    t0 = time.perf_counter()
    summary = _summary_of(plan)
    for s in summaries:
        for key in ("tiles_fetched", "tiles_cached", "tiles_missing", "tiles_failed", "masked_pixels"):
            setattr(summary, key, getattr(summary, key) + getattr(s, key))
        summary.errors.extend(s.errors[:10 - len(summary.errors)])

    def mosaic(path: Path) -> None:
        profile = rgb_profile(plan.width, plan.height, WEB_MERCATOR, plan.transform, plan.compress)
        with rasterio.open(path, "w", **profile) as dst:
            rows = BlockRowWriter(dst)
            for band, part in zip(bands, parts):
                sub, r0 = band_plan(plan, band)
                if sub.height < 1:
                    continue
                with rasterio.open(part) as src:
                    for row in range(0, src.height, 256):
                        w = Window(0, row, src.width, min(256, src.height - row))
                        rows.write_above(r0 + row)
                        rows.put(src.read((1, 2, 3), window=w), src.dataset_mask(window=w), r0 + row, 0)
            rows.close()

    _finish(plan, summary, mosaic)
    summary.seconds = time.perf_counter() - t0
    return summary


def _check_failures(summary: FetchSummary, max_missing: float) -> None:
    """Refuse to write a map whose failed tiles are more than ``max_missing`` of all, or (unless
    ``max_missing`` is 1, ``--allow-missing``) a map with no tile of data at all: every tile
    missing (404, 204, empty) or failed is a wrong area, zoom or provider, not a map."""
    failed, total = summary.tiles_failed, summary.tiles_requested
    if failed and failed > max_missing * total:
        why = summary.errors[0] if summary.errors else "unknown"
        raise TilesFailed(
            f"{failed} of {total} tiles failed after the retries (first: {why}); the output was not written: "
            "retry later, raise --retries, or accept gaps with --allow-missing / --max-missing FRACTION")
    if summary.tiles_fetched + summary.tiles_cached == 0 and max_missing < 1.0:
        raise TilesFailed(
            f"none of the {total} tiles holds data ({summary.tiles_missing} missing, {failed} failed): the output "
            "was not written (check the area, zoom and provider; --allow-missing writes an empty map)")


def _area_in_mercator(area: BaseGeometry) -> BaseGeometry:
    to_xy = transformer("EPSG:4326", "EPSG:3857")
    return shapely.transform(area, lambda xy: np.column_stack(to_xy.transform(xy[:, 0], xy[:, 1])))


def _write_mosaic(plan: FetchPlan, downloader: TileDownloader, path: Path, summary: FetchSummary,
                  progress: tqdm) -> None:
    """Stream every tile of the plan into a new GeoTIFF at ``path`` (pixels and mask)."""
    ts = plan.provider.tile_size
    full_mask = np.full((ts, ts), 255, np.uint8)
    area_xy = _area_in_mercator(plan.area) if plan.area is not None else None
    col_shift, row_shift = plan.offset_px

    def band_first(result: TileResult) -> TileResult:  # runs in the download threads
        if result.rgb is not None:
            result.rgb = np.ascontiguousarray(np.moveaxis(result.rgb, -1, 0))
        return result

    profile = rgb_profile(plan.width, plan.height, WEB_MERCATOR, plan.transform, plan.compress)
    with rasterio.open(path, "w", **profile) as dst:
        rows = BlockRowWriter(dst)
        for result in downloader.iter_results(plan.tiles.tiles(), prepare=band_first):
            t = result.tile
            c0 = (t.x - plan.tiles.xmin) * ts - col_shift
            r0 = (t.y - plan.tiles.ymin) * ts - row_shift
            wc0, wr0 = max(c0, 0), max(r0, 0)
            wc1, wr1 = min(c0 + ts, dst.width), min(r0 + ts, dst.height)
            progress.update(1)
            if wc1 <= wc0 or wr1 <= wr0:
                continue
            rows.write_above(wr0)  # tiles come row by row: the rows of blocks above this one are done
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
                rows.put(data, full_mask[:h, :w], wr0, wc0)
            else:
                rows.put(np.where(valid, data, 0).astype(np.uint8), valid.view(np.uint8) * np.uint8(255), wr0, wc0)
                summary.masked_pixels += h * w - int(valid.sum())
            summary.count(result)
        rows.close()


def _copy_blocks(src: rasterio.io.DatasetReader, dst_path: Path, profile: dict) -> None:
    """Copy the RGB bands of ``src`` (a file or a VRT) to a new GeoTIFF block by block, masks included."""
    with rasterio.open(dst_path, "w", **profile) as dst:
        for _, window in dst.block_windows(1):
            dst.write(src.read((1, 2, 3), window=window), window=window)
            dst.write_mask(src.dataset_mask(window=window), window=window)


def _reproject(src_path: Path, dst_path: Path, dst_crs: CRS, gsd_m: float | None, compress: str) -> None:
    """Warp ``src_path`` to ``dst_crs`` block by block into ``dst_path``; a projected CRS in metres
    gets pixels of ``gsd_m`` metres when given."""
    from rasterio.warp import calculate_default_transform

    with rasterio.open(src_path) as src:
        kwargs = {}
        if gsd_m is not None and dst_crs.is_projected and dst_crs.linear_units in ("metre", "meter"):
            kwargs["resolution"] = float(gsd_m)
        transform, width, height = calculate_default_transform(
            src.crs, dst_crs, src.width, src.height, *src.bounds, **kwargs
        )
        with WarpedVRT(
            src, crs=dst_crs, transform=transform, width=width, height=height, resampling=Resampling.bilinear
        ) as vrt:
            _copy_blocks(vrt, dst_path, rgb_profile(width, height, dst_crs, transform, compress))


def resample_map(src: str | Path, dst: str | Path, gsd_m: float, *, overwrite: bool = False,
                 compress: str = "deflate") -> Path:
    """Resample a district map to ``gsd_m`` true ground metres per pixel (geodesic, at its centre).

    The CRS is kept; the pixel size in CRS units is scaled by target / current ground
    resolution (so a Web Mercator map is not confused with metres). Area-averaged,
    block by block; an output pixel is valid only where all of its source pixels are.
    """
    if not gsd_m > 0:
        raise InvalidParameter(f"gsd_m must be > 0, got {gsd_m}")
    out = check_output_path(dst, overwrite)
    with DistrictMap(src) as m:
        factor = gsd_m / m.gsd_m
        width, height = max(1, round(m.width / factor)), max(1, round(m.height / factor))
        fx, fy = m.width / width, m.height / height
        transform = m.transform @ Affine.scale(fx, fy)
        with rasterio.Env(**WRITE_ENV), atomic_output(out) as tmp:
            with rasterio.open(tmp, "w", **rgb_profile(width, height, m.crs, transform, compress)) as ds:
                for _, w in ds.block_windows(1):
                    window = Window(w.col_off * fx, w.row_off * fy, w.width * fx, w.height * fy)
                    rgb, valid = m.read(window, (int(w.height), int(w.width)), strict_mask=True)
                    ds.write(rgb, window=w)
                    ds.write_mask(valid.view(np.uint8) * np.uint8(255), window=w)
    return out
