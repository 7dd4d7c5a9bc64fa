"""The STAC district catalog, dus build (incremental, resumable) and the catalog CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import rasterio
from conftest import RecordingSource, leftovers

from catalog.build import build
from catalog.errors import DistrictNotFound, InvalidSlug, UnknownPreset, UnknownStage
from catalog.store import DistrictCatalog, check_slug
from geotiles.files import sha256_file


def test_round_trip_and_validation(tmp_path):
    cat = DistrictCatalog.init(tmp_path / "c", "synthetic7", size_px=512)
    again = DistrictCatalog.open(tmp_path / "c")
    assert again.slugs() == cat.slugs() and len(again.slugs()) == 7
    d = again.district("heliopolis")
    assert d.style == "radial" and d.zoom == 17
    assert d.providers == {"reference": "synthetic:synthetic7/reference@512", "query": "synthetic:synthetic7/query@512"}
    assert again.validate() == 7
    doc = json.loads((tmp_path / "c" / "heliopolis" / "heliopolis.json").read_text())
    assert doc["type"] == "Feature" and doc["geometry"]["type"] == "Polygon"


#: The paper's Table 1: district sizes at zoom 17, width x height in pixels.
TABLE1 = {"sheikh-zayed": (4413, 7917), "nasr-city": (3328, 4096), "heliopolis": (3328, 2304),
          "fatimid-cairo": (1024, 1280), "manshiet-naser": (1792, 1792), "al-khsus": (2819, 2048),
          "fifth-settlement": (4096, 4352)}


def test_cairo7_preset_matches_table1(tmp_path):
    cat = DistrictCatalog.init(tmp_path / "c", "cairo7")
    d = cat.district("sheikh-zayed")
    assert d.providers == {"reference": "google", "query": "bing"}
    import mercantile

    for slug, (w, h) in TABLE1.items():
        d = cat.district(slug)
        x0, y0 = mercantile.xy(d.bbox[0], d.bbox[1])
        x1, y1 = mercantile.xy(d.bbox[2], d.bbox[3])
        assert (round((x1 - x0) / 1.194328566955879), round((y1 - y0) / 1.194328566955879)) == (w, h), slug
    assert [x.name for x in cat.districts()] == ["Sheikh Zayed City", "Nasr City", "Heliopolis", "Fatimid Cairo",
                                                 "Manshiet Naser", "Al-Khsus", "5th Settlement"]


@pytest.mark.parametrize("slug", ["", "A", "../evil", "a/b", "a.b", "-a", "a-", "x" * 65, "a b"])
def test_bad_slugs(slug):
    with pytest.raises(InvalidSlug):
        check_slug(slug)


def test_build_is_incremental_and_records_artefacts(tmp_path, serve):
    src = RecordingSource()
    srv = serve(src)
    root = tmp_path / "c"
    DistrictCatalog.init(root)
    cat = DistrictCatalog.open(root)
    for i, slug in enumerate(("east", "west")):
        lon = 31.30 + 0.02 * i
        geom = {"type": "Polygon", "coordinates": [[[lon, 30.04], [lon + 0.01, 30.04], [lon + 0.01, 30.05],
                                                    [lon, 30.05], [lon, 30.04]]]}
        cat.add_district(slug, slug.title(), geom, {"reference": srv.template(), "query": srv.template("tms")}, 16)
    rep = build(root, jobs=2, stages=["fetch"])
    assert sorted(rep.built) == ["east/query-map", "east/reference-map", "west/query-map", "west/reference-map"]
    n = len(src.requests)
    rep2 = build(root, stages=["fetch"])
    assert rep2.built == [] and len(rep2.skipped) == 4 and len(src.requests) == n
    cat = DistrictCatalog.open(root)
    assert cat.validate() == 2
    art = cat.district("east").artefacts["reference-map"]
    assert art.sha256 == sha256_file(art.path) and art.size == art.path.stat().st_size
    assert art.provenance["parameters"]["provider"] == srv.template()
    assert art.provenance["tool_version"] and art.provenance["date"]
    item = json.loads((root / "east" / "east.json").read_text())
    assert item["properties"]["proj:code"] == "EPSG:3857"
    with rasterio.open(art.path) as ds:
        assert item["properties"]["proj:shape"] == [ds.height, ds.width]
    # a changed file is rebuilt
    art.path.write_bytes(b"damaged")
    assert build(root, stages=["fetch"]).built == ["east/reference-map"]


def test_build_patch_stage(tmp_path):
    root = tmp_path / "c"
    DistrictCatalog.init(root, "synthetic7", size_px=512)
    rep = build(root, districts=["nasr-city"], jobs=2)
    # the catalog-wide stages (classifier, retrieval) wait until every district has its inputs
    assert sorted(rep.built) == ["nasr-city/query-map", "nasr-city/query-patches", "nasr-city/reference-map",
                                 "nasr-city/reference-patches", "nasr-city/store-block4_pool"]
    import h5py

    art = DistrictCatalog.open(root).district("nasr-city").artefacts["query-patches"]
    with h5py.File(art.path) as h5:
        assert list(h5.attrs["district_names"]) == ["nasr-city"] and h5.attrs["jitter_px"] == 50
        assert h5["patches"].shape[1:] == (224, 224, 3)
    assert build(root, districts=["nasr-city"]).built == []


def test_interrupted_build_resumes(tmp_path, serve):
    slow = RecordingSource()

    def delayed(tile):
        time.sleep(0.05)
        return slow(tile)

    srv = serve(delayed)
    root = tmp_path / "c"
    cat = DistrictCatalog.init(root)
    for i in range(4):
        lon = 31.30 + 0.03 * i
        geom = {"type": "Polygon", "coordinates": [[[lon, 30.04], [lon + 0.02, 30.04], [lon + 0.02, 30.06],
                                                    [lon, 30.06], [lon, 30.04]]]}
        cat.add_district(f"d{i}", f"D{i}", geom, {"reference": srv.template()}, 16)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # a suite started in the background (``cmd &``) ignores SIGINT, and so would the child
    proc = subprocess.Popen([sys.executable, "-m", "catalog", "build", "-c", str(root), "--jobs", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60
    while time.time() < deadline and not (root / "d0" / "reference.tif").exists():
        time.sleep(0.05)
    time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    done = [s for s in DistrictCatalog.open(root).slugs() if DistrictCatalog.open(root).district(s).artefacts]
    assert 1 <= len(done) < 4
    for d in ("d0", "d1", "d2", "d3"):
        assert leftovers(root / d) == [] if (root / d).exists() else True
    rep = build(root, stages=["fetch"])
    assert len(rep.built) == 4 - len(done) and len(rep.skipped) == len(done)


def test_cli_catalog_commands(tmp_path, run_dus):
    root = tmp_path / "c"
    code, out, _ = run_dus(["catalog", "init", "-c", str(root), "--preset", "synthetic7", "--size", "512"])
    assert code == 0 and "7 districts" in out
    code, out, _ = run_dus(["catalog", "list", "-c", str(root)])
    assert code == 0 and len(out.strip().splitlines()) == 7 and out.startswith("sheikh-zayed")
    code, out, _ = run_dus(["catalog", "show", "nasr-city", "-c", str(root)])
    assert code == 0 and json.loads(out)["style"] == "grid"
    code, out, _ = run_dus(["catalog", "add", "giza", "-c", str(root), "--bbox", "31.1", "29.97", "31.14", "30.0",
                                    "--reference", "esri", "--query", "bing", "--name", "Giza"])
    assert code == 0 and DistrictCatalog.open(root).district("giza").name == "Giza"


@pytest.mark.parametrize(
    "args, needle",
    [
        (["catalog", "init", "-c", "{tmp}/x", "--preset", "paris9"], "paris9"),
        (["catalog", "show", "../etc", "-c", "{tmp}/c"], "bad slug"),
        (["catalog", "show", "nowhere", "-c", "{tmp}/c"], "no district"),
        (["catalog", "list", "-c", "{tmp}/missing"], "no catalog"),
        (["catalog", "add", "a/b", "-c", "{tmp}/c", "--bbox", "0", "0", "1", "1", "--reference", "esri", "--query", "bing"], "bad slug"),
        (["catalog", "add", "line", "-c", "{tmp}/c", "--geojson", "{tmp}/line.geojson", "--reference", "esri", "--query", "bing"], "Polygon"),
        (["catalog", "add", "bad", "-c", "{tmp}/c", "--geojson", "{tmp}/broken.geojson", "--reference", "esri", "--query", "bing"], "not valid JSON"),
        (["build", "-c", "{tmp}/missing"], "no catalog"),
        (["build", "-c", "{tmp}/c", "--stage", "painting"], "painting"),
    ],
)
def test_cli_bad_input(tmp_path, run_dus, args, needle):
    DistrictCatalog.init(tmp_path / "c", "synthetic7", size_px=512)
    (tmp_path / "line.geojson").write_text(json.dumps({"type": "LineString", "coordinates": [[0, 0], [1, 1]]}))
    (tmp_path / "broken.geojson").write_text("{not json")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    code, _, err = run_dus([a.replace("{tmp}", str(tmp_path)) for a in args])
    assert code == 2 and needle in err and len(err.splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_python_errors_are_typed(tmp_path):
    with pytest.raises(UnknownPreset):
        DistrictCatalog.init(tmp_path / "x", "nope")
    cat = DistrictCatalog.init(tmp_path / "c", "synthetic7", size_px=512)
    with pytest.raises(DistrictNotFound):
        cat.district("atlantis")
    with pytest.raises(UnknownStage):
        build(tmp_path / "c", stages=["painting"])
