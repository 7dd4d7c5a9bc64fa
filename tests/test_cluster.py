"""``dus build`` on a Dask LocalCluster of 2 workers: block by block, the same files as one
process, a killed worker retried without harm; and the city-wide FAISS index."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import rasterio

pytest.importorskip("distributed")

from catalog import build as build_mod  # noqa: E402
from catalog.build import build  # noqa: E402
from catalog.store import DistrictCatalog  # noqa: E402

DISTRICT = "heliopolis"
STAGES = ["fetch", "patches", "index"]


def _h5(path: Path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path, "r") as h5:
        h5.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


def _workers() -> list[int]:
    import psutil

    me = psutil.Process()
    return [p.pid for p in me.children(recursive=True) if "spawn_main" in " ".join(p.cmdline())]


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    root = tmp_path_factory.mktemp("single") / "c"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DUS_CACHE_DIR", str(root.parent / "cache"))
        DistrictCatalog.init(root, "synthetic7", size_px=1536)
        build(root, stages=STAGES, districts=[DISTRICT], jobs=1)
    return root


@pytest.mark.slow
def test_cluster_build_matches_one_process_and_survives_a_killed_worker(single, tmp_path, monkeypatch):
    monkeypatch.setattr(build_mod, "PATCHES_PER_BLOCK", 40)  # several patch blocks on a small map
    monkeypatch.setattr(build_mod, "FETCH_TILE_ROWS", 2)
    root = tmp_path / "c"
    DistrictCatalog.init(root, "synthetic7", size_px=1536)
    folder = root / DISTRICT
    killed: list[int] = []

    def kill_when_a_store_block_lands():
        # a worker dies once the dense pass is under way: some blocks written, others running
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not killed:
            if any(folder.glob(".store-block4_pool.h5.*.part/*.npz")):
                pids = _workers()
                if pids:
                    os.kill(pids[0], signal.SIGKILL)
                    killed.append(pids[0])
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_when_a_store_block_lands, daemon=True)
    watcher.start()
    rep = build(root, stages=STAGES, districts=[DISTRICT], workers=2)
    watcher.join(1)
    assert killed, "no worker was killed: the store's blocks were never seen"
    assert len(rep.built) == 5
    # nothing left behind: no part folders, no temporary files
    assert not [p.name for p in folder.iterdir() if p.name.startswith(".")]

    a, b = single / DISTRICT, folder
    for f in ("reference.tif", "query.tif"):
        with rasterio.open(a / f) as x, rasterio.open(b / f) as y:
            assert (x.transform, x.crs, x.shape) == (y.transform, y.crs, y.shape)
            assert np.array_equal(x.read(), y.read()) and np.array_equal(x.dataset_mask(), y.dataset_mask())
    for f in ("reference-patches.h5", "query-patches.h5"):
        x, y = _h5(a / f), _h5(b / f)
        assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x), f
        assert len(x["patches"]) > 40  # more than one block
    x, y = _h5(a / "store-block4_pool.h5"), _h5(b / "store-block4_pool.h5")
    assert x.keys() == y.keys()
    for k in ("cells", "x", "y", "lon", "lat", "refine/valid"):
        assert np.array_equal(x[k], y[k]), k
    # float16 codes from torch on 1 thread (workers) or 2 (this process): float rounding only
    for k in ("descriptors", "refine/cells"):
        assert np.abs(x[k].astype(np.float32) - y[k].astype(np.float32)).max() < 2e-3, k
    cos = np.sum(x["descriptors"].astype(np.float32) * y["descriptors"].astype(np.float32), 1)
    assert cos.min() > 0.999
    # the catalog records the cluster's files like any others: a second build does nothing
    assert build(root, stages=STAGES, districts=[DISTRICT], jobs=1).built == []


def test_default_build_never_imports_dask(tmp_path):
    code = ("import sys; from catalog.store import DistrictCatalog; from catalog.build import build; "
            f"DistrictCatalog.init({str(tmp_path / 'c')!r}, 'synthetic7', size_px=512); "
            f"build({str(tmp_path / 'c')!r}, stages=['fetch'], districts=['heliopolis']); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'dask', 'distributed'}))")
    env = {**os.environ, "DUS_CACHE_DIR": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.strip() == "[]"


def test_city_index_searches_every_district_at_once(single, tmp_path, vgg):
    from localize.cityindex import CityIndex, CityMap, build_city_index
    from localize.evaluation import query_windows

    DistrictCatalog.open(single)  # the single build's heliopolis, and one more district beside it
    other = tmp_path / "nasr.tif"
    from geotiles import fetch
    from geotiles.synthetic import SyntheticCity

    spec = next(s for s in SyntheticCity("synthetic7", "reference", 1024).districts if s.slug == "nasr-city")
    fetch("synthetic:synthetic7/reference@1024", other, bbox=spec.bbox, zoom=17, crop=True)
    maps = [CityMap(DISTRICT, single / DISTRICT / "reference.tif"), CityMap("nasr-city", other)]
    s = build_city_index(maps, tmp_path / "city.h5", vgg, kind="ivf", nlist=8)
    assert s.windows > 39 * 8 and s.districts == 2
    assert s.recall_at_1 >= 0.9 and s.recall_at_10 >= 0.8
    with CityIndex(tmp_path / "city.h5") as city:
        assert set(city.districts) == {DISTRICT, "nasr-city"} and len(city) == s.windows
        counts = np.bincount(city.district_of)
        assert (counts > 0).all()
        # cross-provider queries of heliopolis find heliopolis, near where they are
        errors, right = [], 0
        for pq in query_windows(single / DISTRICT / "query.tif", 500, 6, seed=3):
            got = city.locate(pq.image.rgb, pq.image.gsd_m, vgg)
            exact = city.locate(pq.image.rgb, pq.image.gsd_m, vgg, exact=True)
            assert exact[0].score >= got[0].score - 1e-4  # exact search is never beaten
            right += got[0].district == DISTRICT
            from geotiles.geodesy import geodesic_m

            errors.append(geodesic_m(*pq.image.centre_lonlat(), got[0].lon, got[0].lat))
        assert right >= 5 and np.median(errors) < 60
    with pytest.raises(Exception, match="unknown city index"):
        build_city_index(maps, tmp_path / "x.h5", vgg, kind="hnsw")
    assert not (tmp_path / "x.h5").exists()


# -- the block functions themselves, in one process --------------------------------------------

def test_fetch_bands_make_the_same_map(tmp_path):
    from shapely.geometry import box

    from geotiles.errors import TilesFailed
    from geotiles.ingest import fetch, fetch_band, fetch_bands, merge_bands, plan_fetch
    from geotiles.synthetic import SyntheticCity

    spec = next(s for s in SyntheticCity("synthetic7", "reference", 768).districts if s.slug == DISTRICT)
    area = box(*spec.bbox).buffer(-0.0012)  # a crop that cuts tiles, and a mask along its edge
    src = "synthetic:synthetic7/reference@768"
    fetch(src, tmp_path / "one.tif", area=area, zoom=17, crop=True)
    plan = plan_fetch(src, tmp_path / "bands.tif", area=area, zoom=17, crop=True)
    bands = fetch_bands(plan, 1)
    assert len(bands) == plan.tiles.height > 1
    parts = [tmp_path / f"b{i}.tif" for i in range(len(bands))]
    sums = [fetch_band(plan, b, p) for b, p in zip(bands, parts)]
    s = merge_bands(plan, bands, parts, sums)
    assert s.tiles_fetched == plan.tiles.count and s.masked_pixels > 0
    with rasterio.open(tmp_path / "one.tif") as a, rasterio.open(tmp_path / "bands.tif") as b:
        assert (a.transform, a.shape) == (b.transform, b.shape)
        assert np.array_equal(a.read(), b.read()) and np.array_equal(a.dataset_mask(), b.dataset_mask())
    # a band's failures count as the whole fetch's: too many, and nothing is written
    sums[0].tiles_failed, sums[0].errors = plan.tiles.width, ["HTTP 500"]
    with pytest.raises(TilesFailed, match="HTTP 500"):
        merge_bands(plan_fetch(src, tmp_path / "failed.tif", area=area, zoom=17, crop=True), bands, parts, sums)
    assert not (tmp_path / "failed.tif").exists()


def test_patch_bands_make_the_same_file(heliopolis, tmp_path):
    from geotiles.patches import (
        PatchOptions,
        patch_bands,
        planned,
        write_patch_band,
        write_patches,
    )

    kw = {"window": 200, "stride": 90, "jitter": 20, "seed": 4, "split": 0.3, "resize": 64}
    maps = [heliopolis["reference"], heliopolis["query"]]  # two maps: a band may span both
    write_patches(maps, tmp_path / "one.h5", names=["a", "b"], **kw)
    o = PatchOptions(**{**kw, "split_gap": 0})
    with planned(maps, ["a", "b"], o) as plan:
        bands = patch_bands(plan.count, 7)
    assert len(bands) > 3
    parts = [tmp_path / f"p{i}.h5" for i in range(len(bands))]
    assert sum(write_patch_band(maps, p, b, o, ["a", "b"]) for p, b in zip(parts, bands)) == plan.count
    write_patches(maps, tmp_path / "bands.h5", names=["a", "b"], parts=parts, **kw)
    x, y = _h5(tmp_path / "one.h5"), _h5(tmp_path / "bands.h5")
    assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
    with pytest.raises(Exception, match="band files hold"):
        write_patches(maps, tmp_path / "short.h5", names=["a", "b"], parts=parts[:-1], **kw)
    assert not (tmp_path / "short.h5").exists()


def test_cli_build_on_two_local_workers(run_dus, tmp_path, vgg):
    from localize.cityindex import CityIndex, CityMap, build_city_index

    root = tmp_path / "c"
    DistrictCatalog.init(root, "synthetic7", size_px=640)
    both = ["--district", DISTRICT, "--district", "nasr-city"]
    code, out, err = run_dus(["build", "-c", str(root), "--workers", "2", "--stage", "fetch", "--stage", "patches",
                              "--stage", "city-index", *both])
    assert code == 0, err
    assert "built 9" in out
    cat = DistrictCatalog.open(root)
    d = cat.district(DISTRICT)
    assert {"reference-map", "query-map", "reference-patches", "query-patches"} <= set(d.artefacts)
    assert not [p.name for p in (root / DISTRICT).iterdir() if p.name.startswith(".")]
    # the city index from the workers' blocks is the one this process makes
    city = cat.city_artefacts()["city-index"].path
    maps = [CityMap(s, root / s / "reference.tif") for s in (DISTRICT, "nasr-city")]
    build_city_index(maps, tmp_path / "here.h5", vgg)
    x, y = _h5(city), _h5(tmp_path / "here.h5")
    for k in ("district", "cells", "lon", "lat"):
        assert np.array_equal(x[k], y[k]), k
    cos = np.sum(x["descriptors"].astype(np.float32) * y["descriptors"].astype(np.float32), 1)
    assert len(cos) > 2 and cos.min() > 0.999
    with CityIndex(city) as c:
        assert c.districts == [DISTRICT, "nasr-city"]


@pytest.mark.slow
def test_ctrl_c_on_a_cluster_build_is_one_line_and_leaves_no_part(tmp_path):
    """SIGINT to the whole process group, as a terminal's Ctrl-C: exit 130, 'dus: interrupted' and
    nothing else (the workers ignore it; the client closes the cluster), no part folder left."""
    root = tmp_path / "c"
    DistrictCatalog.init(root, "synthetic7", size_px=640)
    code = ("import signal, runpy, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            f"sys.argv = ['dus', 'build', '-c', {str(root)!r}, '--workers', '2', '--stage', 'fetch', '--stage', "
            "'patches']; runpy.run_module('catalog', run_name='__main__')")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, env={**os.environ, "DUS_CACHE_DIR": str(tmp_path / "cache")})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(root.rglob("*.tif")):  # a few maps made: mid-build
        time.sleep(0.5)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=180)
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("[")]  # less the build's progress
    assert p.returncode == 130 and lines == ["dus: interrupted"], err[-2000:]
    assert not [q for q in root.rglob("*") if ".part" in q.name]
