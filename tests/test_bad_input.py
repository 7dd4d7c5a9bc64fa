"""Every command against every kind of bad input: exit code 2, one line that says what is
wrong, no traceback, nothing written and nothing changed.

The inputs (good and bad) are made once in a shared folder; each case runs ``dus`` in-process
with its outputs in a fresh folder, and both folders are compared before and after.
"""

from __future__ import annotations

import json
import re
import socket
from pathlib import Path

import h5py
import numpy as np
import pytest
import rasterio
from affine import Affine
from conftest import make_map, png_claiming

from geotiles.imaging import encode_png


def _snapshot(*folders: Path) -> dict[str, tuple[int, int, int]]:
    """Every file under the folders: (size, mtime_ns, mode)."""
    out = {}
    for f in folders:
        for p in sorted(Path(f).rglob("*")):
            st = p.stat()
            out[str(p)] = (st.st_size, st.st_mtime_ns, st.st_mode)
    return out


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, vgg):
    """Good and bad inputs of every kind: {name: path}."""
    import torch

    from geotiles.patches import write_patches
    from localize.classifier import train_classifier
    from localize.featurestore import StoreOptions, build_store

    d = tmp_path_factory.mktemp("inputs")
    p: dict[str, Path] = {}
    p["map"] = make_map(d / "map.tif", 256, 256, seed=1, mask="none")
    p["map2"] = make_map(d / "map2.tif", 256, 256, seed=2, mask="none", origin=(3_491_000.0, 3_510_000.0))
    data = p["map"].read_bytes()
    for ext in ("tif", "h5", "pt", "png", "geojson", "csv", "json"):
        p[f"empty.{ext}"] = d / f"empty.{ext}"
        p[f"empty.{ext}"].write_bytes(b"")
        p[f"corrupt.{ext}"] = d / f"corrupt.{ext}"
        p[f"corrupt.{ext}"].write_bytes(np.random.default_rng(0).bytes(4096))
    p["truncated.tif"] = d / "truncated.tif"
    p["truncated.tif"].write_bytes(data[: len(data) // 3])
    with rasterio.open(d / "nogeo.tif", "w", driver="GTiff", width=64, height=64, count=3, dtype="uint8") as ds:
        ds.write(np.full((3, 64, 64), 100, np.uint8))
    p["nogeo.tif"] = d / "nogeo.tif"
    p["tiny.tif"] = make_map(d / "tiny.tif", 1, 1, mask="none")
    # square in degrees at 30 N: 0.96 m wide and 1.11 m tall on the ground
    p["degrees.tif"] = make_map(d / "degrees.tif", 256, 256, seed=4, crs="EPSG:4326", origin=(31.3, 30.06), res=1e-5,
                                mask="none")
    p["badtag.tif"] = make_map(d / "badtag.tif", 160, 160, mask="none")  # a halo tag no halo writes
    with rasterio.open(p["badtag.tif"], "r+") as ds:
        ds.update_tags(DUS_DISTRICT_WINDOW="0 0 wide")
    with rasterio.open(d / "int8.tif", "w", driver="GTiff", width=64, height=64, count=3, dtype="int8",
                       crs="EPSG:3857", transform=Affine(1.19, 0, 3.49e6, 0, -1.19, 3.51e6)) as ds:
        ds.write(np.ones((3, 64, 64), np.int8))
    p["int8.tif"] = d / "int8.tif"
    p["small.tif"] = make_map(d / "small.tif", 40, 40, mask="none", res=0.5)  # 20 m; the model saw 66 m
    p["tiny.png"] = d / "tiny.png"
    p["tiny.png"].write_bytes(encode_png(np.zeros((1, 1, 3), np.uint8)))
    p["image.png"] = d / "image.png"
    p["image.png"].write_bytes(encode_png(np.random.default_rng(3).integers(0, 255, (160, 160, 3), dtype=np.uint8)))
    p["area.geojson"] = d / "area.geojson"
    p["area.geojson"].write_text(json.dumps({"type": "Polygon", "coordinates": [
        [[31.30, 30.04], [31.31, 30.04], [31.31, 30.05], [31.30, 30.05], [31.30, 30.04]]]}))
    p["line.geojson"] = d / "line.geojson"
    p["line.geojson"].write_text(json.dumps({"type": "LineString", "coordinates": [[31.3, 30.04], [31.31, 30.05]]}))
    p["patches.h5"] = write_patches([p["map"], p["map2"]], d / "patches.h5", window=64, stride=64, resize=32,
                                    names=["a", "b"]).path
    p["truncated.h5"] = d / "truncated.h5"
    p["truncated.h5"].write_bytes(Path(p["patches.h5"]).read_bytes()[:3000])
    with h5py.File(d / "other.h5", "w") as h5:
        h5["numbers"] = np.arange(10)
    p["other.h5"] = d / "other.h5"
    p["store.h5"] = build_store(p["map"], d / "store.h5", vgg, StoreOptions(window_px=128, stride_px=64), district="a").path
    clf, _ = train_classifier(vgg, p["patches.h5"], epochs=2)
    clf.save(d / "model.pt")
    p["model.pt"] = d / "model.pt"
    for name in ("empty", "corrupt"):  # a damaged model file with a good description beside it
        (d / f"{name}-model.json").write_text((d / "model.json").read_text())
        (d / f"{name}-model.pt").write_bytes(p[f"{name}.pt"].read_bytes())
        p[f"{name}-model.pt"] = d / f"{name}-model.pt"
    state = {k: v.clone() for k, v in list(vgg.module.state_dict().items())[:2]}
    torch.save(state, d / "weights.pt")
    p["truncated.pt"] = d / "truncated.pt"
    p["truncated.pt"].write_bytes((d / "weights.pt").read_bytes()[:2000])
    p["truncated-model.pt"] = d / "truncated-model.pt"
    p["truncated-model.pt"].write_bytes((d / "model.pt").read_bytes()[:500])
    (d / "truncated-model.json").write_text((d / "model.json").read_text())
    p["cameras.csv"] = d / "cameras.csv"
    p["cameras.csv"].write_text("image,heading\nnowhere.png,abc\n")
    p["other-patches.h5"] = write_patches([p["map"]], d / "other-patches.h5", window=64, stride=64, resize=32,
                                          names=["c"]).path
    p["bad-labels.h5"] = d / "bad-labels.h5"
    p["bad-labels.h5"].write_bytes(Path(p["patches.h5"]).read_bytes())
    with h5py.File(p["bad-labels.h5"], "a") as h5:
        h5["label"][0] = 9  # two district names: label 9 names none
    p["duplicate.csv"] = d / "duplicate.csv"
    p["duplicate.csv"].write_text("image,gsd\nimage.png,1.2\nimage.png,1.3\n")
    p["catalog"] = d / "catalog"
    from catalog.store import DistrictCatalog

    DistrictCatalog.init(p["catalog"], "synthetic7", size_px=512)
    p["flycat"] = d / "flycat"
    DistrictCatalog.init(p["flycat"]).add_maps("a", "A", {"reference": p["map"], "query": p["map"]})
    from geotiles.maps import DistrictMap

    with DistrictMap(p["map"]) as m:
        (lon0, lon1), (lat0, lat1) = m.lonlat([60, 200], [60, 200])
    p["path.geojson"] = d / "path.geojson"
    p["path.geojson"].write_text(json.dumps({"type": "LineString", "coordinates": [[lon0, lat0], [lon1, lat1]]}))
    p["broken-catalog"] = d / "broken-catalog"
    p["broken-catalog"].mkdir()
    (p["broken-catalog"] / "catalog.json").write_text("{not json")
    p["flight"] = d / "flight"
    p["flight"].mkdir()
    (p["flight"] / "flight.json").write_text("{not json")
    p["folder"] = d / "folder"
    p["folder"].mkdir()
    (p["folder"] / "keep.txt").write_text("a user's file\n")
    p["huge.png"] = d / "huge.png"
    p["huge.png"].write_bytes(png_claiming(50_000, 50_000))
    p["non-utf8.tif"] = d / "q\udcff\udcfe.tif"  # the bytes q\xff\xfe.tif: not UTF-8
    p["non-utf8.tif"].write_bytes(data)
    p["damaged-flight"] = d / "damaged-flight"
    (p["damaged-flight"] / "frames").mkdir(parents=True)
    (p["damaged-flight"] / "frames" / "000000.png").write_bytes(p["image.png"].read_bytes())
    (p["damaged-flight"] / "cameras.csv").write_text("image,time,heading,altitude,fov\nframes/000000.png,0,0,100,60\n")
    (p["damaged-flight"] / "poses.geojson").write_text('{"type": "FeatureCollection", "features": [{"type": "Fe')
    p["link"] = d / "link"
    p["link"].symlink_to(p["folder"])
    p["dir"] = d
    return p


def _busy_port() -> tuple[socket.socket, int]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    return s, s.getsockname()[1]


F = ["fetch", "--provider", "{dir}/tiles-missing", "--bbox", "31.30", "30.04", "31.31", "30.05", "-z", "15"]
FETCH = ["fetch", "--provider", "esri", "--bbox", "31.30", "30.04", "31.31", "30.05", "-z", "15", "--retries", "0"]
IDX = ["index", "-o", "{out}/s.h5", "--window", "128", "--stride", "64"]
TRAIN = ["train", "-o", "{out}/m.pt", "--epochs", "1"]
LOC = ["locate", "--store", "{store.h5}", "--gsd", "1.2", "-o", "{out}/p.geojson"]
EVR = ["evaluate-retrieval", "--per-district", "1", "--out-dir", "{out}/ev"]

CASES = {
    # fetch
    "fetch-crs-unknown": ([*FETCH, "--crs", "EPSG:999999", "-o", "{out}/m.tif"], "CRS"),
    "fetch-crs-garbage": ([*FETCH, "--crs", "foo", "-o", "{out}/m.tif"], "CRS"),
    "fetch-bbox-nan": ([*FETCH[:3], "--bbox", "31.3", "nan", "31.31", "30.05", "-z", "15", "-o", "{out}/m.tif"],
                       "finite"),
    "fetch-bbox-inverted": ([*FETCH[:3], "--bbox", "31.31", "30.05", "31.30", "30.04", "-z", "15",
                             "-o", "{out}/m.tif"], "bbox"),
    "fetch-zoom-absurd": ([*FETCH[:8], "-z", "99", "-o", "{out}/m.tif"], "zoom"),
    "fetch-max-tiles-0": ([*FETCH, "--max-tiles", "0", "-o", "{out}/m.tif"], "max-tiles"),
    "fetch-max-missing-2": ([*FETCH, "--max-missing", "2", "-o", "{out}/m.tif"], "max-missing"),
    "fetch-provider-missing": ([*F, "-o", "{out}/m.tif"], "provider"),
    "fetch-geojson-missing": (["fetch", "--provider", "esri", "--geojson", "{dir}/nope.geojson", "-z", "15",
                               "-o", "{out}/m.tif"], "nope.geojson"),
    "fetch-geojson-empty": (["fetch", "--provider", "esri", "--geojson", "{empty.geojson}", "-z", "15",
                             "-o", "{out}/m.tif"], "JSON"),
    "fetch-geojson-corrupt": (["fetch", "--provider", "esri", "--geojson", "{corrupt.geojson}", "-z", "15",
                               "-o", "{out}/m.tif"], "JSON"),
    "fetch-geojson-line": (["fetch", "--provider", "esri", "--geojson", "{line.geojson}", "-z", "15",
                            "-o", "{out}/m.tif"], "Polygon"),
    "fetch-output-is-input": (["fetch", "--provider", "esri", "--geojson", "{area.geojson}", "-z", "15",
                               "-o", "{area.geojson}", "--overwrite"], "also an input"),
    "fetch-output-exists": ([*FETCH, "-o", "{map}"], "exists"),
    "fetch-output-folder-missing": ([*FETCH, "-o", "{out}/no/m.tif"], "does not exist"),
    # serve
    "serve-port-in-use": (["serve", "--synthetic", "synthetic7", "--port", "{busy_port}"], "cannot listen"),
    "serve-bad-host": (["serve", "--synthetic", "synthetic7", "--host", "no-such-host.invalid", "--port", "0"],
                       "cannot listen"),
    "serve-folder-missing": (["serve", "{dir}/no-tiles"], "does not exist"),
    # patches
    **{f"patches-{k}": (["patches", "{%s}" % k, "-o", "{out}/p.h5", "--window", "64"], needle) for k, needle in [
        ("empty.tif", "empty.tif"), ("corrupt.tif", "corrupt.tif"), ("truncated.tif", "truncated.tif"),
        ("nogeo.tif", "georeferencing"), ("tiny.tif", "too small"), ("int8.tif", "int8"),
        ("image.png", "image.png")]},
    "patches-missing": (["patches", "{dir}/nope.tif", "-o", "{out}/p.h5", "--window", "64"], "nope.tif"),
    "patches-resize-huge": (["patches", "{map}", "-o", "{out}/p.h5", "--window", "64", "--resize", "100000"],
                            "resize"),
    "patches-window-tiny": (["patches", "{map}", "-o", "{out}/p.h5", "--window", "4"], "window"),
    "patches-split-nan": (["patches", "{map}", "-o", "{out}/p.h5", "--window", "64", "--split", "nan"], "finite"),
    "patches-output-is-input": (["patches", "{map}", "-o", "{map}", "--window", "64", "--overwrite"],
                                "also an input"),
    "patches-output-exists": (["patches", "{map}", "-o", "{patches.h5}", "--window", "64"], "exists"),
    # index
    **{f"index-{k}": ([*IDX, "{%s}" % k], needle) for k, needle in [
        ("empty.tif", "empty.tif"), ("corrupt.tif", "corrupt.tif"), ("truncated.tif", "truncated.tif"),
        ("nogeo.tif", "georeferencing"), ("tiny.tif", "too small"), ("image.png", "image.png"),
        ("badtag.tif", "DUS_DISTRICT_WINDOW")]},
    "index-output-is-input": (["index", "{map}", "-o", "{map}", "--overwrite", "--window", "128"], "also an input"),
    **{f"index-weights-{k}": ([*IDX, "{map}", "--weights", "{%s}" % k], "weights") for k in
       ("empty.pt", "corrupt.pt", "truncated.pt")},
    "index-weights-missing": ([*IDX, "{map}", "--weights", "{dir}/nope.pt"], "nope.pt"),
    # train
    **{f"train-{k}": ([*TRAIN, "--patches", "{%s}" % k], needle) for k, needle in [
        ("empty.h5", "empty.h5"), ("corrupt.h5", "corrupt.h5"), ("truncated.h5", "truncated.h5"),
        ("other.h5", "patch file"), ("map", "map.tif")]},
    "train-lr-nan": ([*TRAIN, "--patches", "{patches.h5}", "--lr", "nan"], "finite"),
    "train-lr-inf": ([*TRAIN, "--patches", "{patches.h5}", "--lr", "inf"], "finite"),
    "train-output-is-input": (["train", "--patches", "{patches.h5}", "-o", "{patches.h5}", "--overwrite"],
                              "also an input"),
    "train-tap-of-another-backbone": ([*TRAIN, "--patches", "{patches.h5}", "--backbone", "efficientnet-lite0",
                                       "--tap", "block4_pool"], "no layer"),
    "train-weights-corrupt": ([*TRAIN, "--patches", "{patches.h5}", "--weights", "{corrupt.pt}"], "weights"),
    # evaluate, classify
    **{f"evaluate-{k}": (["evaluate", "--model", "{%s}" % k, "--patches", "{patches.h5}"], "model") for k in
       ("empty-model.pt", "corrupt-model.pt", "truncated-model.pt", "corrupt.pt")},
    "evaluate-patches-corrupt": (["evaluate", "--model", "{model.pt}", "--patches", "{corrupt.h5}"], "corrupt.h5"),
    "evaluate-out-dir-not-empty": (["evaluate", "--model", "{model.pt}", "--patches", "{patches.h5}",
                                    "--out-dir", "{folder}"], "not empty"),
    **{f"classify-model-{k}": (["classify", "--model", "{%s}" % k, "{image.png}"], "model") for k in
       ("empty-model.pt", "corrupt-model.pt", "truncated-model.pt")},
    "classify-image-corrupt": (["classify", "--model", "{model.pt}", "{corrupt.png}"], "corrupt.png"),
    "classify-image-empty": (["classify", "--model", "{model.pt}", "{empty.png}"], "empty.png"),
    "classify-image-1px": (["classify", "--model", "{model.pt}", "{tiny.png}"], "too small"),
    "classify-image-small-on-the-ground": (["classify", "--model", "{model.pt}", "{small.tif}"], "too small"),
    # locate
    **{f"locate-store-{k}": (["locate", "--store", "{%s}" % k, "--gsd", "1.2", "{image.png}", "-o",
                              "{out}/p.geojson"], k) for k in
       ("empty.h5", "corrupt.h5", "truncated.h5", "patches.h5", "map")},
    **{f"locate-image-{k}": ([*LOC, "{%s}" % k], k) for k in ("empty.png", "corrupt.png", "truncated.tif")},
    "locate-image-1px": ([*LOC, "{tiny.png}"], "the query covers 1 m"),
    "locate-heading-nan": ([*LOC, "{image.png}", "--heading", "nan"], "finite"),
    "locate-heading-inf": ([*LOC, "{image.png}", "--heading", "inf"], "finite"),
    "locate-gsd-0": ([*LOC, "{image.png}", "--gsd", "0"], "gsd"),
    "locate-model-empty": ([*LOC, "{image.png}", "--model", "{empty-model.pt}"], "model"),
    "locate-cameras-bad": ([*LOC, "--cameras", "{cameras.csv}"], "cameras.csv"),
    "locate-cameras-empty": ([*LOC, "--cameras", "{empty.csv}"], "empty.csv"),
    "locate-output-is-input": (["locate", "--store", "{store.h5}", "--gsd", "1.2", "{image.png}", "-o",
                                "{image.png}", "--overwrite"], "also an input"),
    "locate-output-exists": ([*LOC[:-1], "{area.geojson}", "{image.png}"], "exists"),
    # evaluate-retrieval
    **{f"evaluate-retrieval-{k}": ([*EVR, "--store", "{store.h5}", "--query-map", "{%s}" % k], needle) for k, needle
       in [("empty.tif", "empty.tif"), ("corrupt.tif", "corrupt.tif"), ("truncated.tif", "truncated.tif"),
           ("nogeo.tif", "georeferencing"), ("tiny.tif", "too small")]},
    "evaluate-retrieval-query-in-degrees": ([*EVR, "--store", "{store.h5}", "--query-map", "{degrees.tif}"],
                                            "gdalwarp -t_srs EPSG:32636"),
    "evaluate-retrieval-store-corrupt": ([*EVR, "--store", "{corrupt.h5}", "--query-map", "{map}"], "corrupt.h5"),
    "evaluate-retrieval-out-dir-not-empty": ([*EVR[:-1], "{folder}", "--store", "{store.h5}", "--query-map",
                                              "{map}"], "not empty"),
    "evaluate-retrieval-unpaired": ([*EVR, "--store", "{store.h5}", "--store", "{store.h5}", "--query-map",
                                     "{map}"], "pairs"),
    # catalog, build, demo, sweep
    "catalog-add-slug-newline": (["catalog", "add", "syn\n", "-c", "{catalog}", "--reference", "{map}", "--query", "{map2}"], "slug"),
    "catalog-add-map-corrupt": (["catalog", "add", "x", "-c", "{catalog}", "--reference", "{corrupt.tif}", "--query", "{map2}"],
                                "corrupt.tif"),
    "catalog-add-map-nogeo": (["catalog", "add", "x", "-c", "{catalog}", "--reference", "{nogeo.tif}", "--query", "{map2}"],
                              "georeferencing"),
    "catalog-add-reference-in-degrees": (["catalog", "add", "x", "-c", "{catalog}", "--reference", "{degrees.tif}",
                                          "--query", "{map2}"], "gdalwarp -t_srs EPSG:32636"),
    "catalog-init-exists": (["catalog", "init", "-c", "{catalog}", "--preset", "synthetic7"], "already"),
    "catalog-list-corrupt": (["catalog", "list", "-c", "{broken-catalog}"], "damaged"),
    "build-catalog-corrupt": (["build", "-c", "{broken-catalog}"], "damaged"),
    "build-district-unknown": (["build", "-c", "{catalog}", "--district", "atlantis"], "atlantis"),
    "build-scheduler-and-workers": (["build", "-c", "{catalog}", "--scheduler", "tcp://127.0.0.1:9", "--workers", "2"],
                                    "not both"),
    "build-workers-zero": (["build", "-c", "{catalog}", "--workers", "0"], "range"),
    "build-scheduler-unreachable": (["build", "-c", "{catalog}", "--scheduler", "tcp://127.0.0.1:9"], "no Dask scheduler"),
    "demo-folder-not-its-own": (["demo", "--out-dir", "{folder}"], "did not make"),
    "demo-size-tiny": (["demo", "--out-dir", "{out}/demo", "--size", "300"], "512"),
    "sweep-catalog-missing": (["sweep", "-c", "{dir}/nope", "--out-dir", "{out}/sw"], "no catalog"),
    "sweep-out-dir-not-empty": (["sweep", "-c", "{catalog}", "--out-dir", "{folder}"], "not empty"),
    # flights
    "fly-catalog-missing": (["fly", "--frames", "5", "-c", "{dir}/nope", "--random", "--out-dir", "{out}/f"], "no catalog"),
    "fly-path-empty": (["fly", "--frames", "5", "-c", "{flycat}", "--path", "{empty.geojson}", "--out-dir", "{out}/f"], "JSON"),
    "fly-path-corrupt": (["fly", "--frames", "5", "-c", "{flycat}", "--path", "{corrupt.geojson}", "--out-dir", "{out}/f"], "JSON"),
    "fly-speed-nan": (["fly", "--frames", "5", "-c", "{catalog}", "--random", "--speed", "nan", "--out-dir", "{out}/f"], "finite"),
    "fly-out-dir-not-empty": (["fly", "--frames", "5", "-c", "{flycat}", "--path", "{path.geojson}", "--out-dir",
                               "{folder}"], "exists"),
    "fly-path-polygon": (["fly", "--frames", "5", "-c", "{flycat}", "--path", "{area.geojson}", "--out-dir",
                          "{out}/f"], "LineString"),
    "fly-path-elsewhere": (["fly", "--frames", "5", "-c", "{flycat}", "--path", "{line.geojson}", "--out-dir",
                            "{out}/f"], "no district"),
    "track-flight-missing": (["track", "{dir}/nope", "-c", "{catalog}", "-o", "{out}/t.geojson"], "nope"),
    "track-flight-corrupt": (["track", "{flight}", "-c", "{catalog}", "-o", "{out}/t.geojson"], "flight"),
    "track-flight-not-a-flight": (["track", "{folder}", "-c", "{catalog}", "-o", "{out}/t.geojson"],
                                  "dus fly ... --out-dir"),
    "track-output-exists": (["track", "{flight}", "-c", "{catalog}", "-o", "{area.geojson}"], "exists"),
    # the second pass: huge headers, names that are not UTF-8, damaged side files, symlinked outputs
    "locate-image-huge-png": ([*LOC, "{huge.png}"], "pixels"),
    "locate-image-non-utf8": (["locate", "--store", "{store.h5}", "{non-utf8.tif}", "-o", "{out}/p.geojson"],
                              "not UTF-8"),
    "add-map-non-utf8": (["catalog", "add", "x", "-c", "{catalog}", "--reference", "{non-utf8.tif}", "--query",
                          "{map}"], "not UTF-8"),
    "add-map-truncated": (["catalog", "add", "x", "-c", "{catalog}", "--reference", "{truncated.tif}", "--query",
                           "{map}"], "truncated"),
    "track-poses-truncated": (["track", "{damaged-flight}", "-c", "{catalog}", "-o", "{out}/t.geojson"], "damaged"),
    "track-output-is-the-truth": (["track", "{damaged-flight}", "-c", "{catalog}", "-o",
                                   "{damaged-flight}/poses.geojson", "--overwrite"], "also an input"),
    "fly-out-dir-symlink": (["fly", "--frames", "5", "-c", "{flycat}", "--path", "{path.geojson}", "--out-dir",
                             "{link}", "--overwrite"], "symbolic link"),
    "fly-seed-negative": (["fly", "--frames", "5", "-c", "{flycat}", "--random", "--seed", "-1", "--out-dir",
                           "{out}/f"], "seed"),
    "fly-speed-huge": (["fly", "--frames", "5", "-c", "{flycat}", "--path", "{path.geojson}", "--speed", "1e308",
                        "--out-dir", "{out}/f"], "m/s"),
    "cameras-duplicate": ([*LOC, "--cameras", "{duplicate.csv}"], "one row"),
    "train-val-other-districts": (["train", "-q", "--patches", "{patches.h5}", "--val", "{other-patches.h5}", "-o",
                                   "{out}/m.pt"], "not among"),
    "train-labels-out-of-range": (["train", "-q", "--patches", "{bad-labels.h5}", "-o", "{out}/m.pt"], "labels run"),
    "evaluate-retrieval-tolerance-without-rotate": (["evaluate-retrieval", "--store", "{store.h5}", "--query-map",
                                                     "{map}", "--heading-tolerance", "5", "--out-dir", "{out}/ev"],
                                                    "goes with --rotate tolerance"),
    "name-control-characters": (["catalog", "add", "x", "-c", "{catalog}", "--name", "a\nb", "--bbox", "31.3", "30.0",
                                 "31.31", "30.01", "--reference", "esri", "--query", "bing"], "control character"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_gets_one_line_and_changes_nothing(case, inputs, run_dus, tmp_path):
    args, needle = CASES[case]
    out = tmp_path / "out"
    out.mkdir()
    sock, port = _busy_port()
    try:
        names = {k: str(v) for k, v in inputs.items()} | {"out": str(out), "busy_port": str(port)}
        argv = [re.sub(r"\{([^{}]+)\}", lambda m: names[m[1]], a) for a in args]
        before = _snapshot(inputs["dir"], out)
        code, stdout, err = run_dus(argv)
    finally:
        sock.close()
    assert code == 2, (code, stdout, err)
    assert len(err.splitlines()) == 1 and err.startswith("dus: error:"), err
    assert "Traceback" not in err and needle.lower() in err.lower(), err
    assert _snapshot(inputs["dir"], out) == before, "a bad command wrote or changed files"
