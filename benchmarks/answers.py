"""Benchmark: a flight's frames searched at their true pose, a bound for any tracker.

Searches each frame of flight folders (as ``benchmarks/flight.py --workdir DIR`` or ``dus fly``
writes them, with ``poses.geojson``) near its true position (``--radius-m``), in its true
district, as the tracker's near search does (``Locator.near``, the catalog's stores and the
fine stage): at the true heading and altitude (``--at truth``), or at the compass's and the
altimeter's readings (``--at readings``); a gimbal's frame is warped to its nadir view first (at
the true pitch and roll, or the readings'). A tracker whose prediction, heading and scale were
perfect would get these answers; its filter can average their scatter, not their shared offset.

Prints one JSON row per flight: frames searched and answered, the answers' median / p90 error
(geodesic metres), their mean offset east / north (m, over those within 25 m) and the median
error about it. Frames off every map (no true district, or outside) are left out.

Run: .venv/bin/python benchmarks/answers.py CATALOG FLIGHT... [--from 91] [--every 2] [--at readings]
     [--runtime openvino --precision bf16]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flight import read_flights  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("catalog", type=Path)
    ap.add_argument("flights", type=Path, nargs="+")
    ap.add_argument("--from", dest="first", type=int, default=0, help="First frame searched (e.g. the convergence).")
    ap.add_argument("--every", type=int, default=1, help="Search every N-th frame.")
    ap.add_argument("--at", choices=["truth", "readings"], default="truth",
                    help="Heading and altitude searched at: the true ones or the readings.")
    ap.add_argument("--radius-m", type=float, default=60.0, help="Search radius about the true position (m).")
    ap.add_argument("--runtime", default="torch", choices=["torch", "onnxruntime", "openvino"])
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    args = ap.parse_args()
    if args.every < 1 or args.first < 0 or args.radius_m <= 0:
        ap.error("--every must be at least 1, --from at least 0 and --radius-m positive")

    from catalog.build import INDEX_PARAMS
    from catalog.flights import FlightLocators, store_windows
    from catalog.store import DistrictCatalog
    from geotiles.geodesy import GEOD
    from localize.backbones import load_backbone
    from localize.errors import QueryError
    from localize.perspective import nadir_view
    from localize.queries import gsd_from_camera, read_image

    flights = read_flights(ap, args.flights, "no true pose to search at")  # before the network loads
    cat = DistrictCatalog.open(args.catalog)
    backbone = load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"], runtime=args.runtime,
                             precision=args.precision)
    truth = args.at == "truth"
    for folder, flight in zip(args.flights, flights):
        searched, offsets, errors = 0, [], []
        with FlightLocators(store_windows(cat), backbone, None, refine=True, fine=True) as locators:
            for k in range(args.first, len(flight.readings), args.every):
                pose, reading = flight.truth[k], flight.readings[k]
                if pose.district is None or pose.outside:
                    continue
                altitude = pose.altitude_m if truth else reading.altitude_m
                heading = pose.heading_deg if truth else reading.heading_deg
                tilt = (pose.pitch_deg, pose.roll_deg) if truth else (reading.pitch_deg, reading.roll_deg)
                searched += 1
                try:  # a gimbal's frame warped to its nadir view first, as the tracker does
                    image = nadir_view(read_image(flight.image_path(k)), reading.fov_deg, *tilt)
                    gsd = gsd_from_camera(altitude, reading.fov_deg, image.shape[1])
                    c = locators(gsd * image.shape[1]).near(image, gsd, heading, pose.district, pose.lon,
                                                            pose.lat, args.radius_m)
                except QueryError:  # no store fits it, it cannot hold its window, or it is too far off nadir
                    continue
                if c is None:
                    continue
                az, _, d = GEOD.inv(pose.lon, pose.lat, c.lon, c.lat)
                errors.append(d)
                if d < 25:
                    offsets.append((d * math.sin(math.radians(az)), d * math.cos(math.radians(az))))
        e, o = np.array(errors), np.array(offsets).reshape(-1, 2)
        mean = o.mean(0) if len(o) else np.full(2, np.nan)
        print(json.dumps({
            "flight": folder.name, "at": args.at, "from": args.first, "every": args.every,
            "searched": searched, "answered": len(e),
            "median_m": round(float(np.median(e)), 2) if len(e) else None,
            "p90_m": round(float(np.percentile(e, 90)), 2) if len(e) else None,
            "mean_offset_en_m": [round(float(v), 2) for v in mean] if len(o) else None,
            "median_about_mean_m": round(float(np.median(np.hypot(*(o - mean).T))), 2) if len(o) else None,
        }), flush=True)


if __name__ == "__main__":
    main()
