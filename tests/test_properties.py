"""Hypothesis properties: window geometry, pixel <-> lon/lat round trips, strict JSON and
GeoJSON, and catalog readers that fail only with their own typed error."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from affine import Affine
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rasterio.crs import CRS
from rasterio.windows import Window

from catalog.errors import CatalogError
from catalog.store import DistrictCatalog
from geotiles.files import dumps_json
from geotiles.maps import Georef
from geotiles.samplers import GridSampler, JitteredSampler, RandomSampler, valid_share

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def maps_and_windows(draw):
    h, w = draw(st.integers(8, 120)), draw(st.integers(8, 120))
    window = draw(st.integers(1, min(h, w)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    valid = rng.random((h, w)) < draw(st.sampled_from([0.0, 0.5, 0.9, 0.99, 1.0]))
    return valid, window, draw(st.integers(1, 40)), draw(st.integers(0, 10)), draw(st.floats(0, 1))


@SETTINGS
@given(maps_and_windows())
def test_sampled_windows_lie_inside_and_are_valid_enough(case):
    valid, window, stride, jitter, max_masked = case
    h, w = valid.shape
    for sampler in (GridSampler(window=window, stride=stride, max_masked=max_masked),
                    JitteredSampler(window=window, stride=stride, jitter=jitter, seed=1, max_masked=max_masked),
                    RandomSampler(window=window, count=5, seed=2, max_masked=max_masked)):
        got = sampler.sample(valid)
        pos = got.positions
        assert pos.dtype == np.int64 and pos.shape[1:] == (2,)
        assert ((pos >= 0) & (pos[:, :1] <= h - window) & (pos[:, 1:] <= w - window)).all()
        for r, c in pos:
            assert valid[r:r + window, c:c + window].mean() >= 1 - max_masked - 1e-6
    grid = GridSampler(window=window, stride=stride, max_masked=1.0).sample(valid)
    assert len(grid) == (((h - window) // stride) + 1) * (((w - window) // stride) + 1) and grid.skipped == 0
    share = valid_share(valid, grid.positions, window)
    assert ((share >= 0) & (share <= 1 + 1e-9)).all()


@SETTINGS
@given(st.sampled_from(["EPSG:3857", "EPSG:32636", "EPSG:4326"]), st.floats(30.5, 35.5), st.floats(-60, 70),
       st.floats(-300, 300), st.floats(-300, 300))
def test_ground_jacobian_steps_true_metres(crs, lon, lat, east_m, north_m):
    """A ground step of (east, north) metres taken through ground_jacobian in the map's CRS lands that
    far and in that direction on the ellipsoid: degrees (unequal east and north), Web Mercator's
    scale and a UTM zone's turned grid alike."""
    from geotiles.geodesy import GEOD, from_lonlat, ground_jacobian, to_lonlat

    x0, y0 = (float(v) for v in from_lonlat(crs, lon, lat))
    dx, dy = ground_jacobian(crs, lon, lat) @ [east_m, north_m]
    lon1, lat1 = (float(v) for v in to_lonlat(crs, x0 + dx, y0 + dy))
    az, _, dist = GEOD.inv(lon, lat, lon1, lat1)
    want = math.hypot(east_m, north_m)
    assert dist == pytest.approx(want, rel=1e-3, abs=0.01)
    if want > 1:
        a = math.radians(az)
        assert dist * math.sin(a) == pytest.approx(east_m, abs=1e-3 * want + 0.01)
        assert dist * math.cos(a) == pytest.approx(north_m, abs=1e-3 * want + 0.01)


@SETTINGS
@given(st.sampled_from(["EPSG:3857", "EPSG:32636", "EPSG:4326"]), st.floats(0.05, 20), st.floats(-0.5, 0.5),
       st.floats(0, 4000), st.floats(0, 4000))
def test_pixels_to_lonlat_and_back(crs, res, frac, col, row):
    """Georef.px inverts Georef.lonlat to a millionth of a pixel, in any CRS the project writes."""
    if crs == "EPSG:4326":
        t = Affine(res * 1e-5, 0, 31.2 + frac * 1e-2, 0, -res * 1e-5, 30.1)
    elif crs == "EPSG:32636":
        t = Affine(res, 0, 330_000 + frac * 1e3, 0, -res, 3_330_000)
    else:
        t = Affine(res, 0, 3_480_000 + frac * 1e3, 0, -res, 3_520_000)
    g = Georef(CRS.from_user_input(crs), t)
    lon, lat = g.lonlat(col, row)
    c2, r2 = g.px(float(lon), float(lat))
    assert math.isclose(c2, col, abs_tol=1e-6) and math.isclose(r2, row, abs_tol=1e-6)
    w = Window(col, row, 10, 10)
    assert g.window_transform(w) @ (0, 0) == t @ (col, row)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**53, 2**53) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=20,
)


def _same_but_finite(a, b) -> bool:
    if isinstance(a, float) and not math.isfinite(a):
        return b is None
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same_but_finite(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same_but_finite(x, y) for x, y in zip(a, b))
    return a == b


@SETTINGS
@given(json_values)
def test_json_outputs_are_strict_and_keep_every_finite_value(value):
    text = dumps_json(value)
    back = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(AssertionError(c)))
    assert _same_but_finite(value, back)


@SETTINGS
@given(st.lists(st.tuples(st.floats(-180, 180), st.floats(-85, 85), st.floats(allow_nan=True)), min_size=1,
                max_size=5))
def test_position_geojson_is_rfc7946(points):
    from geotiles.geodesy import feature_collection

    doc = json.loads(dumps_json(feature_collection([
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]}, "properties": {"score": s}}
        for lon, lat, s in points])))
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == len(points)
    for f, (lon, lat, _) in zip(doc["features"], points):
        assert f["geometry"]["coordinates"] == [lon, lat]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(json_values)
def test_catalog_reader_fails_only_with_its_own_error(tmp_path_factory, doc):
    root = tmp_path_factory.mktemp("fuzz")
    (root / "catalog.json").write_text(json.dumps(doc))
    try:
        DistrictCatalog.open(root).districts()
    except CatalogError:
        pass


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(json_values, st.sampled_from(["properties", "assets", "geometry", "bbox", "links", None]))
def test_catalog_items_that_are_damaged_fail_with_the_catalogs_error(tmp_path_factory, junk, field):
    root = tmp_path_factory.mktemp("items")
    DistrictCatalog.init(root, "synthetic7", size_px=512)
    item = root / "heliopolis" / "heliopolis.json"
    doc = json.loads(item.read_text())
    if field is None:
        doc = junk
    else:
        doc[field] = junk
    item.write_text(json.dumps(doc))
    try:
        cat = DistrictCatalog.open(root)
        for d in cat.districts():
            d.to_dict()
    except CatalogError:
        pass
