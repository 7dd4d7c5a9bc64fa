"""SIGKILL at seeded random moments of ``dus fetch``, ``dus build`` and ``dus demo`` (in
subprocesses), then a rerun: it completes, its files equal an uninterrupted run's, no tile is
downloaded again once cached, and no temporary file is left."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import ROOT

from catalog.store import DistrictCatalog
from geotiles.imaging import encode_png
from geotiles.sources import pattern_rgb

KILLS = 5
DUS = [sys.executable, "-c", "from catalog.cli import main; main()"]


def temp_files(folder: Path) -> list[str]:
    """Temporary files and folders (``.NAME.PID.xxx.part...``) anywhere under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*") if ".part" in p.name)


def env_with(cache: Path) -> dict[str, str]:
    return {**os.environ, "DUS_CACHE_DIR": str(cache), "PYTHONPATH": str(ROOT)}


def run_killed(cmd: list, env: dict, seed: int, window_s: tuple[float, float]) -> list[float]:
    """Start ``cmd`` KILLS times, each killed (SIGKILL) at a seeded random moment in ``window_s``
    (a run that ends first is left alone); returns the moments, in seconds since the epoch."""
    rng = random.Random(seed)
    moments = []
    for _ in range(KILLS):
        p = subprocess.Popen([str(c) for c in cmd], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            p.wait(timeout=rng.uniform(*window_s))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            moments.append(time.time())
    return moments


def startup_s(env: dict) -> float:
    """Seconds ``dus`` takes to start and exit (imports): kills are timed after it."""
    return run_ok([*DUS, "--help"], env)


def work_window(took: float, start: float, share: float = 0.15) -> tuple[float, float]:
    """Kill moments within the first ``share`` of a run's work after its start-up: five kills then
    leave work for the rerun, so every one of them lands in a run that is still working."""
    return start + 0.02 * (took - start), start + share * (took - start)


def run_ok(cmd: list, env: dict) -> float:
    t = time.perf_counter()
    r = subprocess.run([str(c) for c in cmd], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return time.perf_counter() - t


class SlowTiles:
    """Pattern tiles, a little slow, with the time of every request."""

    def __init__(self, delay_s: float = 0.01) -> None:
        self.delay_s, self.asked, self.lock = delay_s, {}, threading.Lock()

    def __call__(self, tile):
        with self.lock:
            self.asked.setdefault(tile, []).append(time.time())
        time.sleep(self.delay_s)
        return encode_png(pattern_rgb(tile))


@pytest.mark.network
def test_fetch_killed_five_times_then_rerun(tmp_path, serve):
    bbox = ["31.30", "30.04", "31.32", "30.06"]  # 21 x 20 tiles at zoom 18
    ref_src = serve(SlowTiles())
    ref = tmp_path / "ref" / "m.tif"
    ref.parent.mkdir()
    took = run_ok([*DUS, "fetch", "-p", ref_src.template(), "--bbox", *bbox, "-z", "18", "-o", ref, "-q",
                   "--workers", "2"],
                  env_with(tmp_path / "cache-ref"))
    src = SlowTiles()
    srv = serve(src)
    out = tmp_path / "run" / "m.tif"
    out.parent.mkdir()
    cmd = [*DUS, "fetch", "-p", srv.template(), "--bbox", *bbox, "-z", "18", "-o", out, "-q", "--overwrite",
           "--workers", "2"]
    env = env_with(tmp_path / "cache")
    kills = run_killed(cmd, env, seed=0, window_s=work_window(took, startup_s(env)))
    assert len(kills) == KILLS, "a run ended before it could be killed"
    run_ok(cmd, env)
    assert out.read_bytes() == ref.read_bytes()
    assert temp_files(tmp_path / "run") == [] and temp_files(tmp_path / "cache") == []
    # a tile asked for twice was in flight when a run was killed: once cached, never again
    for tile, times in src.asked.items():
        for first, again in zip(times, times[1:]):
            assert any(first - 0.1 <= k <= again for k in kills), f"{tile} downloaded twice without a kill"
    asked = sum(map(len, src.asked.values()))
    run_ok(cmd, env)  # a third run finds every tile in the cache
    assert sum(map(len, src.asked.values())) == asked


def _catalog(root: Path) -> None:
    """A synthetic7 catalog of 512 px districts."""
    DistrictCatalog.init(root, "synthetic7", size_px=512)


def same_map(a: Path, b: Path) -> bool:
    """Whether two GeoTIFFs hold the same map: profile (georeferencing, layout, compression), tags,
    pixels and mask. Not their bytes: where GDAL lays the mask's blocks among the pixels' varies
    now and then between two runs of the same build (2 of 8 plain rebuilds of two 512 px
    districts under load), the blocks' bytes the same."""
    import rasterio

    with rasterio.open(a) as x, rasterio.open(b) as y:
        return (x.profile == y.profile and x.tags() == y.tags() and np.array_equal(x.read(), y.read())
                and np.array_equal(x.dataset_mask(), y.dataset_mask()))


def _same_files(a: Path, b: Path) -> None:
    """Every built artefact of catalog ``a`` equals ``b``'s: GeoTIFFs as maps (:func:`same_map`),
    HDF5 by content."""
    ca, cb = DistrictCatalog.open(a), DistrictCatalog.open(b)
    for da in ca.districts():
        db = cb.district(da.slug)
        assert set(da.artefacts) == set(db.artefacts)
        for key, art in da.artefacts.items():
            other = db.artefacts[key].path
            if art.path.suffix == ".h5":
                with h5py.File(art.path) as ha, h5py.File(other) as hb:
                    assert set(ha) == set(hb)
                    for name in ha:
                        assert np.array_equal(ha[name][()], hb[name][()]), (da.slug, key, name)
            elif art.path.suffix == ".tif":
                assert same_map(art.path, other), (da.slug, key)
            else:
                assert art.path.read_bytes() == other.read_bytes(), (da.slug, key)
            assert not art.changed(verify=True)


def test_build_killed_five_times_then_rerun(tmp_path):
    args = ["--stage", "fetch", "--stage", "patches", "--district", "heliopolis", "--district", "nasr-city", "-q"]
    _catalog(tmp_path / "ref")
    took = run_ok([*DUS, "build", "-c", tmp_path / "ref", *args], env_with(tmp_path / "cache-ref"))
    _catalog(tmp_path / "run")
    cmd = [*DUS, "build", "-c", tmp_path / "run", *args]
    env = env_with(tmp_path / "cache")
    kills = run_killed(cmd, env, seed=1, window_s=work_window(took, startup_s(env)))
    assert len(kills) == KILLS
    run_ok(cmd, env)
    _same_files(tmp_path / "run", tmp_path / "ref")
    assert temp_files(tmp_path / "run") == []


@pytest.mark.slow
def test_demo_killed_five_times_then_rerun(killed_demo, tmp_path):
    """The demo end to end (small districts, no flight: that is test_flight.py's), after five
    kills in its first half (fetch, patches, classifier): the rerun resumes, its maps equal an
    uninterrupted build's (:func:`same_map`), every recorded file matches its checksum, and its
    figures hold."""
    import json

    out, kills = killed_demo
    assert kills == KILLS
    assert temp_files(out) == []
    r = json.loads((out / "report.json").read_text())
    assert r["stac_items_valid"] == 7 and set(r["stages"]) == {"fetch", "classifier", "retrieval"}
    assert (out / "report.md").read_text().startswith("# Deep Urban Signatures")
    assert len(list((out / "thumbnails").glob("*.png"))) == 14 and (out / "districts.png").is_file()
    assert r["colour_histogram_baseline"]["knn"] < 0.6  # colour alone does not solve it
    assert r["stages"]["classifier"]["cross_provider_accuracy"] > 0.8
    q = r["stages"]["retrieval"]
    pos = json.loads((out / "positions.geojson").read_text())
    assert pos["type"] == "FeatureCollection" and len(pos["features"]) == q["queries"] == 7 * 6
    assert q["refined"]["median_m"] < 10 and q["retrieval"]["mean_m"] < 100
    assert "## Where in the district?" in (out / "report.md").read_text()
    page = (out / "index.html").read_text()  # the report as a page, its map's data inside it
    assert page.count("class='dus-map-data'") == 1 and page.count('"className":"dus-predicted"') == q["queries"]
    cat = DistrictCatalog.open(out / "catalog")
    for d in cat.districts():
        assert all(not a.changed(verify=True) for a in d.artefacts.values()), d.slug
    ref = tmp_path / "ref"
    DistrictCatalog.init(ref, "synthetic7", size_px=640)
    run_ok([*DUS, "build", "-c", ref, "--stage", "fetch", "--district", "heliopolis", "--district", "fatimid-cairo",
            "-q"], env_with(tmp_path / "c2"))
    for d in DistrictCatalog.open(ref).districts():
        for key, art in d.artefacts.items():
            assert same_map(cat.district(d.slug).artefacts[key].path, art.path), (d.slug, key)
