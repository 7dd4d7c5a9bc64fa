"""DistrictMap, the one reader of district maps, on the four kinds of GeoTIFF mask; the samplers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rasterio
from affine import Affine
from conftest import MASK_KINDS, make_map
from pyproj import Geod, Transformer
from rasterio.windows import Window

from geotiles.errors import InvalidParameter, RasterError
from geotiles.maps import DistrictMap
from geotiles.samplers import (
    BalancedSampler,
    GridSampler,
    JitteredSampler,
    RandomSampler,
)

HOLE = (0, 40, 0, 50)  # rows 0-40, cols 0-50 are invalid


@pytest.fixture(params=MASK_KINDS)
def kind(request):
    return request.param


@pytest.fixture
def holey(tmp_path, kind):
    return make_map(tmp_path / f"{kind}.tif", 160, 120, seed=3, hole=HOLE, mask=kind)


def test_mask_kind_and_validity(holey, kind):
    with DistrictMap(holey) as m:
        assert m.mask_kind == kind and m.shape == (120, 160)
        valid = m.valid_mask()
        if kind == "none":  # no mask: every pixel inside the map is valid, black or not
            assert valid.all()
        else:
            assert not valid[:40, :50].any() and valid[40:].all() and valid[:, 50:].all()
        rgb, v = m.read(Window(40, 30, 40, 40))
        assert rgb.dtype == np.uint8 and rgb.shape == (3, 40, 40)
        assert (v == valid[30:70, 40:80]).all()
        with rasterio.open(holey) as ds:  # pixels as rasterio reads them, where valid
            assert (rgb == ds.read((1, 2, 3), window=Window(40, 30, 40, 40))).all()


def test_windows_past_the_edges_are_invalid_there(holey, kind):
    with DistrictMap(holey) as m:
        rgb, v = m.read(Window(120, 100, 60, 40))  # 20 columns and 20 rows hang outside
        assert v[:20, :40].all() and not v[20:].any() and not v[:, 40:].any()
        assert (rgb[:, 20:] == 0).all() and (rgb[:, :, 40:] == 0).all()
        assert m.read(Window(-500, -500, 10, 10))[1].sum() == 0
        # boundless on all sides at a coarser output: inside is valid for every kind of mask
        _, v = m.read(Window(-80, -60, 320, 240), (24, 32))
        assert v[8:16, 18:24].all() and not v[:5].any() and not v[:, :7].any()


def test_valid_share_per_cell(holey, kind):
    with DistrictMap(holey) as m:
        share = m.valid_share(20.0, 6, 8)  # 20 px cells: the hole is cells [0, 2) x [0, 2.5)
        assert share.dtype == np.float32 and share.shape == (6, 8)
        if kind == "none":
            assert (share == 1).all()  # not 1/255: the defect of read_masks(boundless=True)
        else:
            assert (share[:2, :2] == 0).all() and share[:2, 2] == pytest.approx(0.5) and (share[2:] == 1).all()
        beyond = m.valid_share(30.0, 5, 6)  # the last row and column of cells reach past the map
        assert beyond[4, 0] == 0 and beyond[0, 5] == pytest.approx(1 / 3 if kind == "none" else 1 / 3, abs=0.01)


def test_nodata_is_per_pixel_not_per_band(tmp_path):
    data = np.full((3, 40, 40), 90, np.uint8)
    data[0, :, :20] = 0  # red is 0 on the left half, but green and blue are not: still valid
    data[:, :10, :10] = 0  # black in every band: nodata
    p = make_map(tmp_path / "n.tif", 40, 40, mask="nodata", data=data)
    with DistrictMap(p) as m:
        v = m.valid_mask()
        assert not v[:10, :10].any() and v[10:, :20].all() and v.sum() == 40 * 40 - 100


def test_georeferencing_matches_rasterio_and_pyproj(tmp_path):
    p = make_map(tmp_path / "utm.tif", 100, 80, crs="EPSG:32636", origin=(330_000.0, 3_330_000.0), res=2.0)
    with DistrictMap(p) as m, rasterio.open(p) as ds:
        x, y = m.xy([0, 10.5], [0, 20.25])
        assert (x[1], y[1]) == pytest.approx(ds.transform @ (10.5, 20.25))
        lon, lat = m.lonlat(50, 40)
        want = Transformer.from_crs("EPSG:32636", "EPSG:4326", always_xy=True).transform(*(ds.transform @ (50, 40)))
        assert (float(lon), float(lat)) == pytest.approx(want)
        assert m.gsd_m == pytest.approx(2.0, rel=2e-3)  # UTM metres are ground metres, near the scale factor
        assert m.window_transform(Window(10, 20, 5, 5)) == ds.window_transform(Window(10, 20, 5, 5))
        cx, cy = m.window_centre(10, 20, 30)
        assert (float(cx), float(cy)) == pytest.approx(ds.transform @ (25, 35))


def test_web_mercator_gsd_is_ground_metres(tmp_path):
    # 1.19 Web Mercator metres per pixel at Cairo are about 1.03 ground metres
    p = make_map(tmp_path / "wm.tif", 64, 64, res=1.194328566955879, origin=(3_480_000.0, 3_500_000.0))
    with DistrictMap(p) as m:
        lon, lat = m.lonlat(32, 32)
        step = Geod(ellps="WGS84").inv(*m.lonlat(32, 32), *m.lonlat(33, 32))[2]
        assert m.gsd_m == pytest.approx(1.194328566955879 * np.cos(np.radians(float(lat))), rel=5e-3)
        assert m.gsd_m == pytest.approx(step, rel=5e-3)


def test_thumbnail_paints_masked_pixels(holey, kind):
    with DistrictMap(holey) as m:
        t = m.thumbnail(80, background=255)
        assert t.shape == (60, 80, 3)
        assert (t[:18, :22] == 255).all() == (kind != "none")


@pytest.mark.parametrize("case", ["missing", "nogeo", "two-bands", "corrupt"])
def test_bad_maps_are_refused(tmp_path, case):
    p = tmp_path / "bad.tif"
    if case == "nogeo":
        with rasterio.open(p, "w", driver="GTiff", width=8, height=8, count=3, dtype="uint8") as ds:
            ds.write(np.zeros((3, 8, 8), np.uint8))
    elif case == "two-bands":
        with rasterio.open(p, "w", driver="GTiff", width=8, height=8, count=2, dtype="uint8", crs="EPSG:3857",
                           transform=Affine(1, 0, 0, 0, -1, 10)) as ds:
            ds.write(np.zeros((2, 8, 8), np.uint8))
    elif case == "corrupt":
        good = make_map(tmp_path / "good.tif", 64, 64)
        p.write_bytes(good.read_bytes()[:900])
    with pytest.raises(RasterError):
        with DistrictMap(p) as m:
            m.read()


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The pixels (3, H, W) of one 640 px synthetic district (reference rendering)."""
    from geotiles import fetch
    from geotiles.synthetic import SyntheticCity

    spec = next(s for s in SyntheticCity("synthetic7", "reference", 640).districts if s.slug == "heliopolis")
    src = tmp_path_factory.mktemp("src") / "src.tif"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DUS_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        fetch("synthetic:synthetic7/reference@640", src, bbox=spec.bbox, zoom=17, crop=True)
    with rasterio.open(src) as ds:
        return ds.read()


def test_every_stage_reads_every_kind_of_map(tmp_path, run_dus, kind, rendered):
    """patches, index, evaluate-retrieval and locate (refined) on a map with a masked corner."""
    import cv2

    data = rendered
    folder = tmp_path / "heliopolis"
    folder.mkdir()
    ref = make_map(folder / "reference.tif", data.shape[2], data.shape[1], data=data, hole=(0, 120, 0, 120),
                   mask=kind, res=1.194328566955879, origin=(3_480_000.0, 3_500_000.0))
    code, out, err = run_dus(["patches", ref, "-o", tmp_path / "p.h5", "--window", "200", "--stride", "100", "--json"])
    assert code == 0, err
    skipped = json.loads(out)["skipped_masked"]
    assert skipped == (0 if kind == "none" else 3)  # the windows over 5% on the corner, unless nothing is masked
    store = tmp_path / "s.h5"
    code, _, err = run_dus(["index", ref, "-o", store, "--window", "300", "--stride", "60", "-q"])
    assert code == 0, err
    code, _, err = run_dus(["evaluate-retrieval", "--store", store, "--query-map", ref, "--per-district", "2",
                            "--no-refine", "--out-dir", tmp_path / "ev", "-q"])
    assert code == 0, err
    r = json.loads((tmp_path / "ev" / "retrieval.json").read_text())["districts"]["heliopolis"]["retrieval"]
    assert r["count"] == 2 and r["median_m"] < 40  # the reference against itself
    png = tmp_path / "q.png"
    cv2.imwrite(str(png), cv2.cvtColor(np.ascontiguousarray(data[:, 250:560, 260:570].transpose(1, 2, 0)),
                                       cv2.COLOR_RGB2BGR))
    with DistrictMap(ref) as m:
        gsd = m.gsd_m
        tlon, tlat = m.lonlat(260 + 155, 250 + 155)
    code, out, err = run_dus(["locate", "--store", store, png, "--gsd", gsd, "--heading", "0", "--refine",
                              "-o", tmp_path / "p.geojson"])
    assert code == 0, err
    lon, lat = json.loads((tmp_path / "p.geojson").read_text())["features"][0]["geometry"]["coordinates"]
    assert Geod(ellps="WGS84").inv(tlon, tlat, lon, lat)[2] < 5


def test_samplers_keep_only_valid_windows():
    valid = np.ones((100, 120), bool)
    valid[:30, :30] = False
    grid = GridSampler(window=20, stride=10, max_masked=0.0).sample(valid)
    assert grid.skipped > 0 and len(grid) + grid.skipped == 9 * 11
    for r, c in grid.positions:
        assert valid[r:r + 20, c:c + 20].all()
    jit = JitteredSampler(window=20, stride=10, jitter=4, seed=1, max_masked=0.0).sample(valid)
    again = JitteredSampler(window=20, stride=10, jitter=4, seed=1, max_masked=0.0).sample(valid)
    assert (jit.positions == again.positions).all() and jit.positions.max(0)[0] <= 80
    rnd = RandomSampler(window=20, count=15, seed=2, max_masked=0.0).sample(valid)
    assert len(rnd) == 15 and all(valid[r:r + 20, c:c + 20].all() for r, c in rnd.positions)
    assert not (rnd.positions == RandomSampler(window=20, count=15, seed=3).sample(valid).positions).all()
    bal = BalancedSampler(window=20, target=12, max_masked=0.0).sample(valid)
    assert abs(len(bal) - 12) <= 3 and bal.stride > 10
    with pytest.raises(InvalidParameter):
        GridSampler(window=20, stride=0)
    with pytest.raises(InvalidParameter):
        GridSampler(window=20, stride=5, max_masked=1.5)
