"""Feature stores, retrieval, refinement, errors in metres and GeoJSON positions."""

from __future__ import annotations

import json

import h5py
import jsonschema
import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from geotiles.geodesy import geodesic_m, to_lonlat
from geotiles.maps import DistrictMap
from localize.backbones import load_backbone
from localize.errors import PreprocessingMismatch, QueryError, StoreError
from localize.features import Grid, dense_features, patch_features
from localize.featurestore import FeatureStore, StoreOptions, build_store
from localize.locate import Locator
from localize.queries import gsd_from_camera
from localize.structure import describe_map
from localize.views import to_network


@pytest.fixture(scope="module")
def maps(heliopolis):
    return heliopolis


@pytest.fixture(scope="module")
def store(maps, vgg, tmp_path_factory):
    return build_store(maps["reference"], tmp_path_factory.mktemp("st") / "ref.h5", vgg, district="heliopolis").path


def cut(path, col, row, size=500):
    with DistrictMap(path) as m:
        rgb, _ = m.read(Window(col, row, size, size))
        lon, lat = m.lonlat(col + size / 2, row + size / 2)
        return rgb.transpose(1, 2, 0), m.gsd_m, float(lon), float(lat)


def test_store_layout_and_records(store, maps):
    with h5py.File(store) as h5:
        a = h5.attrs
        assert a["format"] == "dus-feature-store" and a["tap"] == "block4_pool" and a["window_px"] == 500
        assert json.loads(a["backbone"])["weights"] == "packaged"
        assert h5["descriptors"].dtype == np.float16
        n = len(h5["descriptors"])
        assert h5["cells"].shape == (n, 2) and len(h5["lon"]) == n
    with FeatureStore(store) as st, rasterio.open(maps["reference"]) as ds:
        assert st.meta.crs == ds.crs.to_wkt() and st.transform == ds.transform
        # 100,352 float32 values per window in the paper: at least 40x less here
        assert st.bytes_per_patch * 40 <= 100_352 * 4
        # every window centre is its cell position, through the map's own transform
        k = len(st) // 2
        (col, row), = st.upper_left_px(k)
        x, y = ds.transform @ (col + 250, row + 250)
        assert (x, y) == pytest.approx((st.x[k], st.y[k]))
        d = np.linalg.norm(st.descriptors, axis=1)
        assert np.allclose(d, 1, atol=1e-2)


def test_store_keeps_the_orientation_field(store, maps):
    with h5py.File(store) as h5:
        assert h5.attrs["structure_cell_px"] == 5.0  # 100 cells across a 500 px window
        re, valid = h5["structure/re"], h5["structure/valid"]
        assert re.dtype == np.float16 and re.shape == valid.shape == (154, 154)  # ceil(768 / 5)
        assert (valid[:153, :153] == 255).all() and (valid[153] < 255).all()  # the last cells reach past the map
    with FeatureStore(store) as st, DistrictMap(maps["reference"]) as m:
        fresh = describe_map(m, 500)
        assert np.abs(st.structure.field - fresh.field).max() < 2e-3  # float16 on disk
        assert st.structure.cell_px == fresh.cell_px


def test_structure_candidates_join_the_descriptor_ones(store, maps, vgg, tmp_path):
    img, gsd, lon, lat = cut(maps["query"], 200, 210)
    with FeatureStore(store) as st, Locator([st], vgg, top_k=3, refine=True) as loc:
        cands = loc.locate(img, gsd, heading_deg=0)
        assert {c.source for c in cands} == {"descriptor", "structure"}
        assert 3 < len(cands) <= 6
        best = cands[0]
        assert geodesic_m(lon, lat, best.lon, best.lat) < 10 and best.structure > 0.3
        # every candidate scored by both: the structure where it ended, the descriptor's cosine
        assert all(c.structure is None or -1 <= c.structure <= 1 for c in cands)
        assert all(np.isfinite(c.score) for c in cands)
        assert loc.locate(img, gsd, heading_deg=0)[0].to_dict() == best.to_dict()  # deterministic
        # without refinement there is nothing to verify a structure peak with: descriptors only
        plain = Locator([st], vgg, top_k=3).locate(img, gsd, heading_deg=0)
        assert {c.source for c in plain} == {"descriptor"} and len(plain) == 3
    # a store made before version 3 has no field: it still refines, on descriptor candidates
    old = tmp_path / "v2.h5"
    old.write_bytes(store.read_bytes())
    with h5py.File(old, "a") as h5:
        del h5["structure"]
        h5.attrs["version"] = 2
    with FeatureStore(old) as st, Locator([st], vgg, top_k=3, refine=True) as loc:
        assert st.structure is None
        cands = loc.locate(img, gsd, heading_deg=0)
        assert {c.source for c in cands} == {"descriptor"} and cands[0].structure is None
        assert geodesic_m(lon, lat, cands[0].lon, cands[0].lat) < 10


def test_query_cut_from_reference_is_found_in_place(store, maps, vgg):
    with FeatureStore(store) as st, Locator([st], vgg, top_k=3) as loc:
        stride = st.meta.stride_px
        for k in (0, len(st) // 3, len(st) - 1):
            (col, row), = st.upper_left_px(k)
            img, gsd, lon, lat = cut(maps["reference"], int(round(col)), int(round(row)))
            best = loc.locate(img, gsd, heading_deg=0)[0]
            err = float(geodesic_m(lon, lat, best.lon, best.lat))
            assert err <= 0.71 * gsd, err  # the same window, up to rounding its corner to whole pixels
            # between grid positions: within half a stride on each axis
            img, gsd, lon, lat = cut(maps["reference"], int(round(col)) + 9, int(round(row)))
            if img.shape[:2] == (500, 500):
                best = loc.locate(img, gsd, heading_deg=0)[0]
                assert geodesic_m(lon, lat, best.lon, best.lat) <= 0.75 * stride * gsd


def test_unknown_heading_is_recovered(store, maps, vgg):
    with FeatureStore(store) as st, Locator([st], vgg, top_k=3) as loc:
        img, gsd, lon, lat = cut(maps["reference"], 100, 150)
        best = loc.locate(np.rot90(img, 1).copy(), gsd)[0]  # turned anticlockwise: its top points east
        assert best.heading_deg == 90.0
        assert geodesic_m(lon, lat, best.lon, best.lat) <= st.meta.stride_px * gsd


def test_refinement_reaches_metres_across_providers(store, maps, vgg):
    errs, raw = [], []
    with FeatureStore(store) as st, Locator([st], vgg, top_k=3, refine=True) as loc:
        for col, row in [(40, 60), (200, 210), (230, 20)]:
            img, gsd, lon, lat = cut(maps["query"], col, row)
            cands = loc.locate(img, gsd, heading_deg=0)
            best, top = cands[0], max(cands, key=lambda c: c.score)
            assert best.refined and best.rank == 1
            errs.append(float(geodesic_m(lon, lat, best.lon, best.lat)))
            raw.append(float(geodesic_m(lon, lat, top.retrieved_lon, top.retrieved_lat)))
    # the query rendering is misregistered by 4.3 m on purpose: refined errors sit just above it
    assert np.median(errs) <= 6.0, errs
    assert np.median(errs) < np.median(raw)


def test_candidates_refined_onto_one_place_are_one_answer():
    """Retrieval windows apart may refine onto one place: the better-supported answer stays, the
    other goes (a lost frame would count them as two places, or a tie); an answer cut off the
    image's centre is compared by the image's centre; unrefined candidates and the order stay."""
    from localize.search import Candidate, one_per_place

    def cand(col, row, support, refined=True, offset=None):
        return Candidate("d", 0.0, 0.0, 0.0, 0.0, col, row, 0.0, 0.5, 0, refined, support=support,
                         offset_px=offset)

    a, b, c = cand(100, 100, 0.5), cand(110, 104, 0.6), cand(300, 100, 0.3)
    loose = cand(105, 100, None, refined=False)
    cut = cand(200, 100, 0.4, offset=(-95.0, 0.0))  # its image's centre lies at 295: c's place
    assert one_per_place([a, b, c, loose], 30.0) == [b, c, loose]
    assert one_per_place([a, c, cut], 30.0) == [a, cut]
    assert one_per_place([a, b, c], 5.0) == [a, b, c]  # 10.8 px apart is two places at 5 px


def test_dense_features_match_per_patch_ones(maps, vgg):
    g = Grid(500, 224, 16)
    with DistrictMap(maps["reference"]) as m:
        dense = dense_features(vgg, m, g, "block4_pool")
        cells = np.array([[0, 0], [3, 5], [7, 7]])
        patch = patch_features(vgg, m, g, "block4_pool", cells).astype(np.float32)
    n = g.window_cells
    for (r, c), p in zip(cells, patch):
        d = dense[:, r:r + n, c:c + n].astype(np.float32).ravel()
        cos = d @ p.ravel() / np.linalg.norm(d) / np.linalg.norm(p)
        assert cos > 0.8, cos  # borders differ (zero padding at a patch's edge); the inside agrees


def test_flat_store_and_faiss(maps, vgg, tmp_path):
    flat = build_store(maps["reference"], tmp_path / "flat.h5", vgg,
                       StoreOptions(descriptor="flat", stride_px=100, faiss_index="flat"))
    with FeatureStore(flat.path) as st:
        assert st.descriptors.shape[1] == 512 * 14 * 14 and st.bytes_per_patch == 100_352 * 4
        q = st.descriptors[[3]]
        i_exact, s_exact = st.search(q, 3, use_faiss=False)
        i_faiss, s_faiss = st.search(q, 3, use_faiss=True)
        assert i_exact[0, 0] == i_faiss[0, 0] == 3 and s_exact[0, 0] == pytest.approx(0, abs=1e-2)


def test_store_refuses_other_backbone(store):
    lite = load_backbone("efficientnet-lite0")
    with FeatureStore(store) as st:
        with pytest.raises(PreprocessingMismatch):
            Locator([st], lite)


@pytest.mark.parametrize("damage", ["truncate", "junk", "not-a-store"])
def test_corrupt_store_is_refused(store, tmp_path, damage, run_dus):
    bad = tmp_path / "bad.h5"
    data = store.read_bytes()
    if damage == "truncate":
        bad.write_bytes(data[: len(data) // 2])
    elif damage == "junk":
        bad.write_bytes(b"\x89HDF junk" * 100)
    else:
        with h5py.File(bad, "w") as h5:
            h5["x"] = np.zeros(3)
    with pytest.raises(StoreError):
        FeatureStore(bad)
    img = tmp_path / "q.png"
    import cv2

    cv2.imwrite(str(img), np.zeros((500, 500, 3), np.uint8))
    code, _, err = run_dus(["locate", "--store", str(bad), str(img), "--gsd", "1", "-o", str(tmp_path / "p.geojson")])
    assert code == 2 and "Traceback" not in err and err.count("\n") == 0
    assert not (tmp_path / "p.geojson").exists()


def test_geodesic_errors_against_known_distances():
    # one degree of latitude at the equator, and of longitude at 60 N, on WGS84
    assert geodesic_m(0, 0, 0, 1) == pytest.approx(110_574.4, abs=0.5)
    assert geodesic_m(0, 60, 1, 60) == pytest.approx(55_800.0, rel=2e-3)
    assert geodesic_m(31.2, 30.0, 31.2, 30.0) == 0
    # Web Mercator metres are not ground metres: 1000 mercator units at Cairo are ~866 m
    lon, lat = to_lonlat("EPSG:3857", [3_480_000, 3_481_000], [3_500_000, 3_500_000])
    assert geodesic_m(lon[0], lat[0], lon[1], lat[1]) == pytest.approx(1000 * np.cos(np.radians(lat[0])), rel=1e-3)


def test_camera_gsd_matches_paper():
    # the paper's 94 degree camera at 333 m covers about 714 m
    assert gsd_from_camera(333, 94, 1000) * 1000 == pytest.approx(714, abs=1)
    with pytest.raises(QueryError):
        gsd_from_camera(-1, 94, 100)


def test_small_query_is_refused(store):
    with FeatureStore(store) as st:
        with pytest.raises(QueryError, match="covers"):
            to_network(np.zeros((300, 300, 3), np.uint8), st.gsd_m, st, 0)


RFC7946_POINT_OR_POLYGON = {
    "type": "object", "required": ["type", "features"],
    "properties": {"type": {"const": "FeatureCollection"}, "features": {"type": "array", "items": {
        "type": "object", "required": ["type", "geometry", "properties"],
        "properties": {"type": {"const": "Feature"}, "geometry": {"oneOf": [
            {"type": "object", "required": ["type", "coordinates"], "properties": {
                "type": {"const": "Point"},
                "coordinates": {"type": "array", "minItems": 2, "maxItems": 3,
                                "prefixItems": [{"minimum": -180, "maximum": 180}, {"minimum": -90, "maximum": 90}]}}},
            {"type": "object", "required": ["type", "coordinates"], "properties": {
                "type": {"const": "Polygon"},
                "coordinates": {"type": "array", "items": {"type": "array", "minItems": 4, "items": {
                    "type": "array", "minItems": 2, "prefixItems": [{"minimum": -180, "maximum": 180},
                                                                   {"minimum": -90, "maximum": 90}]}}}}}]}}}}},
}


def test_cli_locate_writes_rfc7946(store, maps, tmp_path, run_dus):
    with rasterio.open(maps["query"]) as ds:
        prof = ds.profile | {"width": 520, "height": 520, "transform": ds.window_transform(Window(120, 100, 520, 520))}
        data = ds.read(window=Window(120, 100, 520, 520))
        truth = to_lonlat(ds.crs, *(prof["transform"] @ (260, 260)))
    q = tmp_path / "q.tif"
    with rasterio.open(q, "w", **{k: v for k, v in prof.items() if k not in ("blockxsize", "blockysize", "tiled")}) as out:
        out.write(data)
    code, out, err = run_dus(["locate", "--store", str(store), str(q), "--heading", "0", "--refine",
                                      "--footprint", "-o", str(tmp_path / "p.geojson")])
    assert code == 0, err
    doc = json.loads((tmp_path / "p.geojson").read_text())
    jsonschema.validate(doc, RFC7946_POINT_OR_POLYGON)
    point, poly = doc["features"]
    lon, lat = point["geometry"]["coordinates"]
    assert 31.0 < lon < 32.0 and 29.5 < lat < 30.5  # lon first: Cairo
    p = point["properties"]
    assert p["refined"] and p["error_m"] == pytest.approx(float(geodesic_m(truth[0], truth[1], lon, lat)), abs=0.01)
    assert p["error_m"] < 10
    assert p["source"] in ("descriptor", "structure") and -1 <= p["structure"] <= 1
    # north-up, the upper-left corner is off by as much as the centre
    assert p["upper_left_error_m"] == pytest.approx(p["error_m"], abs=1.5)
    ring = poly["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and len(ring) >= 5
    r = np.array(ring)
    assert 0.5 * np.sum(r[:-1, 0] * r[1:, 1] - r[1:, 0] * r[:-1, 1]) > 0  # exterior ring counter-clockwise
    assert json.loads(out)["error_m"] == pytest.approx(p["error_m"], abs=0.01)


def test_footprint_side_in_ground_metres(store):
    with FeatureStore(store) as st:
        fp = st.georef.footprint(0, 0, 500)
        ring = np.array(fp["coordinates"][0])
        side = geodesic_m(ring[0, 0], ring[0, 1], ring[4, 0], ring[4, 1])
        assert side == pytest.approx(500 * st.gsd_m, rel=5e-3)


def test_cli_index_and_evaluate_retrieval(maps, tmp_path, run_dus):
    s = tmp_path / "s.h5"
    code, out, err = run_dus(["index", str(maps["reference"]), "-o", str(s), "--stride", "72", "-q"])
    assert code == 0, err
    code, out, err = run_dus(["evaluate-retrieval", "--store", str(s), "--query-map", str(maps["query"]),
                                      "--per-district", "3", "--no-refine", "--out-dir", str(tmp_path / "ev"), "-q"])
    assert code == 0, err
    res = json.loads((tmp_path / "ev" / "retrieval.json").read_text())
    r = res["districts"]["heliopolis"]["retrieval"]  # named after the map (its catalog folder) by default
    assert r["count"] == 3 and r["mean_m"] < 100
    assert "| heliopolis |" in (tmp_path / "ev" / "retrieval.md").read_text()
    pos = json.loads((tmp_path / "ev" / "positions.geojson").read_text())
    jsonschema.validate(pos, RFC7946_POINT_OR_POLYGON)
    assert len(pos["features"]) == 3
    code, _, err = run_dus(["index", str(tmp_path / "absent.tif"), "-o", str(tmp_path / "x.h5")])
    assert code == 2 and "no such map" in err and not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("case", ["no-scale", "altitude-without-fov", "unpaired", "tiny-image"])
def test_cli_bad_query_input(store, maps, tmp_path, run_dus, case):
    import cv2

    png = tmp_path / "q.png"
    cv2.imwrite(str(png), np.zeros((200 if case == "tiny-image" else 600,) * 2 + (3,), np.uint8))
    out = tmp_path / "p.geojson"
    args = {
        "no-scale": ["locate", "--store", str(store), str(png), "-o", str(out)],
        "altitude-without-fov": ["locate", "--store", str(store), str(png), "--altitude", "300", "-o", str(out)],
        "unpaired": ["evaluate-retrieval", "--store", str(store), "--store", str(store), "--query-map",
                     str(maps["query"]), "--out-dir", str(tmp_path / "ev")],
        "tiny-image": ["locate", "--store", str(store), str(png), "--gsd", "1.0", "-o", str(out)],
    }[case]
    code, _, err = run_dus(args)
    assert code == 2 and "Traceback" not in err and err.count("\n") == 0, err
    assert not out.exists() and not (tmp_path / "ev").exists()
