"""Nothing a user owns is lost: the demo's folder, moved catalogs, failed fetches, damaged
builds, deep maps, strict JSON, file modes, leftovers, caches, the tile server."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
import rasterio
from conftest import RecordingSource, leftovers, make_map

from catalog.build import build
from catalog.demo import DEMO_MARK, claim_demo_folder
from catalog.errors import CorruptCatalog, InvalidSlug
from catalog.store import DistrictCatalog, check_slug
from geotiles import fetch
from geotiles.downloader import DownloadOptions
from geotiles.errors import OutputError, RasterError, TilesFailed
from geotiles.files import atomic_write_text, dumps_json, remove_stale_temps
from geotiles.imaging import encode_png
from geotiles.maps import DistrictMap
from geotiles.server import FAULTS, FaultySource, Reply, TileServer
from geotiles.sources import directory_source, pattern_rgb

BBOX = (31.30, 30.04, 31.32, 30.06)
ZOOM = 15


def opts(tmp_path, **kw):
    return DownloadOptions(cache_dir=tmp_path / "cache", backoff=0.01, **kw)


# -- 1. the demo owns only what it made ---------------------------------------------------

def test_demo_refuses_a_folder_it_did_not_make(tmp_path, run_dus):
    mine = tmp_path / "mine"
    (mine / "catalog").mkdir(parents=True)
    (mine / "catalog" / "thesis.tex").write_text("years of work\n")
    with pytest.raises(OutputError, match="did not make"):
        claim_demo_folder(mine)
    code, _, err = run_dus(["demo", "--out-dir", mine])
    assert code == 2 and "did not make" in err
    assert (mine / "catalog" / "thesis.tex").read_text() == "years of work\n"
    assert not (mine / DEMO_MARK).exists()


def test_demo_reuses_its_own_folder_and_leaves_other_files(tmp_path):
    out = tmp_path / "demo"
    claim_demo_folder(out)  # new: made and marked
    assert json.loads((out / DEMO_MARK).read_text())["outputs"]
    (out / "notes.txt").write_text("mine\n")
    claim_demo_folder(out)  # marked: the demo's again, the user's file stays
    assert (out / "notes.txt").read_text() == "mine\n"
    empty = tmp_path / "empty"
    empty.mkdir()
    claim_demo_folder(empty)
    with pytest.raises(OutputError):
        claim_demo_folder(tmp_path / "demo" / "notes.txt")


# -- 2. catalogs can be moved and copied ------------------------------------------------------

def test_catalog_can_be_moved_and_copied(tmp_path):
    ref = make_map(tmp_path / "ref.tif", 256, 256, seed=1, mask="none")
    qry = make_map(tmp_path / "qry.tif", 256, 256, seed=2, mask="none")
    a = tmp_path / "A"
    DistrictCatalog.init(a).add_maps("town", "Town", {"reference": ref, "query": qry})
    for f in [a / "catalog.json", *a.glob("*/*.json")]:
        assert str(tmp_path) not in f.read_text(), f"absolute path in {f.name}"
    shutil.copytree(a, tmp_path / "B")
    (a / "town" / "reference.tif").write_bytes(b"")  # damage the original: the copy must not read it
    b = DistrictCatalog.open(tmp_path / "B")
    art = b.district("town").artefacts["reference-map"]
    assert art.path == tmp_path / "B" / "town" / "reference.tif" and not art.changed(verify=True)
    shutil.move(str(tmp_path / "B"), str(tmp_path / "C"))
    c = DistrictCatalog.open(tmp_path / "C")
    assert c.slugs() == ["town"] and c.validate() == 1
    assert not c.district("town").artefacts["query-map"].changed(verify=True)


def test_catalog_with_absolute_hrefs_still_opens_after_a_move(tmp_path):
    """Catalogs written before hrefs were relative held absolute paths."""
    a = tmp_path / "old"
    DistrictCatalog.init(a, "synthetic7", size_px=512)
    doc = json.loads((a / "catalog.json").read_text())
    for link in doc["links"]:
        if link["rel"] == "item":
            link["href"] = str(tmp_path / "gone" / link["href"][2:])
    (a / "catalog.json").write_text(json.dumps(doc))
    shutil.move(str(a), str(tmp_path / "new"))
    cat = DistrictCatalog.open(tmp_path / "new")
    assert len(cat.slugs()) == 7
    cat.save()
    assert str(tmp_path) not in (tmp_path / "new" / "catalog.json").read_text()


def test_slugs_are_matched_whole():
    for slug in ("syn\n", "syn\nx", "\nsyn"):
        with pytest.raises(InvalidSlug):
            check_slug(slug)


# -- 3. a fetch that loses tiles fails, and keeps the old map -----------------------------------

def test_fetch_that_loses_tiles_fails_and_keeps_the_old_map(tmp_path, serve, run_dus):
    good = serve(RecordingSource())
    out = tmp_path / "m.tif"

    def dus_fetch(provider, *extra):
        return run_dus(["fetch", "--provider", provider, "--bbox", *map(str, BBOX), "-z", ZOOM, "-o", out, "-q",
                        *extra])

    assert dus_fetch(good.template())[0] == 0
    before = out.read_bytes()
    bad = serve(lambda t: Reply(500, b"down"))
    code, _, err = dus_fetch(bad.template(), "--overwrite", "--retries", "1", "--no-cache")
    assert code == 2 and "tiles failed" in err and "HTTP 500" in err, err
    assert out.read_bytes() == before and leftovers(tmp_path) == []
    code, line, _ = dus_fetch(bad.template(), "--overwrite", "--retries", "0", "--no-cache", "--allow-missing")
    assert code == 0 and "failed (masked)" in line
    with rasterio.open(out) as ds:
        assert not ds.read_masks(1).any()


def test_max_missing_is_a_fraction_of_the_tiles(tmp_path, serve):
    from geotiles.tilemath import LngLatBbox, tile_range

    tiles = tile_range(LngLatBbox(*BBOX), ZOOM).tiles()
    lost = set(tiles[:2])
    srv = serve(lambda t: Reply(503) if t in lost else encode_png(pattern_rgb(t)))
    share = len(lost) / len(tiles)
    with pytest.raises(TilesFailed, match=f"{len(lost)} of {len(tiles)}"):
        fetch(srv.template(), tmp_path / "a.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path, retries=0),
              max_missing=share / 2)
    assert not (tmp_path / "a.tif").exists()
    s = fetch(srv.template(), tmp_path / "b.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path, retries=0),
              max_missing=share)
    assert s.tiles_failed == len(lost)


@pytest.mark.network
def test_faulty_server_gives_the_same_map_as_a_clean_one(tmp_path, serve):
    """30% of requests fail, every way (429 with and without Retry-After, 5xx, resets, answers past
    the time-out, truncated bodies, corrupt images, HTML with 200): the map is identical."""
    clean = fetch(serve(RecordingSource()).template(), tmp_path / "clean.tif", bbox=BBOX, zoom=17,
                  options=opts(tmp_path / "c1"))
    src = FaultySource(lambda t: encode_png(pattern_rgb(t)), rate=0.3, seed=0, slow_s=0.6)
    faulty = fetch(serve(src).template(), tmp_path / "faulty.tif", bbox=BBOX, zoom=17,
                   options=opts(tmp_path / "c2", timeout=0.3, workers=8))
    assert faulty.tiles_failed == 0 and faulty.tiles_fetched == clean.tiles_requested
    assert all(src.faults[k] > 0 for k in FAULTS), src.faults
    assert (tmp_path / "faulty.tif").read_bytes() == (tmp_path / "clean.tif").read_bytes()
    always = FaultySource(lambda t: encode_png(pattern_rgb(t)), rate=1.0, max_faults=None, slow_s=0.6)
    with pytest.raises(TilesFailed):
        fetch(serve(always).template(), tmp_path / "clean.tif", bbox=BBOX, zoom=17, overwrite=True,
              options=opts(tmp_path / "c3", timeout=0.3, retries=1))
    assert (tmp_path / "clean.tif").read_bytes() == (tmp_path / "faulty.tif").read_bytes()


def test_identical_fetches_give_identical_bytes(tmp_path, serve):
    srv = serve(RecordingSource())
    for name in ("a.tif", "b.tif"):
        fetch(srv.template(), tmp_path / name, bbox=BBOX, zoom=16, options=DownloadOptions(workers=8))
    assert (tmp_path / "a.tif").read_bytes() == (tmp_path / "b.tif").read_bytes()


# -- 4. the build checks what it trusts ----------------------------------------------------------

def test_build_rebuilds_files_that_no_longer_match(tmp_path):
    ref = make_map(tmp_path / "ref.tif", 640, 640, seed=1, mask="none")
    qry = make_map(tmp_path / "qry.tif", 640, 640, seed=2, mask="none")
    root = tmp_path / "cat"
    DistrictCatalog.init(root).add_maps("town", "Town", {"reference": ref, "query": qry})
    assert len(build(root, stages=["patches"]).built) == 2
    patches = root / "town" / "reference-patches.h5"
    st = patches.stat()
    data = bytearray(patches.read_bytes())
    data[len(data) // 2: len(data) // 2 + 64] = bytes(64)  # same size, now different
    patches.write_bytes(bytes(data))
    os.utime(patches, ns=(st.st_atime_ns, st.st_mtime_ns))  # and the same mtime: only a hash tells
    assert build(root, stages=["patches"]).built == []
    assert build(root, stages=["patches"], verify=True).built == ["town/reference-patches"]
    data = bytearray(patches.read_bytes())
    data[-100:] = bytes(100)
    patches.write_bytes(bytes(data))  # a new mtime: hashed without being asked, and rebuilt
    assert build(root, stages=["patches"]).built == ["town/reference-patches"]
    (root / "town" / "query.tif").write_bytes(b"\0" * (root / "town" / "query.tif").stat().st_size)
    with pytest.raises(CorruptCatalog, match="changed since it was added"):
        build(root, stages=["fetch"])


def test_build_progress_never_passes_its_total(tmp_path):
    ref = make_map(tmp_path / "ref.tif", 640, 640, seed=1, mask="none")
    root = tmp_path / "cat"
    cat = DistrictCatalog.init(root)
    cat.add_maps("a", "A", {"reference": ref, "query": ref})
    cat.add_maps("b", "B", {"reference": ref, "query": ref})
    lines: list[str] = []
    build(root, stages=["patches"], jobs=2, log=lines.append)
    counts = [tuple(map(int, line.split()[1].split("/"))) for line in lines if line.startswith("[")]
    assert counts and all(done <= total for done, total in counts) and counts[-1][0] == counts[-1][1] == 4


# -- 5. maps deeper than 8 bits are scaled, or refused ---------------------------------------

@pytest.mark.parametrize("kind", ["uint16", "float01", "float255"])
def test_deep_maps_are_scaled_to_8_bits(tmp_path, kind):
    base = make_map(tmp_path / "base.tif", 200, 200, seed=3, mask="none")
    with rasterio.open(base) as ds:
        profile, data = ds.profile, ds.read()
    scaled = {"uint16": data.astype(np.uint16) * 257, "float01": data.astype(np.float32) / 255,
              "float255": data.astype(np.float32)}[kind]
    profile.update(dtype=scaled.dtype.name)
    with rasterio.open(tmp_path / "deep.tif", "w", **profile) as ds:
        ds.write(scaled)
    with DistrictMap(base) as m8, DistrictMap(tmp_path / "deep.tif") as m:
        a, _ = m8.read()
        b, _ = m.read()
    diff = np.abs(a.astype(int) - b.astype(int))
    if kind == "uint16":  # a percentile stretch: the same picture, contrast a little higher
        assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.99 and 100 < b.mean() < 155
    else:
        assert diff.max() <= 1


def test_floats_of_unknown_range_are_refused(tmp_path):
    base = make_map(tmp_path / "base.tif", 64, 64, mask="none")
    with rasterio.open(base) as ds:
        profile, data = ds.profile, ds.read()
    profile.update(dtype="float32")
    with rasterio.open(tmp_path / "dem.tif", "w", **profile) as ds:
        ds.write(data.astype(np.float32) * 40 - 900)
    with pytest.raises(RasterError, match="gdal_translate"):
        DistrictMap(tmp_path / "dem.tif")


# -- 7. strict JSON ------------------------------------------------------------------------------

def test_outputs_are_strict_json():
    text = dumps_json({"score": float("nan"), "x": [np.float32("inf"), np.float64(1.5), np.int64(3)]})
    doc = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard constant {c}"))
    assert doc == {"score": None, "x": [None, 1.5, 3]}


def test_positions_with_nan_scores_are_valid_geojson(tmp_path):
    from geotiles.geodesy import feature_collection, write_geojson

    feat = {"type": "Feature", "geometry": {"type": "Point", "coordinates": [31.3, 30.0]},
            "properties": {"score": float("nan"), "error_m": float("inf")}}
    write_geojson(feature_collection([feat]), tmp_path / "p.geojson")
    doc = json.loads((tmp_path / "p.geojson").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert doc["features"][0]["properties"] == {"score": None, "error_m": None}


# -- 10. modes, leftovers, caches ------------------------------------------------------------------

def test_outputs_get_the_users_mode(tmp_path, serve):
    old = os.umask(0o022)
    try:
        fetch(serve(RecordingSource()).template(), tmp_path / "m.tif", bbox=BBOX, zoom=ZOOM, options=opts(tmp_path))
        from geotiles.patches import write_patches

        write_patches([tmp_path / "m.tif"], tmp_path / "p.h5", window=128)
        atomic_write_text(tmp_path / "r.json", "{}\n")
    finally:
        os.umask(old)
    for name in ("m.tif", "p.h5", "r.json"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name


def test_a_killed_runs_temp_files_are_removed_by_the_next_run(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / f".r.json.{dead}.abc123.part.json"
    stale.write_text("half")
    stale_dir = tmp_path / f".flight.{dead}.xyz.part"
    stale_dir.mkdir()
    live = tmp_path / f".r.json.{os.getpid()}.def456.part.json"  # this process's: still in progress
    live.write_text("working")
    other = tmp_path / ".r.json.notes"
    other.write_text("not ours")
    atomic_write_text(tmp_path / "r.json", "{}\n")
    assert not stale.exists() and live.exists() and other.exists()
    assert remove_stale_temps(tmp_path / "flight") == [stale_dir] and not stale_dir.exists()


def test_feature_caches_do_not_pile_up(tmp_path, vgg):
    from geotiles.patches import write_patches
    from localize.classifier import backbone_features

    m = make_map(tmp_path / "m.tif", 128, 128, mask="none")
    for seed in (1, 2):  # the patch file rebuilt: its cache is replaced, not added to
        write_patches([m], tmp_path / "p.h5", window=64, resize=32, jitter=4, seed=seed, overwrite=True)
        feats, _, _ = backbone_features(vgg, tmp_path / "p.h5")
        again, _, _ = backbone_features(vgg, tmp_path / "p.h5")
        assert np.array_equal(feats, again)
    assert len(list(tmp_path.glob(".p.feat-*"))) == 1


# -- 11. the tile server serves tiles of its folder only -------------------------------------------

def test_server_serves_images_inside_its_root_only(tmp_path):
    import urllib3

    root = tmp_path / "tiles"
    (root / "3" / "4").mkdir(parents=True)
    (root / "3" / "4" / "1.png").write_bytes(encode_png(pattern_rgb(__import__("mercantile").Tile(4, 1, 3))))
    (root / "3" / "4" / "2.png").write_text("secret, not an image")
    (tmp_path / "outside.png").write_bytes(encode_png(np.zeros((256, 256, 3), np.uint8)))
    (root / "3" / "4" / "3.png").symlink_to(tmp_path / "outside.png")
    http = urllib3.PoolManager(retries=False)
    with TileServer(directory_source(root)) as srv:
        status = {y: http.request("GET", f"http://127.0.0.1:{srv.port}/3/4/{y}.png").status for y in (1, 2, 3)}
    assert status == {1: 200, 2: 404, 3: 404}


def test_patch_files_refuse_absurd_resizes(tmp_path, run_dus):
    m = make_map(tmp_path / "m.tif", 64, 64, mask="none")
    code, _, err = run_dus(["patches", m, "-o", tmp_path / "p.h5", "--window", "64", "--resize", "100000"])
    assert code == 2 and "--resize" in err and not (tmp_path / "p.h5").exists()
    code, _, _ = run_dus(["patches", m, "-o", tmp_path / "p.h5", "--window", "64", "--resize", "64"])
    with h5py.File(tmp_path / "p.h5") as h5:
        assert code == 0 and h5["patches"].shape[1:3] == (64, 64)
