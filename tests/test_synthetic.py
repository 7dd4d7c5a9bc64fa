"""The synthetic city: deterministic, seamless across tiles, consistent across zooms, not colour-separable."""

from __future__ import annotations

import cv2
import mercantile
import numpy as np
import pytest
import urllib3

from geotiles.server import TileServer, parse_tile_path
from geotiles.synthetic import CAIRO7, DistrictRenderer, SyntheticCity, city_districts


@pytest.fixture(scope="module")
def city():
    return SyntheticCity("synthetic7", "reference", 512)


def centre_tile(spec, z):
    return mercantile.tile(spec.lon, spec.lat, z)


def test_deterministic(city):
    t = centre_tile(city.districts[1], 17)
    again = SyntheticCity("synthetic7", "reference", 512)
    assert (city.tile_rgb(t) == again.tile_rgb(t)).all()


@pytest.mark.parametrize("k", range(7))
def test_tiles_are_seamless(city, k):
    """Two neighbouring tiles equal the same area rendered as one window."""
    spec, r = city.districts[k], city.renderers[k]
    t = centre_tile(spec, 17)
    left, right = city.tile_rgb(t), city.tile_rgb(mercantile.Tile(t.x + 1, t.y, 17))
    b = mercantile.xy_bounds(t)
    res, m = (b.right - b.left) / 256, DistrictRenderer.MARGIN
    big = r.finish(r.render(b.left - m * res, b.top + m * res, res, 512 + 2 * m, 256 + 2 * m), res)[m:-m, m:-m]
    diff = np.abs(np.hstack([left, right]).astype(int) - big).max(-1)
    # equal but for single-pixel flips where a long edge crosses a canvas boundary (OpenCV clips it)
    assert diff.mean() < 0.3 and (diff > 2).mean() < 0.003, (diff.mean(), (diff > 2).mean())


@pytest.mark.parametrize("k", [1, 3, 6])
def test_tile_matches_its_children(city, k):
    t = centre_tile(city.districts[k], 16)
    parent = city.tile_rgb(t).astype(np.float32)
    kids = [city.tile_rgb(c) for c in mercantile.children(t)]  # order: tl, tr, br, bl
    mosaic = np.vstack([np.hstack([kids[0], kids[1]]), np.hstack([kids[3], kids[2]])]).astype(np.float32)
    down = cv2.resize(mosaic, (256, 256), interpolation=cv2.INTER_AREA)
    err = np.abs(parent - down).mean()
    elsewhere = city.tile_rgb(centre_tile(city.districts[(k + 1) % 7], 16)).astype(np.float32)
    other = np.abs(parent - elsewhere).mean()
    assert err < 12 and err < other / 2, (err, other)


def test_roles_differ_like_two_providers(city):
    spec = city.districts[1]
    t = centre_tile(spec, 17)
    q = SyntheticCity("synthetic7", "query", 512)
    a, b = city.tile_rgb(t).astype(float), q.tile_rgb(t).astype(float)
    assert np.abs(a - b).mean() > 10  # colour balance, blur, shadows, changes
    assert np.corrcoef(a.mean(2).ravel(), b.mean(2).ravel())[0, 1] > 0.3  # yet the same place


def test_cairo7_sizes_and_places():
    sz = next(d for d in CAIRO7 if d.slug == "sheikh-zayed")
    assert (sz.width_px, sz.height_px) == (4413, 7917)
    w, s, e, n = sz.bbox
    x0, y0 = mercantile.xy(w, s)
    x1, y1 = mercantile.xy(e, n)
    assert (x1 - x0) / 1.194328566955879 == pytest.approx(4413, abs=0.01)
    assert (y1 - y0) / 1.194328566955879 == pytest.approx(7917, abs=0.01)
    assert 29.9 < s < n < 30.3 and 30.8 < w < e < 31.6
    boxes = [d.bbox for d in city_districts(size_px=None)]
    for i in range(7):  # no two districts overlap
        for j in range(i + 1, 7):
            a, b = boxes[i], boxes[j]
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (i, j)


def test_server_urls(city):
    spec = city.districts[0]
    t = centre_tile(spec, 17)
    http = urllib3.PoolManager(timeout=10, retries=False)
    with TileServer(city.tile_bytes) as srv:
        base = f"http://127.0.0.1:{srv.port}"
        xyz = http.request("GET", f"{base}/17/{t.x}/{t.y}.jpg")
        tms = http.request("GET", f"{base}/tms/17/{t.x}/{(1 << 17) - 1 - t.y}.png")
        quad = http.request("GET", f"{base}/quadkey/{mercantile.quadkey(t)}.jpeg")
        assert xyz.status == tms.status == quad.status == 200
        assert xyz.headers["Content-Type"] == "image/jpeg"
        assert xyz.data == tms.data == quad.data
        assert http.request("GET", f"{base}/17/0/0.jpg").status == 404  # outside the city
        for bad in ("/", "/17/1/2/3.jpg", "/99/1/1.jpg", "/3/9/9.jpg", "/quadkey/0124.jpg", "/../etc/passwd"):
            assert http.request("GET", base + bad).status == 404, bad


def test_parse_tile_path():
    assert parse_tile_path("/3/1/2.png") == mercantile.Tile(1, 2, 3)
    assert parse_tile_path("/tms/3/1/5.png") == mercantile.Tile(1, 2, 3)
    assert parse_tile_path("/quadkey/012.png") == mercantile.quadkey_to_tile("012")
    assert parse_tile_path("/3/8/1.png") is None
