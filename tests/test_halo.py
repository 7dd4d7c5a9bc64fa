"""Halo maps: a district map grown by a margin filled from its neighbours' maps, and the stores on them."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from conftest import make_map
from rasterio.warp import calculate_default_transform, reproject
from rasterio.windows import Window

from geotiles.errors import InvalidParameter, OutputError
from geotiles.halo import write_halo
from geotiles.maps import DistrictMap

RES, X0, Y0 = 1.19, 3_490_000.0, 3_510_000.0
W, H, M = 64, 48, 20


def _reprojected(src, dst, crs):
    """``src`` warped (nearest) into ``crs``, with its mask."""
    with rasterio.open(src) as s:
        t, w, h = calculate_default_transform(s.crs, crs, s.width, s.height, *s.bounds)
        data = np.zeros((3, h, w), np.uint8)
        mask = np.zeros((h, w), np.uint8)
        reproject(s.read(), data, src_transform=s.transform, src_crs=s.crs, dst_transform=t, dst_crs=crs)
        reproject(s.dataset_mask(), mask, src_transform=s.transform, src_crs=s.crs, dst_transform=t, dst_crs=crs)
        profile = {**s.profile, "crs": crs, "transform": t, "width": w, "height": h}
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True), rasterio.open(dst, "w", **profile) as d:
        d.write(data)
        d.write_mask(mask)
    return dst


def test_halo_takes_the_neighbours_pixels_where_the_map_has_none(tmp_path):
    own = make_map(tmp_path / "own.tif", W, H, seed=1, hole=(0, 6, 0, 10))
    # east overlaps the map's last 4 columns, where the map's own pixels must win
    east = make_map(tmp_path / "east.tif", 44, H, seed=2, origin=(X0 + (W - 4) * RES, Y0), hole=(0, 5, 0, 12))
    # a neighbour to the south in another CRS, one colour (so any resampling of it keeps it)
    flat = np.zeros((3, 30, W), np.uint8) + np.array([10, 200, 30], np.uint8)[:, None, None]
    south3857 = make_map(tmp_path / "s3857.tif", W, 30, origin=(X0, Y0 - H * RES), data=flat)
    south = _reprojected(south3857, tmp_path / "south.tif", "EPSG:32636")
    s = write_halo(own, [east, south], M, tmp_path / "halo.tif")
    assert s.margin_px == M and s.neighbours == (str(east), str(south))
    with DistrictMap(tmp_path / "halo.tif") as h, DistrictMap(own) as o, DistrictMap(east) as e:
        # grown east and south only (the UTM map's extent may reach a pixel or two west)
        dc, dr, w, hh = h.district_window
        assert (w, hh, dr) == (W, H, 0) and 0 <= dc <= 3 and o.district_window is None
        assert h.shape == (H + M, dc + W + M)
        assert np.allclose(h.lonlat(dc, dr), o.lonlat(0, 0), rtol=0, atol=1e-9)
        rgb, valid = h.read(resampling=rasterio.enums.Resampling.nearest)
        want, ok = o.read()
        inner = (slice(None), slice(0, H), slice(dc, dc + W))
        # the district's own pixels win; its hole, where no neighbour has pixels, stays masked
        assert (rgb[inner][:, ok] == want[:, ok]).all() and (valid[:H, dc:dc + W] == ok).all()
        # east: copied exactly past the map, its own hole masked
        erg, eok = e.read(Window(4, 0, M, H))
        assert (rgb[:, :H, dc + W:][:, eok] == erg[:, eok]).all()
        assert not valid[:5, dc + W:dc + W + 8].any() and valid[5:H, dc + W:].all()
        # south, from UTM: its colour below the map; nowhere else (west, the corner) any pixel
        below = rgb[:, H + 2:, dc + 2:dc + W - 2]
        assert valid[H + 2:, dc + 2:dc + W - 2].all() and (below == flat[:, :1, :1]).all()
        assert not valid[:, :dc].any() and not valid[H + 2:, dc + W + 2:].any()
        assert s.filled_px == valid.sum() - ok.sum()


def test_bad_halos_are_refused(tmp_path):
    own = make_map(tmp_path / "own.tif", W, H)
    with pytest.raises(InvalidParameter):
        write_halo(own, [], 0, tmp_path / "a.tif")
    write_halo(own, [], 4, tmp_path / "a.tif")
    with pytest.raises(OutputError):
        write_halo(own, [], 4, tmp_path / "a.tif")
    with DistrictMap(tmp_path / "a.tif") as h, DistrictMap(own) as o:  # no neighbour: the map as it was
        assert h.shape == o.shape and h.district_window == (0, 0, W, H) and (h.read()[0] == o.read()[0]).all()


def test_adjoining_districts_stores_reach_across_their_border(demo_flight):
    """The demo's two adjoining districts: each store is built on a halo map of the other's
    pixels, holds windows centred on the far side of the border, and owns only its own half."""
    from catalog.build import HALO_WINDOWS
    from catalog.store import DistrictCatalog
    from localize.featurestore import FeatureStore

    out, r = demo_flight
    cat = DistrictCatalog.open(out / "flight-catalog")
    (a, b) = (cat.district(s) for s in r["districts"])
    stores = {}
    for d in (a, b):
        art = d.artefacts["reference-halo"]
        assert art.provenance["parameters"]["neighbours"] == {(b if d is a else a).slug:
                                                              (b if d is a else a).artefacts["reference-map"].sha256}
        stores[d.slug] = st = FeatureStore(next(v.path for k, v in d.artefacts.items() if k.startswith("store-")))
        assert st.meta.map.endswith("reference-halo.tif") and st.meta.district_window is not None
        margin = art.provenance["parameters"]["margin_px"]
        assert margin == pytest.approx(HALO_WINDOWS * st.meta.window_px, abs=1)
    for d in (a, b):
        other = stores[(b if d is a else a).slug]
        st = stores[d.slug]
        owned = np.array([st.owns(lo, la) for lo, la in zip(st.lon, st.lat)])
        theirs = np.array([other.owns(lo, la) for lo, la in zip(st.lon, st.lat)])
        assert owned.any() and theirs.any() and not (owned & theirs).any()  # windows centred over the border
        assert (owned | theirs).all()


def test_the_halo_stage_builds_where_districts_adjoin_and_only_there(tmp_path):
    from catalog.build import build
    from catalog.store import DistrictCatalog

    a = make_map(tmp_path / "a.tif", W, H, seed=1)
    b = make_map(tmp_path / "b.tif", W, H, seed=2, origin=(X0 + W * RES, Y0))  # east of a, edge to edge
    far = make_map(tmp_path / "far.tif", W, H, seed=3, origin=(X0 + 5000.0, Y0))
    lone = tmp_path / "lone"
    DistrictCatalog.init(lone).add_maps("far", "Far", {"reference": far, "query": far})
    assert build(lone, stages=["halo"]).built == []  # no neighbour: nothing to do, and not an error
    root = tmp_path / "cat"
    cat = DistrictCatalog.init(root)
    for slug, path in (("a", a), ("b", b), ("far", far)):
        cat.add_maps(slug, slug.title(), {"reference": path, "query": path})
    assert sorted(build(root, stages=["halo"]).built) == ["a/reference-halo", "b/reference-halo"]
    assert build(root, stages=["halo"]).built == []
    cat = DistrictCatalog.open(root)
    with DistrictMap(cat.district("a").artefacts["reference-halo"].path) as h, DistrictMap(b) as m:
        assert h.district_window == (0, 0, W, H) and h.width == 2 * W  # grown east by all of b (under the margin)
        assert (h.read(Window(W, 0, W, H))[0] == m.read()[0]).all()
    assert "reference-halo" not in cat.district("far").artefacts
