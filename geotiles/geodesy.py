"""Geodesy and GeoJSON: one WGS84 ellipsoid, cached transformers, ground metres, RFC 7946 features.

Distances are metres on the WGS84 ellipsoid (pyproj ``Geod``), never Web Mercator
units: at latitude phi one Web Mercator metre is about ``cos(phi)`` ground metres.
GeoJSON coordinates are (longitude, latitude) degrees; polygons are closed and their
exterior rings counter-clockwise (RFC 7946 section 3.1.6).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import CRS, Geod, Transformer

#: The one ellipsoid every distance is measured on.
GEOD = Geod(ellps="WGS84")
LONLAT = "EPSG:4326"


def _crs_key(crs: Any) -> str:
    if isinstance(crs, str):
        return crs
    to_wkt = getattr(crs, "to_wkt", None)
    return to_wkt() if to_wkt else CRS.from_user_input(crs).to_wkt()


@lru_cache(maxsize=64)
def _transformer(src: str, dst: str) -> Transformer:
    return Transformer.from_crs(CRS.from_user_input(src), CRS.from_user_input(dst), always_xy=True)


def transformer(src: Any, dst: Any = LONLAT) -> Transformer:
    """A cached ``always_xy`` transformer from ``src`` to ``dst`` (any CRS pyproj or rasterio takes)."""
    return _transformer(_crs_key(src), _crs_key(dst))


def to_lonlat(crs: Any, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Map-CRS coordinates to (lon, lat) degrees (WGS84)."""
    lon, lat = transformer(crs).transform(x, y)
    return np.asarray(lon), np.asarray(lat)


def from_lonlat(crs: Any, lon, lat) -> tuple[np.ndarray, np.ndarray]:
    """(lon, lat) degrees to map-CRS coordinates."""
    x, y = transformer(LONLAT, crs).transform(lon, lat)
    return np.asarray(x), np.asarray(y)


def geodesic_m(lon1, lat1, lon2, lat2) -> np.ndarray:
    """Distance in metres on the WGS84 ellipsoid between (lon1, lat1) and (lon2, lat2), element-wise."""
    return np.asarray(GEOD.inv(lon1, lat1, lon2, lat2)[2], np.float64)


def ground_jacobian(crs: Any, lon: float, lat: float, step_m: float = 10.0) -> np.ndarray:
    """Map-CRS units per ground metre at (lon, lat): a (2, 2) array whose first column is the map's
    (x, y) change for a metre east, its second for a metre north (geodesic, WGS84; central
    differences ``step_m`` either side). It holds what a single scale factor cannot: a geographic
    CRS's degrees, unequal east and north (1 / cos(lat)), and a projection's grid north turned off
    true north (a UTM zone's convergence)."""
    cols = []
    for az in (90.0, 0.0):
        lon1, lat1, _ = GEOD.fwd(lon, lat, az, step_m)
        lon0, lat0, _ = GEOD.fwd(lon, lat, az + 180.0, step_m)
        x, y = from_lonlat(crs, [lon0, lon1], [lat0, lat1])
        cols.append([(float(x[1]) - float(x[0])) / (2 * step_m), (float(y[1]) - float(y[0])) / (2 * step_m)])
    return np.array(cols, np.float64).T


def pixel_steps_m(crs: Any, transform, col: float, row: float) -> tuple[float, float]:
    """The geodesic lengths (m) of one pixel step along the columns and along the rows at pixel
    (col, row) of a raster: equal where its pixels are square on the ground, not in degrees
    (EPSG:4326: the column step is cos(lat) times the row step)."""
    x0, y0 = transform @ (col, row)
    lon, lat = to_lonlat(crs, [x0, x0 + transform.a, x0 + transform.b], [y0, y0 + transform.d, y0 + transform.e])
    ew = GEOD.inv(lon[0], lat[0], lon[1], lat[1])[2]
    ns = GEOD.inv(lon[0], lat[0], lon[2], lat[2])[2]
    return float(ew), float(ns)


def pixel_gsd_m(crs: Any, transform, col: float, row: float) -> float:
    """True ground metres per pixel at pixel (col, row) of a raster: the mean of the geodesic
    lengths of one pixel step along the columns and along the rows."""
    return 0.5 * sum(pixel_steps_m(crs, transform, col, row))


def utm_epsg(lon: float, lat: float) -> int:
    """The EPSG code of the WGS84 UTM zone holding (lon, lat) (326NN north, 327NN south)."""
    zone = min(int((lon + 180.0) // 6.0) + 1, 60)
    return (32600 if lat >= 0 else 32700) + zone


# -- GeoJSON (RFC 7946) ---------------------------------------------------------

def point_feature(lon: float, lat: float, properties: dict | None = None) -> dict:
    """A GeoJSON Point Feature at (lon, lat) degrees."""
    return {"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]},
            "properties": dict(properties or {})}


def polygon_feature(geometry: dict, properties: dict | None = None) -> dict:
    """A GeoJSON Feature of a Polygon geometry."""
    return {"type": "Feature", "geometry": geometry, "properties": dict(properties or {})}


def feature_collection(features: list[dict]) -> dict:
    return {"type": "FeatureCollection", "features": features}


def polygon(lon, lat) -> dict:
    """A GeoJSON Polygon from one ring of vertices (lon, lat degrees): closed, and counter-clockwise
    as RFC 7946 wants an exterior ring."""
    ring = [[float(a), float(b)] for a, b in zip(lon, lat)]
    ring.append(ring[0])
    if _signed_area(ring) < 0:
        ring.reverse()
    return {"type": "Polygon", "coordinates": [ring]}


def _signed_area(ring: Sequence[Sequence[float]]) -> float:
    r = np.asarray(ring)
    return 0.5 * float(np.sum(r[:-1, 0] * r[1:, 1] - r[1:, 0] * r[:-1, 1]))


def write_geojson(doc: dict, path: str | Path, overwrite: bool = False) -> Path:
    """Write a GeoJSON document atomically."""
    from .files import atomic_write_text, check_output_path, dumps_json

    out = check_output_path(path, overwrite)
    atomic_write_text(out, dumps_json(doc, indent=1) + "\n")
    return out
