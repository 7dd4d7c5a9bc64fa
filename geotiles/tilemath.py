"""Web Mercator tile maths (EPSG:3857), in the XYZ scheme (y counted from the north).

Names carry their units: ``lnglat`` values are degrees (WGS84), ``xy`` values
are Web Mercator metres (which are *not* ground metres: at latitude phi one
Web Mercator metre is about ``cos(phi)`` metres on the ground),
``mercator_m_per_px`` is a pixel's size in Web Mercator metres, and ``gsd_m`` is
true ground metres per pixel on the WGS84 ellipsoid.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mercantile
from affine import Affine

from .errors import InvalidBBox, InvalidZoom
from .geodesy import GEOD

#: Web Mercator's latitude limit, degrees.
MAX_LATITUDE = 85.0511287798066
#: Half the Web Mercator world width, metres (EPSG:3857 units).
ORIGIN_SHIFT = math.pi * 6378137.0
MIN_ZOOM, MAX_ZOOM = 0, 23


class LngLatBbox(NamedTuple):
    """A lon/lat bounding box in degrees: (west, south, east, north)."""

    west: float
    south: float
    east: float
    north: float


class TileRange(NamedTuple):
    """Inclusive tile index range at one zoom (XYZ scheme)."""

    zoom: int
    xmin: int
    ymin: int
    xmax: int
    ymax: int

    @property
    def width(self) -> int:
        """Number of tile columns."""
        return self.xmax - self.xmin + 1

    @property
    def height(self) -> int:
        """Number of tile rows."""
        return self.ymax - self.ymin + 1

    @property
    def count(self) -> int:
        """Number of tiles in the range."""
        return self.width * self.height

    def tiles(self) -> list[mercantile.Tile]:
        """Every tile of the range, row by row from the north-west."""
        return [
            mercantile.Tile(x, y, self.zoom)
            for y in range(self.ymin, self.ymax + 1)
            for x in range(self.xmin, self.xmax + 1)
        ]


def validate_bbox(west: float, south: float, east: float, north: float) -> LngLatBbox:
    """Check a lon/lat bbox and return it as a :class:`LngLatBbox`.

    Raises
    ------
    InvalidBBox
        If the box is inverted or of zero area, or reaches beyond +-180 deg
        longitude or Web Mercator's +-85.0511 deg latitude.
    """
    values = (west, south, east, north)
    if not all(math.isfinite(v) for v in values):
        raise InvalidBBox(f"bbox has a non-finite value: {values}")
    if not (-180.0 <= west <= 180.0 and -180.0 <= east <= 180.0):
        raise InvalidBBox(f"longitudes must lie within [-180, 180], got west={west} east={east}")
    if abs(south) > MAX_LATITUDE or abs(north) > MAX_LATITUDE:
        raise InvalidBBox(
            f"latitudes must lie within +-{MAX_LATITUDE:.4f} (Web Mercator), got south={south} north={north}"
        )
    if west >= east:
        raise InvalidBBox(f"bbox is inverted or empty in longitude: west={west} >= east={east}")
    if south >= north:
        raise InvalidBBox(f"bbox is inverted or empty in latitude: south={south} >= north={north}")
    return LngLatBbox(west, south, east, north)


def validate_zoom(zoom: int) -> int:
    """Return ``zoom`` if it is an integer in 0-23, else raise :class:`InvalidZoom`."""
    if isinstance(zoom, bool) or int(zoom) != zoom or not MIN_ZOOM <= zoom <= MAX_ZOOM:
        raise InvalidZoom(f"zoom must be an integer in {MIN_ZOOM}-{MAX_ZOOM}, got {zoom}")
    return int(zoom)


def tile_span(zoom: int) -> float:
    """Width of one tile at ``zoom`` in Web Mercator metres."""
    return 2.0 * ORIGIN_SHIFT / (1 << zoom)


def mercator_m_per_px(zoom: int, tile_size: int = 256) -> float:
    """Pixel size at ``zoom`` in Web Mercator metres (1.194 at zoom 17, 256 px tiles)."""
    return tile_span(zoom) / tile_size


def gsd_m_at(lat: float, zoom: int, tile_size: int = 256) -> float:
    """True ground metres per pixel at latitude ``lat`` (degrees), on the WGS84 ellipsoid.

    The mean of the east-west and north-south geodesic lengths of one pixel
    (Web Mercator is not conformal on the ellipsoid, so they differ by a few
    parts per thousand). At Cairo (30.05 N) and zoom 17 this is about 1.03 m.
    """
    step = mercator_m_per_px(zoom, tile_size)
    x0, y0 = mercantile.xy(0.0, lat)
    lon1, lat1 = mercantile.lnglat(x0 + step, y0)
    lon2, lat2 = mercantile.lnglat(x0, y0 + step)
    _, _, ew = GEOD.inv(0.0, lat, lon1, lat1)
    _, _, ns = GEOD.inv(0.0, lat, lon2, lat2)
    return 0.5 * (ew + ns)


def zoom_for_gsd(lat: float, gsd_m: float, tile_size: int = 256) -> int:
    """The coarsest zoom whose ground metres per pixel at ``lat`` are ``gsd_m`` or finer."""
    if not math.isfinite(gsd_m) or gsd_m <= 0:
        raise InvalidZoom(f"resolution must be a positive number of metres, got {gsd_m}")
    for zoom in range(MIN_ZOOM, MAX_ZOOM + 1):
        if gsd_m_at(lat, zoom, tile_size) <= gsd_m:
            return zoom
    raise InvalidZoom(
        f"{gsd_m} m/px is finer than zoom {MAX_ZOOM} gives at latitude {lat:.4f} "
        f"({gsd_m_at(lat, MAX_ZOOM, tile_size):.4f} m/px)"
    )


def tile_range(bbox: LngLatBbox, zoom: int) -> TileRange:
    """The tiles at ``zoom`` that cover ``bbox``: the same tiles as ``mercantile.tiles`` (an edge on
    a tile boundary, or within its tolerances of one, takes no extra tile)."""
    zoom = validate_zoom(zoom)
    # mercantile's own rule: the upper-left corner's tile and the tile of the lower-right corner
    # moved LL_EPSILON (1e-11 degrees) inside, each point within 1e-14 (in tile units) of a
    # tile's right or lower side counted in the next tile, latitudes clamped as it clamps them
    limit = 85.051129
    ul = mercantile.tile(max(bbox.west, -180.0), min(bbox.north, limit), zoom)
    lr = mercantile.tile(min(bbox.east, 180.0) - mercantile.LL_EPSILON,
                         max(bbox.south, -limit) + mercantile.LL_EPSILON, zoom)
    n = 1 << zoom
    clamp = lambda v: min(max(v, 0), n - 1)  # noqa: E731
    return TileRange(zoom, clamp(ul.x), clamp(ul.y), clamp(max(lr.x, ul.x)), clamp(max(lr.y, ul.y)))


def mosaic_transform(tiles: TileRange, tile_size: int = 256) -> Affine:
    """Exact geotransform of the mosaic of ``tiles`` in EPSG:3857.

    The origin is the upper-left corner of the upper-left tile (from
    ``mercantile.xy_bounds``) and the pixel size is the tile span divided by
    the tile size: pixel (0, 0)'s *corner*, not its centre, sits at the origin.
    """
    ul = mercantile.xy_bounds(mercantile.Tile(tiles.xmin, tiles.ymin, tiles.zoom))
    step = mercator_m_per_px(tiles.zoom, tile_size)
    return Affine(step, 0.0, ul.left, 0.0, -step, ul.top)


def quadkey(tile: mercantile.Tile) -> str:
    """Bing quadkey of an XYZ tile."""
    return mercantile.quadkey(tile)


def quadkey_to_tile(key: str) -> mercantile.Tile:
    """XYZ tile of a Bing quadkey (raises :class:`InvalidZoom` for a malformed key)."""
    if len(key) > MAX_ZOOM or any(c not in "0123" for c in key):
        raise InvalidZoom(f"not a quadkey: {key!r}")
    return mercantile.quadkey_to_tile(key)


def tms_y(tile: mercantile.Tile) -> int:
    """Row index in the TMS scheme (y counted from the south)."""
    return (1 << tile.z) - 1 - tile.y
