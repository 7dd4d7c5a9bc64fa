"""District maps: one context-managed reader of a georeferenced RGB GeoTIFF.

Every stage that reads a district map (patches, feature stores, refinement, the
evaluation, the demo) reads it through :class:`DistrictMap`, in the spirit of
rio-tiler's ``Reader``: it opens and validates the file, knows its ground metres
per pixel, reads any window (also one reaching past the edges, at any output size)
as RGB plus a validity mask, turns pixel positions into map x/y and lon/lat, and
makes thumbnails.

Validity is the same whatever kind of GeoTIFF holds the map (:data:`MASK_KINDS`):
an internal mask band, an alpha band, a nodata value (a pixel is invalid only where
all three bands hold it), or no mask at all (every pixel inside the map is valid).
Pixels outside the map are always invalid. Masks are never read through rasterio's
``boundless`` path, which returns 1 rather than 255 for valid pixels of a map without
a mask (it goes through a VRT).

Maps of 8-bit bands are read as they are. Deeper maps are scaled to 8 bits once for the
whole map, so every window of it agrees: 16- and 32-bit integers by a per-band linear
stretch from the 0.5th to the 99.5th percentile of the valid pixels (taken from an
overview, :data:`STRETCH_PERCENTILES`), floats holding reflectances 0-1 times 255, floats
already within 0-255 as they are; any other float range, and other sample types, are
refused with an error that says how to convert the map.

Pixel positions are (col, row) in map pixels with the corner convention of the
geotransform: pixel (0, 0)'s upper-left corner is at ``transform @ (0, 0)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
import rasterio.windows
from affine import Affine
from rasterio.enums import MaskFlags, Resampling
from rasterio.windows import Window

from .errors import RasterError, first_line
from .files import printable
from .geodesy import from_lonlat, pixel_gsd_m, pixel_steps_m, polygon, to_lonlat, utm_epsg
from .imaging import check_size

#: The GeoTIFF tag of a halo map holding the district's own map within it (see :mod:`geotiles.halo`).
DISTRICT_WINDOW_TAG = "DUS_DISTRICT_WINDOW"
#: How a GeoTIFF marks its invalid pixels.
MASK_KINDS = ("none", "nodata", "alpha", "internal")
RGB = (1, 2, 3)
_EPS = 1e-6
#: Map rows read at once when a whole-map mask is summarised, so memory stays bounded.
_BAND_ROWS = 1024
#: The percentiles of the valid pixels a deeper-than-8-bit integer band is stretched between.
STRETCH_PERCENTILES = (0.5, 99.5)
#: How far a map's pixels may be from square on the ground (the longer of their geodesic column and
#: row steps over the shorter) for windows cut square in pixels to be square in metres, as the
#: stores and the searches take them.
MAX_PIXEL_ASPECT = 1.02
#: The longest side of the overview the stretch is computed from.
_STATS_PX = 1024
_INT_TYPES = ("uint16", "int16", "uint32", "int32")
_FLOAT_TYPES = ("float32", "float64")


@dataclass(frozen=True)
class Georef:
    """Where the pixels of a raster grid lie: pixel positions (col, row) to map x/y and lon/lat.

    The one implementation every stage uses, for a district map (:attr:`DistrictMap.georef`),
    a feature store's map, and a georeferenced query image.
    """

    crs: Any
    transform: Affine

    def xy(self, col, row) -> tuple[np.ndarray, np.ndarray]:
        """Map-CRS coordinates of pixel positions (col, row), element-wise."""
        x, y = self.transform @ (np.asarray(col, np.float64), np.asarray(row, np.float64))
        return np.asarray(x), np.asarray(y)

    def lonlat(self, col, row) -> tuple[np.ndarray, np.ndarray]:
        """(lon, lat) degrees of pixel positions (col, row), element-wise."""
        return to_lonlat(self.crs, *self.xy(col, row))

    def px(self, lon: float, lat: float) -> tuple[float, float]:
        """Pixel position (col, row) of (lon, lat) degrees: the inverse of :meth:`lonlat`."""
        x, y = from_lonlat(self.crs, lon, lat)
        col, row = ~self.transform @ (float(x), float(y))
        return float(col), float(row)

    def window_centre(self, col, row, size: float) -> tuple[np.ndarray, np.ndarray]:
        """Map-CRS centre of square windows of ``size`` px at upper-left (col, row)."""
        return self.xy(np.asarray(col, np.float64) + size / 2, np.asarray(row, np.float64) + size / 2)

    def window_transform(self, window: Window) -> Affine:
        """The geotransform of a window (its upper-left pixel at the window's corner)."""
        return rasterio.windows.transform(window, self.transform)

    def gsd_m(self, col: float, row: float) -> float:
        """True ground metres per pixel at pixel (col, row) (geodesic, WGS84)."""
        return pixel_gsd_m(self.crs, self.transform, col, row)

    def footprint(self, col: float, row: float, size_px: float, heading_deg: float = 0.0,
                  points_per_side: int = 4) -> dict:
        """The ground polygon (GeoJSON, lon/lat) of a square window of ``size_px`` at upper-left
        (col, row), turned by ``heading_deg`` about its centre; edges densified so it stays true
        after projection."""
        t = np.linspace(0, 1, points_per_side, endpoint=False)
        unit = np.concatenate([np.stack([t, np.zeros_like(t)], 1), np.stack([np.ones_like(t), t], 1),
                               np.stack([1 - t, np.ones_like(t)], 1), np.stack([np.zeros_like(t), 1 - t], 1)])
        a = np.radians(heading_deg)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        pts = (unit - 0.5) @ rot.T * size_px + [col + size_px / 2, row + size_px / 2]
        return polygon(*self.lonlat(pts[:, 0], pts[:, 1]))


def default_district_name(path: str | Path) -> str:
    """A catalog map ``<slug>/reference.tif`` is named by its folder; any other by its file stem."""
    path = Path(path)
    return path.parent.name if path.stem in ("reference", "query") else path.stem


class DistrictMap:
    """A georeferenced RGB district map opened for reading (a context manager).

    Parameters
    ----------
    path:
        A GeoTIFF (or any raster GDAL reads) with a CRS, a geotransform and at least three
        bands (the first three are red, green, blue).

    Raises
    ------
    RasterError
        If the file is missing, unreadable, not georeferenced, or has fewer than three bands.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RasterError(f"no such map: {self.path}")
        try:
            ds = rasterio.open(self.path)
        except UnicodeEncodeError:  # GDAL takes UTF-8 names only
            raise RasterError(f"{printable(self.path)}: the file name is not UTF-8, which GDAL cannot open: rename "
                              "it") from None
        except rasterio.errors.RasterioIOError as exc:
            raise RasterError(f"cannot read {self.path} as a raster (corrupt or not a GeoTIFF): "
                              f"{first_line(exc)}") from exc
        if ds.crs is None or ds.transform == Affine.identity():
            ds.close()
            raise RasterError(f"{self.path} has no georeferencing: a CRS and a geotransform are required")
        if ds.count < 3:
            ds.close()
            raise RasterError(f"{self.path} has {ds.count} band(s): RGB maps are required")
        if ds.width < 2 or ds.height < 2:
            ds.close()
            raise RasterError(f"{self.path} is {ds.width}x{ds.height} px: too small to be a map")
        try:
            check_size(ds.width, ds.height, str(self.path))
        except RasterError:
            ds.close()
            raise
        self.dtype: str = ds.dtypes[0]
        if self.dtype != "uint8" and self.dtype not in _INT_TYPES + _FLOAT_TYPES:
            ds.close()
            raise RasterError(f"{self.path} has {self.dtype} samples: convert it to 8-bit RGB "
                              "(gdal_translate -ot Byte -scale IN OUT)")
        self._ds = ds
        self.crs = ds.crs
        self.transform: Affine = ds.transform
        self.georef = Georef(ds.crs, ds.transform)
        self.width: int = ds.width
        self.height: int = ds.height
        flags = set(ds.mask_flag_enums[0])
        if MaskFlags.alpha in flags:
            self.mask_kind = "alpha"
        elif MaskFlags.per_dataset in flags:
            self.mask_kind = "internal"
        elif MaskFlags.nodata in flags:
            self.mask_kind = "nodata"
        else:
            self.mask_kind = "none"
        #: per band (offset, gain) taking samples to 0-255, or None for 8-bit maps
        self.scaling: np.ndarray | None = None
        if self.dtype != "uint8":
            try:
                self.scaling = self._scaling()
            except BaseException:
                ds.close()
                raise

    def _scaling(self) -> np.ndarray:
        """(3, 2) offset and gain per band taking this map's samples to 0-255 (see the module)."""
        k = max(self.width, self.height) / _STATS_PX
        shape = (max(1, round(self.height / max(k, 1))), max(1, round(self.width / max(k, 1))))
        with self._reading():
            data = self._ds.read(RGB, out_shape=(3, *shape), resampling=Resampling.nearest).astype(np.float64)
        valid = self._mask(Window(0, 0, self.width, self.height), shape) & np.isfinite(data).all(axis=0)
        if not valid.any():
            raise RasterError(f"{self.path} holds no valid pixel")
        v = data[:, valid]
        if self.dtype in _FLOAT_TYPES:
            lo, hi = float(v.min()), float(v.max())
            if lo >= 0 and hi <= 1.0:
                return np.tile([0.0, 255.0], (3, 1))
            if lo >= 0 and hi <= 255.0:
                return np.tile([0.0, 1.0], (3, 1))
            raise RasterError(f"{self.path} holds floats from {lo:g} to {hi:g}, neither reflectances (0-1) nor "
                              "8-bit levels (0-255): scale it to 8-bit RGB (gdal_translate -ot Byte -scale IN OUT)")
        lo, hi = np.percentile(v, STRETCH_PERCENTILES, axis=1)
        gain = 255.0 / np.maximum(hi - lo, 1e-9)
        return np.stack([lo, gain], axis=1)

    def _to_8bit(self, data: np.ndarray) -> np.ndarray:
        if self.scaling is None:
            return data
        lo, gain = self.scaling[:, 0, None, None], self.scaling[:, 1, None, None]
        out = (np.nan_to_num(data.astype(np.float64), nan=0.0) - lo) * gain
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    # -- context ----------------------------------------------------------------
    def close(self) -> None:
        self._ds.close()

    @property
    def closed(self) -> bool:
        return self._ds.closed

    def __enter__(self) -> DistrictMap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"DistrictMap({str(self.path)!r}, {self.width}x{self.height} px, {self.gsd_m:.3f} m/px, mask {self.mask_kind})"

    # -- geometry -----------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) in pixels."""
        return self.height, self.width

    @property
    def bounds(self):
        """(left, bottom, right, top) in the map's CRS."""
        return self._ds.bounds

    @property
    def district_name(self) -> str:
        """The district this map shows, by default (see :func:`default_district_name`)."""
        return default_district_name(self.path)

    @cached_property
    def district_window(self) -> tuple[int, int, int, int] | None:
        """(col, row, width, height) px of the district's own map within this one, for a map with
        a halo of its neighbours' pixels (:func:`geotiles.halo.write_halo`); None for a plain map."""
        text = self._ds.tags().get(DISTRICT_WINDOW_TAG)
        if text is None:
            return None
        try:
            col, row, width, height = (int(v) for v in text.split())
        except ValueError:
            raise RasterError(f"{self.path} has a malformed {DISTRICT_WINDOW_TAG} tag {text!r}") from None
        return col, row, width, height

    @cached_property
    def gsd_m(self) -> float:
        """True ground metres per pixel at the map's centre (geodesic, WGS84)."""
        return self.georef.gsd_m(self.width / 2, self.height / 2)

    def check_square_pixels(self, role: str) -> None:
        """A :class:`RasterError` where the map's pixels are not square on the ground at its centre
        (more than :data:`MAX_PIXEL_ASPECT`; a map in degrees away from the equator: in EPSG:4326
        a pixel is cos(latitude) as wide as it is tall), saying how to reproject it; ``role``
        names the map in the message."""
        ew, ns = pixel_steps_m(self.crs, self.transform, self.width / 2, self.height / 2)
        if max(ew, ns) / min(ew, ns) > MAX_PIXEL_ASPECT:
            lon, lat = (float(v) for v in self.lonlat(self.width / 2, self.height / 2))
            name = printable(self.path.name)
            raise RasterError(
                f"the {role} map {name} has pixels {ew:.2f} m wide and {ns:.2f} m tall on the ground ({self.crs}): "
                f"windows cut from it would not be square; reproject it first, e.g. "
                f"gdalwarp -t_srs EPSG:{utm_epsg(lon, lat)} -r bilinear {name} {Path(name).stem}-utm.tif")

    def check_readable(self) -> None:
        """Decode the map's first and last blocks: a truncated or damaged file fails here, at once,
        not stages later (a :class:`RasterError`)."""
        bw, bh = self._ds.block_shapes[0][1], self._ds.block_shapes[0][0]
        w, h = min(bw, self.width), min(bh, self.height)
        for col, row in ((0, 0), (self.width - w, self.height - h)):
            try:
                self._ds.read(1, window=rasterio.windows.Window(col, row, w, h))
            except rasterio.errors.RasterioError as exc:
                raise RasterError(f"{printable(self.path)} is truncated or damaged: {first_line(exc)}") from None

    def outline(self, points_per_side: int = 8) -> dict:
        """The map's extent as a GeoJSON Polygon (lon/lat), edges densified."""
        t = np.linspace(0.0, 1.0, points_per_side, endpoint=False)
        w, h = self.width, self.height
        cols = np.concatenate([t * w, np.full_like(t, w), (1 - t) * w, np.zeros_like(t)])
        rows = np.concatenate([np.zeros_like(t), t * h, np.full_like(t, h), (1 - t) * h])
        return polygon(*self.lonlat(cols, rows))

    # pixel positions to coordinates: see :class:`Georef`
    def xy(self, col, row) -> tuple[np.ndarray, np.ndarray]:
        return self.georef.xy(col, row)

    def lonlat(self, col, row) -> tuple[np.ndarray, np.ndarray]:
        return self.georef.lonlat(col, row)

    def window_centre(self, col, row, size: float) -> tuple[np.ndarray, np.ndarray]:
        return self.georef.window_centre(col, row, size)

    def window_transform(self, window: Window) -> Affine:
        return self.georef.window_transform(window)

    # -- pixels -------------------------------------------------------------------
    def _inside(self, w: Window, out_h: int, out_w: int) -> tuple[Window, slice, slice] | None:
        """The part of ``w`` inside the map that maps to whole output pixels, and those pixels."""
        sy, sx = w.height / out_h, w.width / out_w  # map px per output px

        def span(off: float, step: float, n: int, size: int) -> tuple[int, int]:
            lo = max(0, math.ceil((0 - off) / step - _EPS))
            hi = min(n, math.floor((size - off) / step + _EPS))
            return lo, hi

        r0, r1 = span(w.row_off, sy, out_h, self.height)
        c0, c1 = span(w.col_off, sx, out_w, self.width)
        if r1 <= r0 or c1 <= c0:
            return None
        src = Window(w.col_off + c0 * sx, w.row_off + r0 * sy, (c1 - c0) * sx, (r1 - r0) * sy)
        return src, slice(r0, r1), slice(c0, c1)

    @contextmanager
    def _reading(self) -> Iterator[None]:
        try:
            yield
        except rasterio.errors.RasterioError as exc:
            raise RasterError(f"cannot read {self.path} (corrupt or truncated?): {first_line(exc)}") from exc

    def _mask(self, src: Window, shape: tuple[int, int], strict: bool = False) -> np.ndarray:
        """Validity of ``src`` resampled to ``shape``: an output pixel is valid where its nearest
        source pixel is, or, ``strict``, only where all its source pixels are."""
        if self.mask_kind == "none":
            return np.ones(shape, bool)
        # GDAL reads no "min" resampling: an area average of 0/255 is 255 only where all are valid
        resampling, threshold = (Resampling.average, 254) if strict else (Resampling.nearest, 0)
        with self._reading():
            if self.mask_kind == "nodata":  # invalid only where every band holds the nodata value
                m = self._ds.read_masks(RGB, window=src, out_shape=(3, *shape), resampling=resampling)
                return (m > threshold).any(axis=0)
            return self._ds.read_masks(1, window=src, out_shape=shape, resampling=resampling) > threshold

    def read(self, window: Window | None = None, out_shape: tuple[int, int] | None = None, *,
             resampling: Resampling = Resampling.average, strict_mask: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """RGB and validity of a window of the map, resampled to ``out_shape``.

        Parameters
        ----------
        window:
            Map pixels (fractional offsets and sizes allowed); it may reach past the map's
            edges, where pixels come back black and invalid. Default: the whole map.
        out_shape:
            (height, width) of the output; default the window's size.
        resampling:
            How the image is resampled.
        strict_mask:
            An output pixel is valid only where all of its source pixels are (else: where its
            nearest source pixel is).

        Returns
        -------
        rgb : ndarray, uint8, (3, height, width)
        valid : ndarray, bool, (height, width)
        """
        w = window if window is not None else Window(0, 0, self.width, self.height)
        out_h, out_w = out_shape or (max(1, int(round(w.height))), max(1, int(round(w.width))))
        rgb = np.zeros((3, out_h, out_w), np.uint8)
        valid = np.zeros((out_h, out_w), bool)
        part = self._inside(w, out_h, out_w)
        if part is None:
            return rgb, valid
        src, rows, cols = part
        shape = (rows.stop - rows.start, cols.stop - cols.start)
        with self._reading():
            rgb[:, rows, cols] = self._to_8bit(self._ds.read(RGB, window=src, out_shape=(3, *shape),
                                                             resampling=resampling))
        valid[rows, cols] = self._mask(src, shape, strict_mask)
        return rgb, valid

    def valid_mask(self) -> np.ndarray:
        """Validity (height, width) bool of every pixel of the map."""
        out = np.ones(self.shape, bool)
        if self.mask_kind == "none":
            return out
        for r0 in range(0, self.height, _BAND_ROWS):
            w = Window(0, r0, self.width, min(_BAND_ROWS, self.height - r0))
            out[r0:r0 + int(w.height)] = self._mask(w, (int(w.height), self.width))
        return out

    def valid_share(self, cell_px: float, rows: int, cols: int) -> np.ndarray:
        """Share of valid pixels (rows, cols) float32 in each cell of a grid of ``cell_px`` map px
        from the map's origin (cell (i, j) covers px [i, i + 1) * cell_px down, [j, j + 1) across;
        its edges are rounded to whole pixels). Cells or parts past the map count as invalid."""
        out = np.zeros((rows, cols), np.float32)
        edges_c = np.round(np.arange(cols + 1) * cell_px).astype(np.int64)
        edges_r = np.round(np.arange(rows + 1) * cell_px).astype(np.int64)
        band_cells = max(1, int(_BAND_ROWS // cell_px))
        for i0 in range(0, rows, band_cells):
            i1 = min(rows, i0 + band_cells)
            r0, r1 = int(edges_r[i0]), int(edges_r[i1])
            ok = np.zeros((r1 - r0, int(edges_c[-1])), bool)
            h, w = min(r1, self.height) - r0, min(int(edges_c[-1]), self.width)
            if h > 0 and w > 0:
                ok[:h, :w] = (np.ones((h, w), bool) if self.mask_kind == "none"
                              else self._mask(Window(0, r0, w, h), (h, w)))
            sat = np.zeros((ok.shape[0] + 1, ok.shape[1] + 1), np.int32)
            sat[1:, 1:] = ok.cumsum(0, dtype=np.int32).cumsum(1, dtype=np.int32)
            ra, rb = edges_r[i0:i1] - r0, edges_r[i0 + 1:i1 + 1] - r0
            ca, cb = edges_c[:-1], edges_c[1:]
            count = (sat[rb][:, cb] - sat[ra][:, cb] - sat[rb][:, ca] + sat[ra][:, ca]).astype(np.float64)
            area = np.outer(rb - ra, cb - ca).astype(np.float64)
            out[i0:i1] = count / np.maximum(area, 1)
        return out

    def windows(self, positions: np.ndarray, size: int,
                out_size: int | None = None) -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
        """Each square window of ``size`` px at upper-left (row, col) ``positions``: yields
        ``(row, col, image, valid)`` with the image (out, out, 3) uint8 (area-averaged to ``out_size``)."""
        out = out_size or size
        for r, c in np.asarray(positions, np.int64).reshape(-1, 2):
            rgb, valid = self.read(Window(int(c), int(r), size, size), (out, out))
            yield int(r), int(c), np.ascontiguousarray(rgb.transpose(1, 2, 0)), valid

    def valid_outline(self, max_px: int = 256) -> dict | None:
        """Where the map has valid pixels, as a GeoJSON (Multi)Polygon (lon/lat), traced on an
        overview whose longer side is ``max_px`` (so to about a ``max_px``-th of the map); None
        where no pixel is valid."""
        from rasterio.features import shapes
        from shapely.geometry import mapping, shape
        from shapely.ops import unary_union

        scale = max(self.width, self.height) / max_px
        out = (max(1, round(self.height / scale)), max(1, round(self.width / scale)))
        _, valid = self.read(out_shape=out, resampling=Resampling.nearest, strict_mask=True)
        if not valid.any():
            return None
        to_map = self.transform @ Affine.scale(self.width / out[1], self.height / out[0])
        parts = []
        for geom, _ in shapes(valid.astype(np.uint8), mask=valid, transform=to_map):
            ring = np.asarray(geom["coordinates"][0], np.float64)
            lon, lat = to_lonlat(self.crs, ring[:, 0], ring[:, 1])
            parts.append(shape({"type": "Polygon", "coordinates": [np.column_stack([lon, lat]).tolist()]}))
        return mapping(unary_union(parts).buffer(0))

    def mercator_bounds(self) -> tuple[float, float, float, float]:
        """(left, bottom, right, top) of the map in Web Mercator metres (EPSG:3857)."""
        from rasterio.warp import transform_bounds

        return transform_bounds(self.crs, "EPSG:3857", *self.bounds)

    def mercator(self, bounds: tuple[float, float, float, float], width: int, height: int
                 ) -> tuple[np.ndarray, np.ndarray]:
        """RGB and validity of the map warped into a Web Mercator grid: ``bounds`` (left, bottom,
        right, top, EPSG:3857 metres) in ``width`` x ``height`` pixels (bilinear; outside the map
        black and invalid). The map is read at about twice the grid's resolution, not more.

        Returns
        -------
        rgb : ndarray, uint8, (3, height, width)
        valid : ndarray, bool, (height, width)
        """
        from rasterio.transform import from_bounds
        from rasterio.warp import reproject, transform_bounds

        dst = from_bounds(*bounds, width, height)
        rgb = np.zeros((3, height, width), np.uint8)
        valid = np.zeros((height, width), np.uint8)
        west, south, east, north = transform_bounds("EPSG:3857", self.crs, *bounds)
        inv = ~self.transform
        cols, rows = zip(*(inv @ xy for xy in ((west, north), (east, north), (west, south), (east, south))))
        c0, c1 = max(0.0, min(cols)), min(float(self.width), max(cols))
        r0, r1 = max(0.0, min(rows)), min(float(self.height), max(rows))
        if c1 <= c0 or r1 <= r0:
            return rgb, valid.astype(bool)
        src = Window(c0, r0, c1 - c0, r1 - r0)
        k = max(1.0, min(src.width / (2 * width), src.height / (2 * height)))
        shape = (max(1, round(src.height / k)), max(1, round(src.width / k)))
        img, ok = self.read(src, shape)
        at = self.window_transform(src) @ Affine.scale(src.width / shape[1], src.height / shape[0])
        with self._reading():
            for i in range(3):
                reproject(img[i], rgb[i], src_transform=at, src_crs=self.crs, dst_transform=dst,
                          dst_crs="EPSG:3857", resampling=Resampling.bilinear)
            reproject(ok.astype(np.uint8), valid, src_transform=at, src_crs=self.crs, src_nodata=None,
                      dst_transform=dst, dst_crs="EPSG:3857", dst_nodata=0, resampling=Resampling.nearest)
        return rgb, valid.astype(bool)

    def thumbnail(self, max_px: int = 320, background: int = 255) -> np.ndarray:
        """An overview (h, w, 3) uint8 of the whole map, its longer side ``max_px``; masked pixels
        take the ``background`` grey level."""
        scale = max(self.width, self.height) / max_px
        shape = (max(1, round(self.height / scale)), max(1, round(self.width / scale)))
        rgb, valid = self.read(out_shape=shape)
        return np.where(valid[..., None], rgb.transpose(1, 2, 0), np.uint8(background)).astype(np.uint8)

