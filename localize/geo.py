"""Positions on the ground: geodesic errors in metres and RFC 7946 GeoJSON.

Errors are distances on the WGS84 ellipsoid (pyproj ``Geod``), never Web Mercator units.
GeoJSON coordinates are (longitude, latitude); polygons are closed, exterior rings
counter-clockwise (RFC 7946 section 3.1.6).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pyproj import CRS, Geod, Transformer

GEOD = Geod(ellps="WGS84")


def geodesic_m(lon1, lat1, lon2, lat2) -> np.ndarray:
    """Distance in metres on the WGS84 ellipsoid between (lon1, lat1) and (lon2, lat2), element-wise."""
    return np.asarray(GEOD.inv(lon1, lat1, lon2, lat2)[2], np.float64)


def to_lonlat(crs: str | CRS, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Map-CRS coordinates to (lon, lat) degrees."""
    lon, lat = Transformer.from_crs(CRS.from_user_input(crs), "EPSG:4326", always_xy=True).transform(x, y)
    return np.asarray(lon), np.asarray(lat)


def footprint(crs: str | CRS, transform, col: float, row: float, size_px: float, heading_deg: float = 0.0,
              points_per_side: int = 4) -> dict:
    """The ground polygon (GeoJSON, lon/lat) of a square window at upper-left (col, row) map px,
    rotated by ``heading_deg`` about its centre; edges densified so it stays true after projection."""
    t = np.linspace(0, 1, points_per_side, endpoint=False)
    unit = np.concatenate([np.stack([t, np.zeros_like(t)], 1), np.stack([np.ones_like(t), t], 1),
                           np.stack([1 - t, np.ones_like(t)], 1), np.stack([np.zeros_like(t), 1 - t], 1)])
    a = np.radians(heading_deg)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    pts = (unit - 0.5) @ rot.T * size_px + [col + size_px / 2, row + size_px / 2]
    x, y = transform @ (pts[:, 0], pts[:, 1])
    lon, lat = to_lonlat(crs, x, y)
    ring = [[float(a), float(b)] for a, b in zip(lon, lat)]
    ring.append(ring[0])
    if _signed_area(ring) < 0:
        ring.reverse()
    return {"type": "Polygon", "coordinates": [ring]}


def _signed_area(ring: Sequence[Sequence[float]]) -> float:
    r = np.asarray(ring)
    return 0.5 * float(np.sum(r[:-1, 0] * r[1:, 1] - r[1:, 0] * r[:-1, 1]))


def feature_collection(features: list[dict]) -> dict:
    return {"type": "FeatureCollection", "features": features}


def write_geojson(doc: dict, path: str | Path, overwrite: bool = False) -> Path:
    """Write a GeoJSON document atomically."""
    from geotiles.files import atomic_write_bytes, check_output_path

    out = check_output_path(path, overwrite)
    atomic_write_bytes(out, (json.dumps(doc, indent=1) + "\n").encode())
    return out
