"""Query images: what the drone's camera saw, its ground sampling distance, and its truth if known.

A query is an RGB image (PNG, JPEG, or GeoTIFF) with a ground sampling distance in
metres per pixel: given (``gsd_m``), from the camera (``altitude_m`` and ``fov_deg``),
or read from a georeferenced GeoTIFF, whose transform also gives the true position
that errors are measured against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geotiles.maps import Georef

from .errors import QueryError


def gsd_from_camera(altitude_m: float, fov_deg: float, width_px: int) -> float:
    """Ground metres per pixel of a nadir camera: footprint 2 h tan(fov / 2) over the image width."""
    if not altitude_m > 0 or not 0 < fov_deg < 180:
        raise QueryError(f"altitude must be > 0 m and field of view in (0, 180) degrees, got {altitude_m}, {fov_deg}")
    return 2 * altitude_m * math.tan(math.radians(fov_deg) / 2) / width_px


@dataclass
class QueryImage:
    """An image to localize: RGB (H, W, 3) uint8, its ground metres per pixel, and, for a
    georeferenced image, where its pixels lie (the truth)."""

    rgb: np.ndarray
    gsd_m: float
    name: str = ""
    georef: Georef | None = None

    @property
    def georeferenced(self) -> bool:
        return self.georef is not None

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])

    def lonlat(self, col: float, row: float) -> tuple[float, float]:
        """(lon, lat) of an image pixel position (georeferenced images only)."""
        if self.georef is None:
            raise QueryError(f"{self.name or 'the query'} is not georeferenced: it has no true position")
        lon, lat = self.georef.lonlat(col, row)
        return float(lon), float(lat)

    def centre_lonlat(self) -> tuple[float, float]:
        h, w = self.shape
        return self.lonlat(w / 2, h / 2)

    def centred_upper_left_lonlat(self, side_m: float) -> tuple[float, float]:
        """(lon, lat) of the upper-left corner of the centred square of ``side_m`` ground metres
        (the part of a north-up image a store's window covers)."""
        h, w = self.shape
        crop = side_m / self.gsd_m
        return self.lonlat((w - crop) / 2, (h - crop) / 2)


def read_image(path: str | Path) -> np.ndarray:
    """An image file (PNG, JPEG, TIFF...) as RGB (H, W, 3) uint8."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise QueryError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_query(path: str | Path, gsd_m: float | None = None, altitude_m: float | None = None,
               fov_deg: float | None = None) -> QueryImage:
    """Read a query image; its GSD is ``gsd_m``, else a GeoTIFF's own, else from the camera."""
    from geotiles.errors import RasterError
    from geotiles.maps import DistrictMap

    path = Path(path)
    q: QueryImage | None = None
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            with DistrictMap(path) as m:
                rgb, _ = m.read()
                q = QueryImage(np.ascontiguousarray(rgb.transpose(1, 2, 0)), gsd_m or m.gsd_m, str(path), m.georef)
        except RasterError as exc:
            if "no georeferencing" not in str(exc):
                raise QueryError(f"cannot read {path}: {exc}") from exc
    if q is None:
        rgb = read_image(path)
        if gsd_m is None and altitude_m is not None and fov_deg is not None:
            gsd_m = gsd_from_camera(altitude_m, fov_deg, rgb.shape[1])
        if gsd_m is None:
            raise QueryError(f"{path}: give --gsd M, or --altitude M with --fov DEG (the image is not georeferenced)")
        q = QueryImage(rgb, float(gsd_m), str(path))
    return q
