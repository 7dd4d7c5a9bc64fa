"""A district map with a halo: the map grown towards its neighbours, with their pixels.

A district's feature store describes windows that lie on its map, and a district map ends at
the district's border: a drone over the border sees both districts, and neither store holds a
window of what it sees (the best matches are then look-alikes inland). :func:`write_halo`
writes the map grown by up to ``margin_px`` towards each district beside it, filled from
their maps (any CRS: reprojected, nearest neighbour, so aligned grids copy exactly), so that the
store built on it holds the windows across the border too. The district's own pixels always
win; where no map has pixels within the grown extent it is masked. The district's own map within the halo is
recorded in the GeoTIFF tag :data:`DISTRICT_WINDOW_TAG` (read back as
:attr:`geotiles.maps.DistrictMap.district_window`), so whoever reads a position off the
halo's store can tell which district it lies in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from affine import Affine
from rasterio.enums import Resampling
from rasterio.warp import reproject, transform_bounds
from rasterio.windows import Window, from_bounds

from .errors import InvalidParameter
from .files import atomic_output, check_output_path
from .gtiff import WRITE_ENV, rgb_profile
from .maps import DISTRICT_WINDOW_TAG, DistrictMap

#: Halo rows written at once (bounds memory on large maps).
BAND_ROWS = 1024
#: Pixels a neighbour's edge may miss the map's grid by and still count as on it (rounding).
_EPS_PX = 1e-3


@dataclass(frozen=True)
class HaloSummary:
    """What :func:`write_halo` wrote: the halo map, its margin (px of the district map), the
    neighbour maps that gave it pixels (paths), and how many halo pixels they filled."""

    path: Path
    margin_px: int
    neighbours: tuple[str, ...]
    filled_px: int


def halo_bounds(m: DistrictMap, margin_px: int) -> tuple[float, float, float, float]:
    """(left, bottom, right, top) in the map's CRS of the map grown by ``margin_px`` every side."""
    t = m.transform @ Affine.translation(-margin_px, -margin_px)
    xs, ys = zip(*(t @ (c, r) for c in (0, m.width + 2 * margin_px) for r in (0, m.height + 2 * margin_px)))
    return min(xs), min(ys), max(xs), max(ys)


def reaches(neighbour: DistrictMap, bounds: tuple[float, float, float, float], crs) -> bool:
    """Whether ``neighbour``'s extent overlaps ``bounds`` (given in ``crs``)."""
    left, bottom, right, top = transform_bounds(crs, neighbour.crs, *bounds, densify_pts=21)
    b = neighbour.bounds
    return left < b.right and right > b.left and bottom < b.top and top > b.bottom


def write_halo(map_path: str | Path, neighbours: Sequence[str | Path], margin_px: int, output: str | Path, *,
               overwrite: bool = False, compress: str = "deflate") -> HaloSummary:
    """Write ``map_path`` grown by up to ``margin_px`` on each side, the margin filled from ``neighbours``.

    Parameters
    ----------
    map_path:
        The district's map.
    neighbours:
        Maps of the districts beside it, in any CRS; where two overlap, the first listed wins.
    margin_px:
        Pixels (of the district's map) added on a side, on the sides that a neighbour reaches
        (as far as it reaches): a side with none stays where the map ends.
    output:
        The halo GeoTIFF (tiled RGB with an internal mask, like every district map).

    Returns
    -------
    HaloSummary
    """
    if int(margin_px) != margin_px or margin_px < 1:
        raise InvalidParameter(f"margin_px must be a positive integer, got {margin_px}")
    margin_px = int(margin_px)
    out = check_output_path(output, overwrite)
    with DistrictMap(map_path) as own, ExitStack() as opened:
        others = [opened.enter_context(DistrictMap(p)) for p in neighbours]
        used = [o for o in others if reaches(o, halo_bounds(own, margin_px), own.crs)]
        c0, r0, c1, r1 = _extent(own, used, margin_px)
        width, height = c1 - c0, r1 - r0
        transform = own.transform @ Affine.translation(c0, r0)
        filled = np.zeros(len(used), np.int64)
        with rasterio.Env(**WRITE_ENV), atomic_output(out) as tmp:
            with rasterio.open(tmp, "w", **rgb_profile(width, height, own.crs, transform, compress)) as ds:
                ds.update_tags(**{DISTRICT_WINDOW_TAG: f"{-c0} {-r0} {own.width} {own.height}"})
                for top in range(0, height, BAND_ROWS):
                    band = Window(0, top, width, min(BAND_ROWS, height - top))
                    rgb, valid = own.read(Window(c0, r0 + top, width, band.height), resampling=Resampling.nearest)
                    for k, o in enumerate(used):
                        got = _neighbour_band(o, ds.window_transform(band), own.crs, rgb.shape[1:])
                        if got is None:
                            continue
                        take = got[1] & ~valid
                        rgb[:, take] = got[0][:, take]
                        valid |= take
                        filled[k] += int(take.sum())
                    ds.write(rgb, window=band)
                    ds.write_mask(valid.view(np.uint8) * np.uint8(255), window=band)
    return HaloSummary(out, margin_px, tuple(str(o.path) for o, n in zip(used, filled) if n), int(filled.sum()))


def _extent(own: DistrictMap, used: list[DistrictMap], margin_px: int) -> tuple[int, int, int, int]:
    """(col0, row0, col1, row1), px of ``own``: its map grown towards each neighbour as far as
    the neighbour's extent reaches, at most ``margin_px``."""
    c0, r0, c1, r1 = 0, 0, own.width, own.height
    inverse = ~own.transform
    for o in used:
        left, bottom, right, top = transform_bounds(o.crs, own.crs, *o.bounds, densify_pts=21)
        cols, rows = zip(*(inverse @ (x, y) for x in (left, right) for y in (bottom, top)))
        c0 = min(c0, max(-margin_px, math.floor(min(cols) + _EPS_PX)))  # edges on the grid stay on it
        r0 = min(r0, max(-margin_px, math.floor(min(rows) + _EPS_PX)))
        c1 = max(c1, min(own.width + margin_px, math.ceil(max(cols) - _EPS_PX)))
        r1 = max(r1, min(own.height + margin_px, math.ceil(max(rows) - _EPS_PX)))
    return c0, r0, c1, r1


def _neighbour_band(o: DistrictMap, dst_transform: Affine, dst_crs, shape: tuple[int, int]
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """A neighbour's RGB and validity on the halo's grid over one band (nearest), or None where
    it has no pixel there."""
    h, w = shape
    xs, ys = zip(*(dst_transform @ (c, r) for c in (0, w) for r in (0, h)))
    left, bottom, right, top = transform_bounds(dst_crs, o.crs, min(xs), min(ys), max(xs), max(ys), densify_pts=21)
    win = from_bounds(left, bottom, right, top, o.transform).round_offsets(op="floor").round_lengths(op="ceil")
    c0, r0 = max(0, int(win.col_off) - 1), max(0, int(win.row_off) - 1)
    c1, r1 = min(o.width, int(win.col_off + win.width) + 1), min(o.height, int(win.row_off + win.height) + 1)
    if c1 <= c0 or r1 <= r0:
        return None
    src = Window(c0, r0, c1 - c0, r1 - r0)
    rgb, valid = o.read(src, resampling=Resampling.nearest)
    out_rgb = np.zeros((3, h, w), np.uint8)
    out_valid = np.zeros((h, w), np.uint8)
    kw = {"src_transform": o.window_transform(src), "src_crs": o.crs, "dst_transform": dst_transform,
          "dst_crs": dst_crs, "resampling": Resampling.nearest}
    reproject(rgb, out_rgb, **kw)
    reproject(valid.view(np.uint8), out_valid, **kw)
    ok = out_valid > 0
    return (out_rgb, ok) if ok.any() else None
