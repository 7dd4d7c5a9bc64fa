"""Benchmark: whole flights, tracked, over a distribution of paths.

Data (``--data``):

* ``synthetic`` (default): a catalog of the adjoining city (``--size`` px a district, all seven
  districts, edge to edge) built to the index stage (``--fitted-stores``: with store windows
  that fit the frames at any heading);
* ``naip``: a district made from the NAIP 2010 map (reference) and the 2020 map (query) of
  ``--shared``/naip;
* ``joplin``: a district made from the Joplin 2011 pre-tornado map (reference) and the
  post-tornado one (query) of ``--shared``/joplin, cut to the part both cover, with stores
  sized for the camera (``--altitude``, ``--fov``).

Paths (``--path``): ``random`` (``dus fly --random``: one flight per seed of ``--seeds``) or
``diagonal`` (the query map's diagonal, 15 % in from its corners, or west to east across the
synthetic city's first row). Every flight has the default faults and is tracked with the
fine stage (``dus track --refine``).

Prints one JSON object: one row per flight (frame of convergence, median / p95 / max error
after it, fixes or positions more than 50 m off, the 95 % radius's coverage, the share of
frames from convergence on with a position, seconds per frame by mode) and the same pooled
over all flights; writes one picture of every flight's error over time beside the tracks.

``--runtime``/``--precision`` choose how the backbone runs (``dus track --runtime``);
``--compare RUNTIME:PRECISION`` also tracks every flight that way, side by side in the same
process (rows tagged by ``backbone_run``), e.g. ``--runtime openvino --precision bf16 --compare
torch:fp32`` for the fast runtime beside the baseline.

Run: .venv/bin/python benchmarks/flight.py --data naip --path random --seeds 0-4 [--frames 100]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import tempfile
import time
from pathlib import Path

import numpy as np


def seeds_arg(text: str) -> list[int]:
    """``0-4`` or ``0,2,5``."""
    if "-" in text:
        a, b = text.split("-", 1)
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def read_flights(ap: argparse.ArgumentParser, folders: list[Path], truth_for: str | None = None) -> list:
    """The flight folders (:func:`localize.flight.read_flight`), every one read and checked before
    any work: a bad one is ``ap``'s one-line error (exit 2), and so is one without poses.geojson
    when ``truth_for`` says what the truth is needed for."""
    from localize.errors import FlightError
    from localize.flight import read_flight

    flights = []
    for folder in folders:
        try:
            flight = read_flight(folder)
        except FlightError as exc:
            ap.error(str(exc))
        if truth_for is not None and flight.truth is None:
            ap.error(f"{folder} holds no poses.geojson: {truth_for}")
        flights.append(flight)
    return flights


def synthetic_catalog(work: Path, size: int, window_m: float | None) -> tuple[Path, list[list[float]]]:
    from catalog.build import build
    from catalog.store import DistrictCatalog

    root = work / (f"adjoining-{size}" + ("" if window_m is None else f"-{window_m:.0f}m"))
    if not (root / "catalog.json").exists():
        DistrictCatalog.init(root, "adjoining7", size_px=size, windows_m=None if window_m is None else [window_m])
    build(root, stages=["fetch", "patches", "classifier", "index"])
    cat = DistrictCatalog.open(root)
    slugs = ["sheikh-zayed", "nasr-city", "heliopolis"]
    w, e = cat.district(slugs[0]).bbox, cat.district(slugs[-1]).bbox
    lat = 0.5 * (w[1] + w[3])
    span = e[2] - w[0]
    return root, [[w[0] + 0.08 * span, lat + 0.1 * (w[3] - w[1])], [e[2] - 0.08 * span, lat - 0.1 * (w[3] - w[1])]]


def local_catalog(work: Path, name: str, ref: Path, qry: Path, window_m: float | None) -> Path:
    from catalog.build import build
    from catalog.store import DistrictCatalog

    root = work / (name if window_m is None else f"{name}-{window_m:.0f}m")
    if not (root / "catalog.json").exists():
        cat = DistrictCatalog.init(root)
        cat.add_maps(name, name, {"reference": ref, "query": qry}, common=True,
                     windows_m=None if window_m is None else [window_m])
    build(root, stages=["index"])
    return root


def diagonal(root: Path) -> list[list[float]]:
    from catalog.flights import query_maps
    from catalog.store import DistrictCatalog

    maps = query_maps(DistrictCatalog.open(root))
    try:
        m = next(iter(maps.values()))
        a = m.lonlat(0.15 * m.width, 0.15 * m.height)
        b = m.lonlat(0.85 * m.width, 0.85 * m.height)
    finally:
        for m in maps.values():
            m.close()
    return [[float(a[0]), float(a[1])], [float(b[0]), float(b[1])]]


def row(seed: int | None, fs, s, track_s: float) -> dict:
    """A flown flight's row: its seed, frames and length (``fs``, the fly summary) and its track's
    figures (:func:`track_row`)."""
    return {"seed": seed, "frames": fs.frames, "over_maps": fs.covered, "length_m": round(fs.length_m),
            **track_row(s, track_s)}


def track_row(s, track_s: float) -> dict:
    """A tracked flight's figures (``s``, :func:`localize.track.summarize`) and tracking time."""
    e = s.error_m
    return {"converged_at": s.converged_at, "median_m": _r(e.get("median")), "p95_m": _r(e.get("p95")),
            "max_m": _r(e.get("max")), "wrong_over_50m": s.wrong, "coverage95": _r(s.coverage95, 3),
            "tracked_share": _r(e.get("tracked_share"), 3), "fixes": s.fixes,
            "district_accuracy": _r(s.district_accuracy, 3), "district_accuracy_after": _r(s.district_accuracy_after, 3),
            "seconds_per_frame": {k: round(v, 3) for k, v in s.seconds_per_frame.items()},
            "track_seconds": round(track_s, 1)}


def _r(v, nd: int = 1):
    return None if v is None else round(float(v), nd)


def pooled(frames_by_flight: list[list]) -> dict:
    from localize.track import is_wrong

    err, held, secs = [], [], {}
    for frames in frames_by_flight:
        start = next((f.frame for f in frames if f.state == "tracking"), None)
        for f in frames:
            if start is not None and f.frame >= start and f.error_m is not None:
                err.append(f.error_m)
                held.append(f.error_m <= f.radius95_m)
            secs.setdefault(f.mode, []).append(f.seconds)
    e = np.array(err)
    wrong = sum(is_wrong(f) for fr in frames_by_flight for f in fr)
    return {"flights": len(frames_by_flight), "positions": len(e),
            "median_m": _r(np.median(e)) if len(e) else None, "p95_m": _r(np.percentile(e, 95)) if len(e) else None,
            "max_m": _r(e.max()) if len(e) else None, "wrong_over_50m": wrong,
            "coverage95": _r(np.mean(held), 3) if held else None,
            "seconds_per_frame": {k: round(float(np.mean(v)), 3) for k, v in secs.items()},
            "seconds_p95": {k: round(float(np.percentile(v, 95)), 3) for k, v in secs.items()}}


def picture(frames_by_flight: list[list], names: list[str], path: Path, title: str) -> None:
    from geotiles.imaging import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    for frames, name in zip(frames_by_flight, names):
        t = np.array([f.frame for f in frames])
        e = np.array([np.nan if f.error_m is None else f.error_m for f in frames])
        (line,) = ax.plot(t, e, "-", lw=1.2, label=name)
        start = next((f.frame for f in frames if f.state == "tracking"), None)
        if start is not None:
            ax.axvline(start, color=line.get_color(), lw=0.6, ls=":")
    ax.axhline(50, color="red", lw=0.8, ls="--", label="50 m")
    ax.set_yscale("symlog", linthresh=10)
    ax.set_xlabel("frame (1 Hz)")
    ax.set_ylabel("error of the track's position (m, geodesic)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=3)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", choices=["synthetic", "naip", "joplin"], default="synthetic")
    ap.add_argument("--path", choices=["random", "diagonal"], default="random")
    ap.add_argument("--seeds", type=seeds_arg, default=[0], help="Flight seeds: 0-4 or 0,2 (random paths).")
    ap.add_argument("--size", type=int, default=1536, help="District edge, px at zoom 17 (synthetic).")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--altitude", type=float, default=None, help="m [default: 333; joplin 120].")
    ap.add_argument("--fov", type=float, default=None, help="degrees [default: 94; joplin 84].")
    ap.add_argument("--fitted-stores", action="store_true",
                    help="Synthetic: stores whose windows fit the frames at any heading (dus catalog init --window-m) "
                    "[default: the index stage's; joplin always has them].")
    ap.add_argument("--min-confidence", type=float, default=None,
                    help="dus track --min-confidence [default: TrackOptions'].")
    ap.add_argument("--runtime", default="torch", choices=["torch", "onnxruntime", "openvino"])
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--compare", default=None, metavar="RUNTIME:PRECISION",
                    help="Also track every flight with the backbone run this way, side by side.")
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data")
    ap.add_argument("--workdir", type=Path, default=None, help="Keep catalogs and flights here between runs.")
    args = ap.parse_args()

    from catalog.build import INDEX_PARAMS
    from catalog.flights import (
        FlightLocators,
        classifier_path,
        query_maps,
        reference_maps,
        store_windows,
    )
    from catalog.store import DistrictCatalog
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.flight import Camera, FlightPlan, fly, random_path, read_flight
    from localize.loop import track_flight
    from localize.track import TrackOptions, summarize
    from localize.trackreport import write_track

    altitude = args.altitude or (120.0 if args.data == "joplin" else 333.0)
    fov = args.fov or (84.0 if args.data == "joplin" else 94.0)
    camera = Camera(altitude_m=altitude, fov_deg=fov)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="dus-flight-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    foot = 2 * altitude * math.tan(math.radians(fov) / 2)
    fitted = round(foot / math.sqrt(2) * 0.95)  # a store window inside the frame at any heading
    if args.data == "synthetic":
        root, line = synthetic_catalog(work, args.size, fitted if args.fitted_stores else None)
    elif args.data == "naip":
        d = args.shared / "naip"
        root = local_catalog(work, "naip", d / "m_4709963_se_14_1_20100629.tif", d / "m_4709963_se_14_1_20200831.tif",
                             None)
        line = diagonal(root)
    else:
        d = args.shared / "joplin"
        root = local_catalog(work, "joplin", d / "joplin_pre_tile_337-9136.tif", d / "joplin_post_tile_31500-5137.tif",
                             fitted)
        line = diagonal(root)
    build_s = time.perf_counter() - t0
    cat = DistrictCatalog.open(root)
    runs = {f"{args.runtime}:{args.precision}": (args.runtime, args.precision)}
    if args.compare:
        runs[args.compare] = tuple(args.compare.split(":"))
    backbones = {k: load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"], runtime=rt, precision=pr)
                 for k, (rt, pr) in runs.items()}
    model = classifier_path(cat)
    clf = DistrictClassifier.load(model) if model else None
    options = TrackOptions() if args.min_confidence is None else TrackOptions(min_confidence=args.min_confidence)
    rows, all_frames, names = [], [], []
    area, windows = cat.flight_area(), store_windows(cat)
    seeds = args.seeds if args.path == "random" else [None]
    for seed in seeds:
        flight_dir = work / f"flight-{args.data}-{args.path}-{seed}-{args.frames}-{altitude:.0f}"
        maps = query_maps(cat)
        try:
            path = random_path(maps, np.random.default_rng([seed, 0]), area=area) if seed is not None else line
            plan = FlightPlan(path=tuple(map(tuple, path)), frames=args.frames, camera=camera, seed=seed or 0)
            fs = fly(plan, maps, flight_dir, overwrite=True, area=area)
        finally:
            for m in maps.values():
                m.close()
        flight = read_flight(flight_dir)
        for k, backbone in backbones.items():
            with FlightLocators(windows, backbone, clf, refine=True, fine=True) as locators:  # as dus track --refine
                t0 = time.perf_counter()
                frames = track_flight(flight, locators, options)
                track_s = time.perf_counter() - t0
            s = summarize(frames)
            rows.append({**row(seed, fs, s, track_s), "backbone_run": k})
            print(json.dumps(rows[-1]), flush=True)
            if k != next(iter(backbones)):
                continue  # the picture and the written track are the first run's
            write_track(frames, s, work / f"track-{flight_dir.name}.geojson", reference_maps(cat))
            all_frames.append(frames)
            names.append(f"seed {seed}" if seed is not None else "diagonal")
    pic = work / f"flights-{args.data}-{args.path}.png"
    title = f"{args.data}, {args.path} paths, {args.frames} frames at {altitude:.0f} m / {fov:.0f} deg, 1 Hz"
    picture(all_frames, names, pic, title)
    print(json.dumps({
        "data": args.data, "path": args.path, "frames": args.frames, "altitude_m": altitude, "fov_deg": fov,
        "min_confidence": options.min_confidence,
        "faults": "default", "flights": rows, "pooled": pooled(all_frames), "picture": str(pic),
        "build_seconds": round(build_s, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "cpu_threads": __import__("torch").get_num_threads(),
    }, indent=2, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else str(v)))


if __name__ == "__main__":
    main()
