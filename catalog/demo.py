"""``dus demo``: the whole pipeline on the built-in synthetic city, with no network.

It serves the city's two renderings on loopback HTTP, builds a catalog of the
seven districts, fetches every district in both roles, and writes a report
folder: ``report.json``, ``report.md`` and PNG thumbnails of every district in
both renderings. Each later capability adds its stage here.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from geotiles.errors import InvalidParameter, OutputError, first_line
from geotiles.files import atomic_copy, atomic_write_text, dumps_json
from geotiles.maps import DistrictMap
from geotiles.samplers import GridSampler
from geotiles.server import TileServer
from geotiles.synthetic import DEMO_SIZE_PX, SyntheticCity
from localize.registry import FAST_BACKBONE

from .build import build
from .demoreport import contact_sheet, markdown_report, report_page, thumbnail
from .errors import CatalogError
from .presets import preset_districts
from .store import DistrictCatalog

#: The demo cuts 500 px windows: its districts need a little more.
DEMO_MIN_SIZE_PX = 512


def sample_windows(path: Path, size: int, stride: int) -> list[np.ndarray]:
    """Square windows (size, size, 3) of a district map on a regular grid (only fully valid ones)."""
    with DistrictMap(path) as m:
        got = GridSampler(window=size, stride=stride, max_masked=0.0).sample(m.valid_mask())
        return [img for _, _, img, _ in m.windows(got.positions, size)]


#: Everything the demo writes in its folder; a rerun replaces these and touches nothing else.
DEMO_OUTPUTS = ("catalog", "flight-catalog", "thumbnails", "flight", "districts.png", "confusion.png",
                "positions.geojson", "retrieval.md", "report.json", "report.md", "track.geojson", "track.csv",
                "track-errors.png", "track-map.png", "track-summary.json", "track-reliability.png", "index.html")
#: The mark of a folder the demo made (JSON: the outputs it owns).
DEMO_MARK = ".dus-demo.json"


def reuse_catalog(root: Path, preset: str, size_px: int) -> None:
    """Keep the catalog an earlier (perhaps interrupted) demo run left at ``root`` if it is of
    ``preset`` at ``size_px``, so the build resumes; otherwise make it anew, removing only the
    files that catalog lists as its own (:meth:`DistrictCatalog.files`), never a whole tree."""
    if root.is_symlink():
        raise OutputError(f"{root} is a symbolic link: the demo writes its catalog only in its own folder")
    if root.exists():
        want = {t.slug: t.providers for t in preset_districts(preset, size_px=size_px)}
        try:
            old = DistrictCatalog.open(root)
            same = {d.slug: d.providers for d in old.districts()} == want
            files = old.files()
        except CatalogError as exc:
            raise OutputError(f"the demo's catalog at {root} is damaged ({first_line(exc)}): remove it, or give "
                              "--out-dir a new folder") from None
        if same:
            return
        for f in files:
            if f.is_file() and root.resolve() in f.resolve().parents:
                f.unlink()
    DistrictCatalog.init(root, preset, size_px=size_px)


def claim_demo_folder(out: Path) -> None:
    """Make ``out`` the demo's: a new or empty folder, or one an earlier demo made (its
    :data:`DEMO_MARK`, and nothing else, says so); refuse any other folder, and any of the demo's
    outputs there that is a symbolic link, so that no file of the user's is touched."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise OutputError(f"demo folder is a file or a symbolic link: {out}")
    if out.is_dir() and any(out.iterdir()) and not (out / DEMO_MARK).is_file():
        raise OutputError(f"{out} holds files the demo did not make: give --out-dir a new or empty folder")
    links = [name for name in DEMO_OUTPUTS if (out / name).is_symlink()]
    if links:
        raise OutputError(f"{out / links[0]} is a symbolic link: the demo replaces only its own files")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / DEMO_MARK, dumps_json({"outputs": list(DEMO_OUTPUTS)}) + "\n")


def run_demo(out: str | Path = "demo-out", *, size_px: int = DEMO_SIZE_PX, jobs: int = 2, quiet: bool = False,
             backbone: str = FAST_BACKBONE, flight: bool = True, runtime: str | None = None,
             precision: str | None = None, log: Callable[[str], None] = print) -> dict:
    """Run the demo into ``out`` (see :func:`claim_demo_folder`; an earlier run's catalog is
    resumed, :func:`reuse_catalog`) and return the report; ``flight`` adds the flight stage
    (:func:`flight_stage`, its backbone run by ``runtime`` at ``precision``: by default the
    fastest this machine has, :func:`localize.runtimes.fastest_cpu_runtime`). Writes
    ``report.json``, ``report.md`` and ``index.html`` (:func:`~catalog.demoreport.report_page`)."""
    from localize.baselines import colour_histogram_baseline

    t0 = time.perf_counter()
    if size_px < DEMO_MIN_SIZE_PX:
        raise InvalidParameter(f"demo districts must be at least {DEMO_MIN_SIZE_PX} px (500 px windows), got {size_px}")
    out = Path(out)
    claim_demo_folder(out)
    cat_dir = out / "catalog"
    reuse_catalog(cat_dir, "synthetic7", size_px)
    thumbs = out / "thumbnails"
    thumbs.mkdir(exist_ok=True)
    report: dict = {"city": "synthetic7", "district_size_px_at_zoom17": size_px, "stages": {}, "out": str(out)}
    specs = DistrictCatalog.open(cat_dir).districts()[0].providers  # role -> synthetic provider spec
    with TileServer(SyntheticCity("synthetic7", "reference", size_px).tile_bytes) as ref_srv, \
            TileServer(SyntheticCity("synthetic7", "query", size_px).tile_bytes) as qry_srv:
        log(f"serving the synthetic city: reference {ref_srv.template()}  query {qry_srv.template()}")
        t = time.perf_counter()
        rep = build(cat_dir, stages=["fetch"], jobs=jobs, quiet=True, log=None if quiet else log,
                    mirrors={specs["reference"]: ref_srv.template(), specs["query"]: qry_srv.template()})
        report["stages"]["fetch"] = {"seconds": round(time.perf_counter() - t, 1), "built": len(rep.built),
                                     "tiles_served": ref_srv.requests + qry_srv.requests,
                                     "providers": {k: f"{v} (served on loopback HTTP)" for k, v in specs.items()}}
    cat = DistrictCatalog.open(cat_dir)
    report["stac_items_valid"] = cat.validate()
    rows, districts = [], []
    train, ytr, test, yte = [], [], [], []
    for label, d in enumerate(cat.districts()):
        ref_path, qry_path = d.artefacts["reference-map"].path, d.artefacts["query-map"].path
        ref = thumbnail(ref_path, thumbs / f"{d.slug}-reference.png")
        qry = thumbnail(qry_path, thumbs / f"{d.slug}-query.png")
        rows.append((d.name, ref, qry))
        with DistrictMap(ref_path) as m:
            shape = (m.width, m.height)
        districts.append({"slug": d.slug, "name": d.name, "style": d.style, "map_px": list(shape),
                          "reference_map": str(ref_path.relative_to(out)), "query_map": str(qry_path.relative_to(out))})
        for x in sample_windows(ref_path, 256, 128):
            train.append(x)
            ytr.append(label)
        for x in sample_windows(qry_path, 256, 192):
            test.append(x)
            yte.append(label)
    contact_sheet(rows, out / "districts.png")
    report["districts"] = districts
    report["colour_histogram_baseline"] = {
        "protocol": "256 px windows; train on the reference rendering, test on the query rendering",
        "train_windows": len(train), "test_windows": len(test),
        **{k: round(v, 3) for k, v in colour_histogram_baseline(train, ytr, test, yte).items()},
    }
    report["stages"]["classifier"] = classifier_stage(cat, out, backbone, log)
    report["stages"]["retrieval"] = retrieval_stage(cat, out, log)
    if flight:
        if runtime is None:
            from localize.runtimes import fastest_cpu_runtime

            runtime, fast = fastest_cpu_runtime()
            precision = precision or fast
        report["stages"]["flight"] = flight_stage(out, runtime=runtime, precision=precision or "fp32", log=log)
    report["seconds"] = round(time.perf_counter() - t0, 1)
    atomic_write_text(out / "report.json", dumps_json(report, indent=2) + "\n")
    atomic_write_text(out / "report.md", md := markdown_report(report))
    report_page(out, md)
    log(f"report: {out / 'report.md'}; the page, with its maps: {out / 'index.html'}  ({report['seconds']} s)")
    return report


def classifier_stage(cat: DistrictCatalog, out: Path, backbone: str, log: Callable[[str], None]) -> dict:
    """``dus build``'s patch and classifier stages: train on the reference patches, test on the query ones."""
    t = time.perf_counter()
    build(cat.root, stages=["patches", "classifier"], backbone=backbone, quiet=True)
    cat = DistrictCatalog.open(cat.root)
    model = cat.city_artefacts()["classifier"].path
    meta = json.loads(model.with_suffix(".json").read_text())
    atomic_copy(model.with_name(f"{model.stem}-confusion.png"), out / "confusion.png")
    test = meta["test"]
    log(f"district classifier ({backbone}): cross-provider accuracy {test['accuracy']:.1%}")
    return {"backbone": backbone, "window_px": meta["window_px"], "model": str(model.relative_to(out)),
            "train_patches": sum(_patch_count(p) for p in meta["train_patches"]), "test_patches": test["patches"],
            "train_accuracy": round(meta["train_accuracy"], 4), "cross_provider_accuracy": round(test["accuracy"], 4),
            "seconds": round(time.perf_counter() - t, 1)}


def retrieval_stage(cat: DistrictCatalog, out: Path, log: Callable[[str], None]) -> dict:
    """``dus build``'s index and retrieval stages: a feature store per district, query windows
    localized against it, positions written as GeoJSON."""
    t = time.perf_counter()
    build(cat.root, stages=["index", "retrieval"], quiet=True)
    res = json.loads((cat.root / "retrieval.json").read_text())
    atomic_copy(cat.root / "positions.geojson", out / "positions.geojson")
    atomic_copy(cat.root / "retrieval.md", out / "retrieval.md")
    a = res["all"]
    log(f"retrieval: median {a['retrieval']['median_m']:.1f} m, refined median {a['refined']['median_m']:.1f} m "
        f"over {a['retrieval']['count']} query windows")
    return {"queries": a["retrieval"]["count"], "retrieval": a["retrieval"], "refined": a["refined"],
            "seconds_per_query": round(res["seconds_per_query"], 2), "store": res["store"],
            "bytes_per_patch": next(iter(res["districts"].values()))["store_bytes_per_patch"],
            "positions": "positions.geojson", "seconds": round(time.perf_counter() - t, 1)}


#: The demo's flight: two 1024 px districts of the adjoining city (whatever the demo's district
#: size), from 240 m west of the first's middle to 100 m east of the second's, at the paper's
#: camera, default faults.
FLIGHT_DISTRICTS = ("sheikh-zayed", "nasr-city")
FLIGHT_SIZE_PX = 1024
FLIGHT_FRAMES, FLIGHT_SEED = 36, 0
#: Every this many frames is also localized on its own (a full search), for the comparison.
SINGLE_EVERY = 6


def flight_stage(out: Path, *, single_every: int = SINGLE_EVERY, runtime: str = "torch", precision: str = "fp32",
                 log: Callable[[str], None] = print) -> dict:
    """A short flight across a district boundary: ``dus fly`` over two districts of the adjoining
    city (its own catalog, built to the index stage), then ``dus track`` with every frame also
    localized on its own (every sixth frame); the backbone run by ``runtime`` at ``precision``
    (:func:`localize.backbones.load_backbone`)."""
    import math

    from localize.backbones import load_backbone
    from localize.flight import FlightPlan, fly, read_flight
    from localize.loop import track_flight
    from localize.track import TrackOptions, summarize
    from localize.trackreport import write_track

    from .build import INDEX_PARAMS
    from .flights import FlightLocators, query_maps, reference_maps, store_windows

    t = time.perf_counter()
    root = out / "flight-catalog"
    reuse_catalog(root, "adjoining7", FLIGHT_SIZE_PX)
    build(root, stages=["fetch", "index"], districts=list(FLIGHT_DISTRICTS), quiet=True)
    cat = DistrictCatalog.open(root)
    a, b = (cat.district(s).bbox for s in FLIGHT_DISTRICTS)
    lat = 0.5 * (a[1] + a[3])
    deg_m = 1 / (111_320 * math.cos(math.radians(lat)))
    path = ((0.5 * (a[0] + a[2]) - 240 * deg_m, lat + 0.0004), (0.5 * (b[0] + b[2]) + 100 * deg_m, lat - 0.0004))
    maps = query_maps(cat)
    try:
        plan = FlightPlan(path=path, frames=FLIGHT_FRAMES, seed=FLIGHT_SEED)
        fs = fly(plan, maps, out / "flight", overwrite=True)
    finally:
        for m in maps.values():
            m.close()
    backbone = load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"], runtime=runtime, precision=precision)
    with FlightLocators(store_windows(cat), backbone, refine=True) as locators:  # as dus track does
        opts = TrackOptions(single_frame=single_every > 0, single_every=max(1, single_every))
        frames = track_flight(read_flight(out / "flight"), locators, opts)
    s = summarize(frames)
    write_track(frames, s, out / "track.geojson", reference_maps(cat))
    e, one = s.error_m, s.single_error_m
    log(f"flight: {fs.frames} frames over {', '.join(fs.districts)}; district accuracy {s.district_accuracy:.1%}, "
        f"track median {e.get('median', float('nan')):.1f} m (single frames {one.get('median', float('nan')):.1f} m)")
    return {"frames": fs.frames, "length_m": round(fs.length_m), "speed_mps": round(plan.speed, 1),
            "runtime": f"{runtime} {precision}",
            "districts": fs.districts, "altitude_m": plan.camera.altitude_m, "fov_deg": plan.camera.fov_deg,
            "seed": FLIGHT_SEED, "converged_at": s.converged_at, "fixes": s.fixes, "tracked": s.tracked,
            "district_accuracy": s.district_accuracy, "single_district_accuracy": s.single_district_accuracy,
            "track_error_m": e, "single_error_m": one, "seconds_per_frame": s.seconds_per_frame,
            "track": "track.geojson", "seconds": round(time.perf_counter() - t, 1)}


def _patch_count(path: str) -> int:
    import h5py

    with h5py.File(path) as h5:
        return int(h5["label"].shape[0])
