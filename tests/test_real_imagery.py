"""Real imagery (../shared/data; skipped without it): OpenAerialMap towns, and the NAIP 2010/2020 pair."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from conftest import SHARED, pyramid_bbox

from geotiles import fetch
from geotiles.downloader import DownloadOptions
from geotiles.ingest import resample_map
from geotiles.maps import DistrictMap
from geotiles.patches import write_patches
from geotiles.server import TileServer
from geotiles.sources import directory_source
from localize.backbones import load_backbone
from localize.classifier import train_classifier

TOWNS = ["zanzibar", "kampala", "kathmandu", "virac", "nairobi"]


@pytest.fixture(scope="module")
def town_maps(tmp_path_factory):
    if not (SHARED / "oam").is_dir():
        pytest.skip("../shared/data/oam is absent")
    out = tmp_path_factory.mktemp("oam")
    maps = {1.2: [], 0.6: []}
    for t in TOWNS:
        with TileServer(directory_source(SHARED / "oam" / t)) as srv:
            bbox, _ = pyramid_bbox(SHARED / "oam" / t, 19)
            fetch(srv.template(ext="png"), out / f"{t}.tif", bbox=bbox, zoom=19, crop=True, quiet=True,
                  options=DownloadOptions(cache_dir=out / "cache"))
        for m in maps:
            maps[m].append(resample_map(out / f"{t}.tif", out / f"{t}-{m}.tif", m))
    return maps


@pytest.mark.parametrize("gsd_m", [1.2, 0.6])
def test_town_classification_with_spatial_split(town_maps, tmp_path, gsd_m):
    for p in town_maps[gsd_m]:
        with DistrictMap(p) as m:
            assert m.gsd_m == pytest.approx(gsd_m, rel=0.01)
            assert not m.valid_mask().all()  # the gap between the tile blocks stays masked
    # 48 m windows; validation is a band of each town's rows, 40 m away from the training rows
    s = write_patches(town_maps[gsd_m], tmp_path / "p.h5", window_m=48, balance=60, split=0.3,
                      split_gap=int(40 / gsd_m), resize=224, names=TOWNS)
    with h5py.File(s.path) as h5:
        assert (h5["split"][:] == 1).sum() >= 30
    clf, hist = train_classifier(load_backbone("efficientnet-lite0"), s.path, views=2)
    # measured here: 58% at 1.2 m/px, 67% at 0.6 m/px (chance 20%); the areas are small
    assert hist["val_accuracy"] >= 0.4, hist["val_accuracy"]


def test_naip_structure_search_across_dates(shared_data):
    """The orientation field alone (no network) finds 2020 windows on the 2010 map."""
    from localize.evaluation import query_windows
    from localize.structure import describe_map, query_template

    naip = shared_data / "naip"
    with DistrictMap(naip / "m_4709963_se_14_1_20100629.tif") as m:
        sm = describe_map(m, 100)  # 500 m windows: one cell per 5 m pixel
        assert sm.cell_px == 1 and sm.shape == m.shape
        errs = []
        for pq in query_windows(naip / "m_4709963_se_14_1_20200831.tif", 100, 30, seed=3):
            best = sm.peaks(sm.scores(query_template(pq.image.rgb)), 1, 20)[0]
            col, row = m.georef.px(*pq.image.centre_lonlat())
            errs.append(float(np.hypot(best.col + 50 - col, best.row + 50 - row)) * m.gsd_m)
    errs = np.array(errs)
    # measured here: 95.8% within 100 m over seeds 3-5 (120 queries), 5.7 m median (whole 5 m cells)
    assert np.mean(errs <= 100) >= 0.85 and np.median(errs) <= 10, np.round(errs)


@pytest.mark.slow
def test_naip_cross_date_retrieval(shared_data, tmp_path):
    from localize.evaluation import Protocol, evaluate_retrieval
    from localize.featurestore import StoreOptions, build_store

    naip = shared_data / "naip"
    b = load_backbone("vgg16", "packaged")
    # 500 m windows (100 px at 5 m), 2010 as the reference, 2020 as the query
    # the stride is one block4 cell (7.1 px, 36 m): a dense store costs the same at any stride
    s = build_store(naip / "m_4709963_se_14_1_20100629.tif", tmp_path / "naip.h5", b,
                    StoreOptions(window_px=100, stride_px=7), district="naip")
    query_map = naip / "m_4709963_se_14_1_20200831.tif"
    r = evaluate_retrieval([(s.path, query_map)], b, per_district=20, refine=True)["results"]["all"]
    # measured here (3 seeds x 40 queries, README): refined median 2.5 m, 83% within 10 m; the rural
    # fields repeat and some lakes grew between the dates, so a few queries land far away
    assert r["retrieval"]["median_m"] <= 30, r
    assert r["refined"]["median_m"] <= 5 and r["refined"]["recall_10m"] >= 0.7, r
    assert r["refined"]["recall_100m"] >= 0.9, r  # 97.5% over 120 queries: structure candidates
    assert np.isfinite(r["refined"]["mean_m"])
    # turned to random headings, given exactly: sqrt(2)-wide queries
    r = evaluate_retrieval([(s.path, query_map)], b, per_district=10, refine=True, seed=1,
                           protocol=Protocol(rotate="known"))["results"]["all"]
    assert r["refined"]["median_m"] <= 8 and r["refined"]["recall_25m"] >= 0.6, r
    assert r["heading_error_deg"]["median"] <= 3, r


@pytest.mark.slow
def test_naip_flight_is_tracked(shared_data, tmp_path, run_dus):
    """A flight at the paper's camera (333 m, 94 degrees) over the NAIP 2020 map, tracked against
    the 2010 map, default faults: a catalog district from the two local GeoTIFFs, built with
    windows sized on the ground."""
    import csv
    import json

    naip = shared_data / "naip"
    ref, qry = naip / "m_4709963_se_14_1_20100629.tif", naip / "m_4709963_se_14_1_20200831.tif"
    cat = tmp_path / "cat"
    assert run_dus(["catalog", "init", "-c", cat])[0] == 0
    code, _, err = run_dus(["catalog", "add", "naip", "-c", cat, "--reference", ref, "--query", qry])
    assert code == 0, err
    code, _, err = run_dus(["build", "-c", cat, "--stage", "index", "-q"])
    assert code == 0, err
    from catalog.store import DistrictCatalog

    store = DistrictCatalog.open(cat).district("naip").artefacts["store-block4_pool"]
    assert store.provenance["parameters"]["window"] == 81  # 407 m at 5 m/px, as 500 px at zoom 17 here
    with DistrictMap(qry) as m:  # along the query map's diagonal, 20% in from its corners
        a, b = m.lonlat(0.2 * m.width, 0.2 * m.height), m.lonlat(0.8 * m.width, 0.8 * m.height)
    path = tmp_path / "path.geojson"
    path.write_text(json.dumps({"type": "LineString", "coordinates": [[float(a[0]), float(a[1])],
                                                                      [float(b[0]), float(b[1])]]}))
    code, _, err = run_dus(["fly", "-c", cat, "--path", path, "--frames", "40", "--speed", "20", "--out-dir",
                            tmp_path / "f", "-q"])
    assert code == 0, err
    code, out, err = run_dus(["track", tmp_path / "f", "-c", cat, "--refine", "-o", tmp_path / "t.geojson", "-q"])
    assert code == 0, err
    summary = json.loads(out)
    rows = list(csv.DictReader(open(tmp_path / "t.csv")))
    start = summary["converged_at"]  # the first frame of a confirmed filter
    assert start is not None and start <= 20
    errors = [float(r["error_m"]) for r in rows[start:] if r["state"] == "tracking"]
    # measured here: converged at frame 9, then median 3.7 m, max 6.4 m (seed 0)
    assert np.median(errors) <= 5 and max(errors) <= 50, errors
