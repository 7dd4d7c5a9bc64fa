"""The ground beyond the searched window (localize.context): its geometry, the turned views, and
its part in a heading-unknown search."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from rasterio.windows import Window

from geotiles.geodesy import geodesic_m
from geotiles.maps import DistrictMap
from localize.context import MAX_REACH, MIN_CONTEXT_CELLS, context_view
from localize.features import Grid
from localize.featurestore import FeatureStore
from localize.locate import Locator
from localize.search import CONTEXT_TOP
from localize.views import to_network, turned_square


def test_context_view_counts_the_ring_beyond_the_window():
    # NAIP's heading-unknown queries: 142 px of 5 m turned, 500 m windows at 224 px, stride 16
    v = context_view((142, 142, 3), 5.0, 500.0, 224, 16)
    assert v.cells == round(710 / 500 * 224 / 16) and v.size_px == 16 * v.cells
    assert v.side_m == pytest.approx(v.size_px / 224 * 500)
    u = (np.arange(v.cells) + 0.5) * v.side_m / v.cells - v.side_m / 2
    du, dv = np.meshgrid(u, u)
    assert v.ring.sum() >= MIN_CONTEXT_CELLS
    assert np.all(np.hypot(du, dv)[v.ring] <= 355)  # on the image's disc
    assert not np.any(v.ring & (np.abs(du) <= 250) & (np.abs(dv) <= 250))  # never the window's own cells
    # an image no wider than the window has no ground beyond it
    assert context_view((100, 100, 3), 5.0, 500.0, 224, 16) is None
    # a photo many windows wide is looked at no farther than MAX_REACH windows across
    big = context_view((4000, 6000, 3), 1.0, 500.0, 224, 16)
    assert big.side_m <= MAX_REACH * 500 + 500 / 224 * 16 and big.cells == round(MAX_REACH * 224 / 16)


@pytest.mark.parametrize("heading", [0.0, 37.0, 90.0, 211.5])
def test_turned_square_cuts_as_the_search_cuts(heading):
    rng = np.random.default_rng(3)
    img = (rng.random((300, 300, 3)) * 255).astype(np.uint8)

    @dataclasses.dataclass
    class Store:
        grid: Grid
        gsd_m: float

    store = Store(Grid(window_px=100, input_px=224, cell=16), 2.0)  # 200 m windows, the image 1.5 m px
    window = to_network(img, 1.5, store, heading)
    square = turned_square(img, 1.5, heading, 200.0, 224)
    if heading == 0.0:  # north-up and on whole pixels: to_network resizes without turning
        assert np.abs(window.astype(int) - square.astype(int)).mean() < 2
    else:
        assert np.array_equal(window, square)


def test_turned_square_turns_the_image_north_up():
    img = np.zeros((200, 200, 3), np.uint8)
    img[20:60, 90:110] = 255  # a bar by the image's top edge
    # the image's top points east: north-up, the bar lies by the east (right) edge
    up = turned_square(np.rot90(img, 1).copy(), 1.0, 90.0, 200.0, 200)
    assert np.abs(up.astype(int) - img.astype(int)).mean() < 1


@pytest.fixture(scope="module")
def wide_query(heliopolis):
    """A 708 px cut of the query map (its disc reaches past a 500 px window), turned so its top
    points east: (image, gsd, lon, lat)."""
    with DistrictMap(heliopolis["query"]) as m:
        rgb, _ = m.read(Window(30, 30, 708, 708))
        lon, lat = m.lonlat(30 + 354, 30 + 354)
        return np.rot90(rgb.transpose(1, 2, 0), 1).copy(), m.gsd_m, float(lon), float(lat)


def test_unknown_heading_weighs_the_ground_beyond_the_window(heliopolis, vgg, tmp_path_factory, wide_query):
    from localize.featurestore import build_store

    path = build_store(heliopolis["reference"], tmp_path_factory.mktemp("ctx") / "ref.h5", vgg,
                       district="heliopolis").path
    img, gsd, lon, lat = wide_query
    with FeatureStore(path) as st, Locator([st], vgg, refine=True) as loc:
        with_context = loc.locate(img, gsd)
        loc.options = dataclasses.replace(loc.options, context_top=0)
        without = loc.locate(img, gsd)
    measured = [c for c in with_context if c.context is not None]
    assert 1 <= len(measured) <= CONTEXT_TOP
    assert all(-1 <= c.context <= 1 for c in measured)
    assert all(c.context is None for c in without)
    # a place refined alike in both searches differs in support by its context alone (the best
    # of each search moves on in its fine stage, so only the others are compared)
    before = {(c.col, c.row, c.heading_deg): c for c in without[1:] if c.refined}
    pairs = [(c, before[k]) for c in measured[1:] if (k := (c.col, c.row, c.heading_deg)) in before]
    assert pairs
    for c, b in pairs:
        assert c.support - b.support == pytest.approx(c.context, abs=1e-9)
    best = with_context[0]
    assert geodesic_m(lon, lat, best.lon, best.lat) <= 25.0  # the query map is drawn 4.3 m off
    assert best.context is not None and best.context == max(c.context for c in measured)
    assert math.isclose(best.heading_deg % 360, 90.0, abs_tol=5.0)


def test_a_negative_context_top_is_refused():
    from localize.errors import QueryError
    from localize.search import SearchOptions

    with pytest.raises(QueryError, match="context_top must be at least 0, got -1"):
        SearchOptions(context_top=-1)
    assert SearchOptions(context_top=0).context_top == 0
