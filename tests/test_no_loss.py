"""Reliability, second pass: no output replaces what a user owns, no empty result passes as a
result, absurd numbers and damaged files get one line. Each test here failed before its fix."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest
from conftest import RecordingSource, leftovers, make_map, png_claiming

from catalog.store import DistrictCatalog
from geotiles.maps import DistrictMap


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A catalog of one small district from local maps, and a 3-frame flight over it."""
    from catalog.cli import dus
    from catalog.cli.options import run_cli

    d = tmp_path_factory.mktemp("noloss")
    m = make_map(d / "map.tif", 512, 512, seed=5, mask="none")
    cat = d / "cat"
    DistrictCatalog.init(cat).add_maps("a", "A", {"reference": m, "query": m})
    with DistrictMap(m) as dm:
        (lon0, lon1), (lat0, lat1) = dm.lonlat([150, 360], [150, 360])
    path = d / "path.geojson"
    path.write_text(json.dumps({"type": "LineString", "coordinates": [[lon0, lat0], [lon1, lat1]]}))
    assert run_cli(dus, ["fly", "-c", str(cat), "--path", str(path), "--frames", "3", "--frame-px", "64",
                         "--altitude", "60", "--out-dir", str(d / "FL"), "-q"]) == 0
    return {"dir": d, "map": m, "cat": cat, "path": path, "flight": d / "FL"}


def _state(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name", ["poses.geojson", "cameras.geojson", "frames/000001.geojson"])
def test_track_never_writes_over_the_flight_it_reads(flight, run_dus, name):
    """-o FL/poses.geojson would replace the truth; -o FL/cameras.geojson would write FL/cameras.csv."""
    before = _state(flight["flight"])
    code, _, err = run_dus(["track", str(flight["flight"]), "-c", str(flight["cat"]), "-o",
                            str(flight["flight"] / name), "--overwrite", "-q"])
    assert code == 2 and "is also an input" in err and len(err.splitlines()) == 1, err
    assert _state(flight["flight"]) == before


def test_fly_overwrite_keeps_what_is_not_the_flights(flight, run_dus, tmp_path):
    out = tmp_path / "FL"
    args = ["fly", "-c", str(flight["cat"]), "--path", str(flight["path"]), "--frame-px", "64", "--altitude", "60",
            "--out-dir", str(out), "-q"]
    assert run_dus([*args, "--frames", "4"])[0] == 0
    (out / "notes.txt").write_text("mine\n")
    (out / "frames" / "mine.png").write_bytes(b"not a frame of the flight")
    code, _, err = run_dus([*args, "--frames", "2", "--overwrite"])
    assert code == 0, err
    assert (out / "notes.txt").read_text() == "mine\n" and (out / "frames" / "mine.png").exists()
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["000000.png", "000001.png", "mine.png"]
    assert leftovers(tmp_path) == []


def test_fly_refuses_a_symlinked_folder_before_rendering(flight, run_dus, tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "LINK").symlink_to(tmp_path / "real")
    code, _, err = run_dus(["fly", "-c", str(flight["cat"]), "--path", str(flight["path"]), "--frames", "2",
                            "--frame-px", "64", "--out-dir", str(tmp_path / "LINK"), "--overwrite", "-q"])
    assert code == 2 and "symbolic link" in err and not any((tmp_path / "real").iterdir()), err


@pytest.mark.parametrize("args, needle", [
    (["--speed", "1e308"], "m/s"), (["--altitude", "1e-300"], "altitude must lie in [1, 20000] m"),
    (["--fov", "1e-300"], "degrees"), (["--rate", "1e308"], "Hz"), (["--altitude", "1e308"], "altitude"),
    (["--seed", "-1"], "seed")])
def test_fly_refuses_absurd_numbers_with_their_unit(flight, run_dus, tmp_path, args, needle):
    code, _, err = run_dus(["fly", "-c", str(flight["cat"]), "--path", str(flight["path"]), "--frames", "2",
                            "--frame-px", "64", "--out-dir", str(tmp_path / "f"), "-q", *args])
    assert code == 2 and needle in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "f").exists()


def test_camera_tables_refuse_absurd_gsd_duplicates_and_read_a_bom(tmp_path):
    from localize.errors import QueryError
    from localize.queries import read_camera_table

    t = tmp_path / "c.csv"
    t.write_text("image,gsd\na.png,1e300\n")
    with pytest.raises(QueryError, match="m per pixel"):
        read_camera_table(t)
    t.write_text("image,gsd\na.png,0.5\na.png,0.6\n")
    with pytest.raises(QueryError, match="one row"):
        read_camera_table(t)
    t.write_text("image,gsd\n,0.5\n")
    with pytest.raises(QueryError, match="image cell is empty"):
        read_camera_table(t)
    t.write_bytes("\ufeffimage,gsd\na.png,0.5\n".encode())
    assert list(read_camera_table(t).values())[0].gsd_m == 0.5


def test_fetch_of_nothing_but_404_keeps_the_good_map(serve, run_dus, tmp_path):
    good = tmp_path / "good.tif"
    bbox = ["31.30", "30.04", "31.305", "30.045"]
    srv = serve(RecordingSource())
    assert run_dus(["fetch", "--provider", srv.template(), "--bbox", *bbox, "--zoom", "17", "-o", str(good),
                    "--no-cache", "-q"])[0] == 0
    before = good.read_bytes()
    every = serve(RecordingSource(missing=[r for r in _tiles(bbox)]))
    code, _, err = run_dus(["fetch", "--provider", every.template(), "--bbox", *bbox, "--zoom", "17", "-o", str(good),
                            "--overwrite", "--retries", "0", "--no-cache", "-q"])
    assert code == 2 and "none of the" in err and len(err.splitlines()) == 1, err
    assert good.read_bytes() == before and leftovers(tmp_path) == []
    code, _, err = run_dus(["fetch", "--provider", every.template(), "--bbox", *bbox, "--zoom", "17", "-o",
                            str(tmp_path / "empty.tif"), "--allow-missing", "--retries", "0", "--no-cache", "-q"])
    assert code == 0 and (tmp_path / "empty.tif").exists(), err


def _tiles(bbox):
    import mercantile

    w, s, e, n = (float(v) for v in bbox)
    return list(mercantile.tiles(w, s, e, n, 17))


def test_demo_takes_only_its_own_marked_folder(tmp_path, run_dus):
    d = tmp_path / "D"
    (d / "catalog").mkdir(parents=True)
    (d / "report.json").write_text(json.dumps({"city": "synthetic7", "stages": {}}))
    (d / "catalog" / "mine.txt").write_text("a user's file\n")
    code, _, err = run_dus(["demo", "--out-dir", str(d), "-q"])
    assert code == 2 and "did not make" in err and (d / "catalog" / "mine.txt").exists(), err
    from catalog.demo import DEMO_MARK

    (d / DEMO_MARK).write_text("{}")
    (d / "catalog" / "mine.txt").unlink()
    (d / "catalog").rmdir()
    (tmp_path / "elsewhere").mkdir()
    (d / "catalog").symlink_to(tmp_path / "elsewhere")
    code, _, err = run_dus(["demo", "--out-dir", str(d), "-q"])
    assert code == 2 and "symbolic link" in err and len(err.splitlines()) == 1, err
    assert not any((tmp_path / "elsewhere").iterdir())


def test_names_with_control_characters_are_refused(tmp_path, run_dus):
    cat = tmp_path / "cat"
    DistrictCatalog.init(cat)
    code, _, err = run_dus(["catalog", "add", "x", "-c", str(cat), "--name", "a\nb\tc", "--bbox", "31.3", "30.0",
                            "31.31", "30.01", "--reference", "esri", "--query", "bing"])
    assert code == 2 and "control character" in err and len(err.splitlines()) == 1, err
    assert DistrictCatalog.open(cat).slugs() == []


def test_a_damaged_chunk_of_a_store_is_a_typed_error(flight, vgg, tmp_path):
    from localize.errors import StoreError
    from localize.featurestore import FeatureStore, StoreOptions, build_store

    s = build_store(flight["map"], tmp_path / "s.h5", vgg, StoreOptions(window_px=128, stride_px=64)).path
    with h5py.File(s, "r") as h5:
        d = h5["refine/cells"]
        assert d.fletcher32 and h5["descriptors"].fletcher32
        offset = d.id.get_chunk_info(0).byte_offset
    with open(s, "r+b") as fh:  # 4 KiB of noise inside the first chunk of the refinement cells
        fh.seek(offset + 64)
        fh.write(np.random.default_rng(0).bytes(4096))
    with pytest.raises(StoreError, match="corrupt"):
        FeatureStore(s)


def test_a_damaged_patch_chunk_is_a_typed_error(flight, tmp_path):
    from geotiles.dataset import PatchDataset
    from geotiles.errors import PatchFileError
    from geotiles.patches import write_patches

    p = write_patches([flight["map"]], tmp_path / "p.h5", window=128, stride=128, names=["a"]).path
    with h5py.File(p, "r") as h5:
        assert h5["patches"].fletcher32 and h5["label"].fletcher32
        offset = h5["patches"].id.get_chunk_info(1).byte_offset
    with open(p, "r+b") as fh:
        fh.seek(offset + 16)
        fh.write(bytes(64))
    ds = PatchDataset(p)
    ds.image(0)  # an undamaged chunk still reads
    with pytest.raises(PatchFileError, match="damaged"):
        ds.image(1)


def test_a_batch_answers_every_image_it_can(flight, vgg, tmp_path, run_dus):
    """One image that cannot be read costs no other its answer: it is recorded with its reason."""
    import cv2

    from localize.featurestore import StoreOptions, build_store

    s = build_store(flight["map"], tmp_path / "s.h5", vgg, StoreOptions(window_px=128, stride_px=64)).path
    frames = sorted((flight["flight"] / "frames").iterdir())
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((8, 8, 3), np.uint8))
    out = tmp_path / "p.geojson"
    code, stdout, err = run_dus(["locate", "--store", str(s), "--gsd", "2.2", "--heading", "0", str(frames[0]),
                                 str(bad), str(tiny), str(frames[1]), "-o", str(out)])
    assert code == 2 and "2 of 4 images could not be localized" in err and len(err.splitlines()) == 1, err
    feats = json.loads(out.read_text())["features"]
    assert [f["properties"]["image"] for f in feats] == [str(frames[0]), str(bad), str(tiny), str(frames[1])]
    assert feats[0]["geometry"]["type"] == "Point" and feats[3]["geometry"]["type"] == "Point"
    assert feats[1]["geometry"] is None and "QueryError" in feats[1]["properties"]["error"]
    assert feats[2]["geometry"] is None and "covers" in feats[2]["properties"]["error"]
    assert all(np.isfinite(f["geometry"]["coordinates"]).all() for f in feats if f["geometry"])


def test_an_evaluation_of_no_query_is_an_error(flight, vgg, tmp_path, run_dus):
    from localize.featurestore import StoreOptions, build_store

    s = build_store(flight["map"], tmp_path / "s.h5", vgg, StoreOptions(window_px=300, stride_px=60)).path
    # turned queries need 2 x 300 px of map to turn in: a 512 px map holds none
    code, _, err = run_dus(["evaluate-retrieval", "--store", str(s), "--query-map", str(flight["map"]),
                            "--rotate", "known", "--per-district", "2", "--out-dir", str(tmp_path / "ev"), "-q"])
    assert code == 2 and "no query could be evaluated" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "ev").exists()


def test_queries_of_a_blurred_coarser_map_on_a_masked_map_stay_finite(vgg, tmp_path, run_dus):
    """A satellite-like query (the map blurred by 2.5 px and at half its resolution) against a map
    with masked strips, heading unknown: every answer finite (this died on a NaN position)."""
    import cv2
    import rasterio

    from geotiles.synthetic import SyntheticCity

    city = SyntheticCity("synthetic7", "reference", 768)
    spec = next(s for s in city.districts if s.slug == "heliopolis")
    from geotiles import fetch

    ref = tmp_path / "ref.tif"
    fetch("synthetic:synthetic7/reference@768", ref, bbox=spec.bbox, zoom=17, crop=True, quiet=True)
    with rasterio.open(ref) as ds:
        data, prof = ds.read(), ds.profile
    mask = np.full(data.shape[1:], 255, np.uint8)
    mask[:, 380:400] = 0
    mask[300:316, :] = 0
    masked = tmp_path / "masked.tif"
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True), rasterio.open(masked, "w", **prof) as o:
        o.write(data)
        o.write_mask(mask)
    store = tmp_path / "s.h5"
    assert run_dus(["index", str(masked), "-o", str(store), "--window", "300", "--stride", "30", "-q"])[0] == 0
    img = cv2.GaussianBlur(data.transpose(1, 2, 0), (0, 0), 2.5)
    qs = []
    for k, (c, r) in enumerate(((250, 200), (330, 270), (420, 330))):  # across the masked strips
        q = cv2.resize(img[r:r + 440, c:c + 440], (220, 220), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(tmp_path / f"q{k}.png"), cv2.cvtColor(q, cv2.COLOR_RGB2BGR))
        qs.append(str(tmp_path / f"q{k}.png"))
    with DistrictMap(ref) as m:
        gsd = 2 * m.gsd_m
    out = tmp_path / "p.geojson"
    code, _, err = run_dus(["locate", "--store", str(store), "--gsd", str(gsd), "--refine", *qs, "-o", str(out)])
    assert code == 0, err
    feats = json.loads(out.read_text())["features"]
    assert len(feats) == 3 and all(np.isfinite(f["geometry"]["coordinates"]).all() for f in feats)
    assert all(np.isfinite(f["properties"]["heading_deg"]) for f in feats)


def test_outputs_inside_an_input_folder_are_refused(tmp_path):
    from geotiles.errors import OutputError
    from geotiles.files import check_not_input

    (tmp_path / "frames").mkdir()
    check_not_input(tmp_path / "track.geojson", [tmp_path / "frames", tmp_path / "cameras.csv"])
    with pytest.raises(OutputError):
        check_not_input([tmp_path / "t.geojson", tmp_path / "frames" / "x.png"], [tmp_path / "frames"])
    with pytest.raises(OutputError):
        check_not_input(tmp_path / "cameras.csv", [tmp_path / "cameras.csv"])
    assert os.path.isdir(tmp_path / "frames")


@pytest.fixture
def tiny_disk(tmp_path):
    """A 1 MiB tmpfs (root can mount one here; skipped cleanly where mounting is not allowed)."""
    import subprocess

    d = tmp_path / "tiny"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(d)], capture_output=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()[:80]}")
    yield d
    subprocess.run(["umount", str(d)], check=False)


def test_a_full_disk_is_one_line_and_leaves_nothing(flight, tiny_disk, run_dus):
    """dus index and dus patches died by SIGSEGV (HDF5 on ENOSPC), dus fetch with a raw RasterioIOError."""
    import subprocess
    import sys

    m = str(flight["map"])
    for args in (["index", m, "-o", str(tiny_disk / "s.h5"), "--window", "128", "--stride", "16", "-q"],
                 ["patches", m, "-o", str(tiny_disk / "p.h5"), "--window", "64", "--stride", "8"],
                 ["fetch", "--provider", "synthetic:synthetic7/query", "-o", str(tiny_disk / "f.tif"), "--compress",
                  "none", "--zoom", "17", "--bbox", "31.3195", "30.0903", "31.3305", "30.0997", "--no-cache", "-q"]):
        # a process of its own: a crash would be a signal, not a test failure
        r = subprocess.run([sys.executable, "-m", "catalog", *args], capture_output=True, text=True)
        assert r.returncode == 2 and "no space left" in r.stderr and len(r.stderr.splitlines()) == 1, (args, r.stderr)
    assert list(tiny_disk.iterdir()) == []


def test_huge_headers_are_refused_before_any_pixel(flight, vgg, tmp_path, run_dus):
    """A sparse 200000 x 200000 GeoTIFF and a PNG that says 50000 x 50000: one line each (MemoryError,
    DecompressionBombError and cv2.error before), whichever command opens them."""
    import rasterio
    from affine import Affine

    from localize.featurestore import StoreOptions, build_store

    sparse = tmp_path / "sparse.tif"
    with rasterio.open(sparse, "w", driver="GTiff", width=200_000, height=200_000, count=3, dtype="uint8",
                       crs="EPSG:3857", transform=Affine(1.19, 0, 3.49e6, 0, -1.19, 3.51e6), tiled=True,
                       blockxsize=1024, blockysize=1024, sparse_ok=True) as ds:
        ds.write(np.zeros((3, 16, 16), np.uint8), window=rasterio.windows.Window(0, 0, 16, 16))
    assert sparse.stat().st_size < 5_000_000
    png = tmp_path / "huge.png"
    png.write_bytes(png_claiming(50_000, 50_000))
    s = build_store(flight["map"], tmp_path / "s.h5", vgg, StoreOptions(window_px=128, stride_px=64)).path
    cases = [["catalog", "add", "big", "-c", str(flight["cat"]), "--reference", str(sparse), "--query", str(sparse)],
             ["index", str(sparse), "-o", str(tmp_path / "big.h5"), "-q"],
             ["locate", "--store", str(s), "--gsd", "1", str(png), "-o", str(tmp_path / "p.geojson")],
             ["locate", "--store", str(s), str(sparse), "-o", str(tmp_path / "p.geojson")]]
    for args in cases:
        code, _, err = run_dus(args)
        assert code == 2 and "Traceback" not in err and len(err.splitlines()) == 1, (args, err)
        assert "Mpx" in err or "too many pixels" in err, err
    assert "big" not in DistrictCatalog.open(flight["cat"]).slugs()


def test_catalog_add_checks_its_maps(flight, tmp_path, run_dus):
    m = flight["map"]
    truncated = tmp_path / "truncated.tif"
    truncated.write_bytes(m.read_bytes()[: m.stat().st_size // 3])
    far = make_map(tmp_path / "far.tif", 256, 256, seed=2, mask="none", origin=(3_600_000.0, 3_510_000.0))
    cat = tmp_path / "cat"
    DistrictCatalog.init(cat)
    cases = {"truncated": ["--reference", str(truncated), "--query", str(m)],
             "does not overlap": ["--reference", str(m), "--query", str(far)],
             "off the reference map": ["--reference", str(m), "--query", str(m), "--bbox", "10", "50", "10.1",
                                       "50.1"]}
    for needle, args in cases.items():
        code, _, err = run_dus(["catalog", "add", "x", "-c", str(cat), *args])
        assert code == 2 and needle in err and len(err.splitlines()) == 1, (needle, err)
    assert DistrictCatalog.open(cat).slugs() == [] and not (cat / "x").exists()
    code, out, err = run_dus(["catalog", "add", "x", "-c", str(cat), "--reference", str(m), "--query", str(m)])
    assert code == 0 and "covers 100% of the query" in out, err


def test_city_index_keeps_its_districts_and_needs_its_inputs(tmp_path, run_dus):
    cat = tmp_path / "cat"
    c = DistrictCatalog.init(cat)
    code, _, err = run_dus(["build", "-c", str(cat), "--stage", "city-index", "-q"])
    assert code == 2 and "nothing to build from" in err, err  # an unbuilt catalog
    for k, slug in enumerate(("a", "b")):
        m = make_map(tmp_path / f"{slug}.tif", 600, 600, seed=k, mask="none", origin=(3_490_000.0 + 800 * k, 3_510_000.0))
        c.add_maps(slug, slug.upper(), {"reference": m, "query": m})
    code, _, err = run_dus(["build", "-c", str(cat), "--stage", "city-index", "-q"])
    assert code == 0, err
    city = DistrictCatalog.open(cat).city_artefacts()["city-index"].path
    before = city.read_bytes()
    code, _, err = run_dus(["build", "-c", str(cat), "--stage", "city-index", "--district", "a", "-q"])
    assert code == 2 and "would drop b" in err and len(err.splitlines()) == 1, err
    assert city.read_bytes() == before


def test_a_truncated_feature_cache_is_computed_again(flight, tmp_path):
    from geotiles.patches import write_patches
    from localize.backbones import load_backbone
    from localize.classifier import pooled_features

    lite = load_backbone("efficientnet-lite0")
    p = write_patches([flight["map"]], tmp_path / "p.h5", window=128, stride=128, resize=64, names=["a"]).path
    x, _, _ = pooled_features(lite, p)
    cache = next(tmp_path.glob(".p.feat-*.npz"))
    cache.write_bytes(cache.read_bytes()[:100])
    again, _, _ = pooled_features(lite, p)
    assert np.allclose(again, x) and cache.stat().st_size > 100
