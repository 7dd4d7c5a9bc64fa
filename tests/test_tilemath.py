import math

import mercantile
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geotiles.errors import InvalidBBox, InvalidZoom
from geotiles.tilemath import (
    MAX_LATITUDE,
    LngLatBbox,
    gsd_m_at,
    mercator_m_per_px,
    mosaic_transform,
    quadkey,
    quadkey_to_tile,
    tile_range,
    tms_y,
    validate_bbox,
    zoom_for_gsd,
)

zooms = st.integers(0, 23)


@st.composite
def tiles(draw):
    z = draw(zooms)
    return mercantile.Tile(draw(st.integers(0, (1 << z) - 1)), draw(st.integers(0, (1 << z) - 1)), z)


@given(tiles())
def test_tile_bounds_round_trip(tile):
    b = mercantile.xy_bounds(tile)
    cx, cy = (b.left + b.right) / 2, (b.top + b.bottom) / 2
    lon, lat = mercantile.lnglat(cx, cy)
    assert mercantile.tile(lon, lat, tile.z) == tile
    assert math.isclose(b.right - b.left, mercator_m_per_px(tile.z) * 256, rel_tol=1e-9)


@given(tiles())
def test_quadkey_round_trip(tile):
    key = quadkey(tile)
    assert len(key) == tile.z
    assert quadkey_to_tile(key) == tile


@given(tiles())
def test_tms_y_is_an_involution(tile):
    flipped = mercantile.Tile(tile.x, tms_y(tile), tile.z)
    assert tms_y(flipped) == tile.y


@settings(max_examples=60, deadline=None)
@given(st.floats(-80, 80), st.floats(0.02, 5000))
def test_zoom_for_gsd_is_coarsest_fine_enough(lat, metres):
    try:
        z = zoom_for_gsd(lat, metres)
    except InvalidZoom:
        assert gsd_m_at(lat, 23) > metres
        return
    assert gsd_m_at(lat, z) <= metres
    if z > 0:
        assert gsd_m_at(lat, z - 1) > metres


@settings(max_examples=60, deadline=None)
@given(st.floats(-179, 178), st.floats(-80, 79), st.floats(1e-4, 1.0), st.floats(1e-4, 1.0), zooms)
def test_tile_range_covers_bbox_and_transform_is_exact(west, south, dw, dh, z):
    box = LngLatBbox(west, south, min(west + dw, 180), min(south + dh, MAX_LATITUDE))
    tr = tile_range(box, z)
    t = mosaic_transform(tr)
    ul = mercantile.xy_bounds(mercantile.Tile(tr.xmin, tr.ymin, z))
    lr = mercantile.xy_bounds(mercantile.Tile(tr.xmax, tr.ymax, z))
    assert (t.c, t.f) == (ul.left, ul.top)
    assert math.isclose(t.c + t.a * tr.width * 256, lr.right, abs_tol=1e-6 * max(1, abs(lr.right)))
    left, bottom = mercantile.xy(box.west, box.south)
    right, top = mercantile.xy(box.east, box.north)
    tol = 1e-6
    assert ul.left <= left + tol and lr.right >= right - tol
    assert ul.top >= top - tol and lr.bottom <= bottom + tol


def test_gsd_m_at_at_cairo_is_not_the_mercator_one():
    assert mercator_m_per_px(17) == pytest.approx(1.1943, abs=1e-4)
    assert gsd_m_at(30.05, 17) == pytest.approx(1.034, abs=0.005)
    assert zoom_for_gsd(30.05, 1.05) == 17


@pytest.mark.parametrize(
    "box",
    [(1, 0, 0, 1), (0, 1, 1, 0), (0, 0, 0, 1), (0, 0, 1, 0), (0, 0, 1, 86), (0, -86, 1, 0), (-181, 0, 0, 1)],
)
def test_bad_bboxes(box):
    with pytest.raises(InvalidBBox):
        validate_bbox(*box)


@pytest.mark.parametrize("z", [-1, 24, 2.5])
def test_bad_zooms(z):
    with pytest.raises(InvalidZoom):
        tile_range(LngLatBbox(0, 0, 1, 1), z)
