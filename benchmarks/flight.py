"""Benchmark: a whole flight, tracked, beside the same frames localized one by one.

Synthetic (default): a catalog of the adjoining city's first row (Sheikh Zayed, Nasr City,
Heliopolis, ``--size`` px each, edge to edge) built to the index stage; a straight flight
west to east across all three at the paper's camera (333 m, 94 degrees), ``--frames``
frames, default faults, seed ``--seed``. Real (``--naip DIR``): a catalog district made
from the NAIP 2010 map (reference) and the 2020 map (query), and a flight along the
2020 map's diagonal.

Prints one JSON object: the tracked figures (district accuracy per frame, errors after
convergence: median, p90, max; seconds per frame by mode: ``near`` is a converged frame)
and the single-frame figures (a full search of every ``--single-every``-th frame).

Run: .venv/bin/python benchmarks/flight.py [--size 1536] [--frames 200] [--naip ../shared/data/naip]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import tempfile
import time
from pathlib import Path


def synthetic_catalog(work: Path, size: int) -> tuple[Path, list[list[float]]]:
    from catalog.build import build
    from catalog.store import DistrictCatalog

    root = work / f"adjoining-{size}"
    slugs = ["sheikh-zayed", "nasr-city", "heliopolis"]
    if not (root / "catalog.json").exists():
        DistrictCatalog.init(root, "adjoining7", size_px=size)
    build(root, stages=["fetch", "index"], districts=slugs)
    cat = DistrictCatalog.open(root)
    w, e = cat.district(slugs[0]).bbox, cat.district(slugs[-1]).bbox
    lat = 0.5 * (w[1] + w[3])
    span = e[2] - w[0]
    return root, [[w[0] + 0.08 * span, lat + 0.1 * (w[3] - w[1])], [e[2] - 0.08 * span, lat - 0.1 * (w[3] - w[1])]]


def naip_catalog(work: Path, naip: Path) -> tuple[Path, list[list[float]]]:
    from catalog.build import build
    from catalog.store import DistrictCatalog
    from geotiles.maps import DistrictMap

    root = work / "naip"
    ref, qry = naip / "m_4709963_se_14_1_20100629.tif", naip / "m_4709963_se_14_1_20200831.tif"
    if not (root / "catalog.json").exists():
        cat = DistrictCatalog.init(root)
        cat.add_maps("naip", "NAIP 47099-63 SE", {"reference": ref, "query": qry})
    build(root, stages=["index"])
    with DistrictMap(qry) as m:  # the query map's diagonal, 15 % in from its corners
        a = m.lonlat(0.15 * m.width, 0.15 * m.height)
        b = m.lonlat(0.85 * m.width, 0.85 * m.height)
    return root, [[float(a[0]), float(a[1])], [float(b[0]), float(b[1])]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1536, help="District edge, px at zoom 17 (synthetic).")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--single-every", type=int, default=10, help="Localize every k-th frame on its own too.")
    ap.add_argument("--naip", type=Path, default=None, help="The NAIP folder (../shared/data/naip).")
    ap.add_argument("--workdir", type=Path, default=None, help="Keep catalogs here between runs.")
    args = ap.parse_args()

    from catalog.build import INDEX_PARAMS
    from catalog.flights import query_maps, reference_maps, store_paths
    from catalog.store import DistrictCatalog
    from localize.backbones import load_backbone
    from localize.featurestore import FeatureStore
    from localize.flight import FlightPlan, fly, read_flight
    from localize.locate import Locator
    from localize.track import TrackOptions, summarize, track_flight
    from localize.trackreport import write_track

    work = args.workdir or Path(tempfile.mkdtemp(prefix="dus-flight-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    root, path = naip_catalog(work, args.naip) if args.naip else synthetic_catalog(work, args.size)
    build_s = time.perf_counter() - t0
    cat = DistrictCatalog.open(root)
    flight_dir = work / f"flight-{'naip' if args.naip else args.size}-{args.seed}"
    maps = query_maps(cat)
    try:
        plan = FlightPlan(path=tuple(map(tuple, path)), frames=args.frames, seed=args.seed)
        t0 = time.perf_counter()
        fs = fly(plan, maps, flight_dir, overwrite=True)
        fly_s = time.perf_counter() - t0
    finally:
        for m in maps.values():
            m.close()
    stores = [FeatureStore(p) for p in store_paths(cat).values()]
    opts = TrackOptions(single_frame=True, single_every=args.single_every)
    with Locator(stores, load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"]), refine=True) as loc:
        t0 = time.perf_counter()
        frames = track_flight(read_flight(flight_dir), loc, opts)
        track_s = time.perf_counter() - t0
    s = summarize(frames)
    out = work / f"track-{flight_dir.name}.geojson"
    write_track(frames, s, out, reference_maps(cat))
    print(json.dumps({
        "data": "naip 2010 reference, 2020 query" if args.naip else f"adjoining7, 3 districts of {args.size} px",
        "flight": {"frames": fs.frames, "length_m": round(fs.length_m), "speed_mps": round(plan.speed, 2),
                   "districts": fs.districts, "altitude_m": plan.camera.altitude_m, "fov_deg": plan.camera.fov_deg,
                   "seed": args.seed, "faults": "default"},
        "tracked": s.to_dict(), "track_seconds": round(track_s, 1), "fly_seconds": round(fly_s, 1),
        "build_seconds": round(build_s, 1), "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "files": str(out), "cpu_threads": __import__("torch").get_num_threads(),
    }, indent=2, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else str(v)))


if __name__ == "__main__":
    main()
