"""Benchmark: a lost frame's search, the tracker's way beside a single query's, in one process.

For frames of a flight folder (``benchmarks/flight.py --workdir DIR`` writes them), the search
the tracker runs when it has no track (:meth:`localize.track.Tracker.search`: the compass heading
within +-10 degrees, the frame's own district and, like a lost frame's turn, one more) with the
fine stage at the store's scale (``TrackOptions.search_fine_scale=1``, the default) and at the
locator's own (None: twice the store's for several poses), interleaved frame by frame. Prints one
JSON object: per frame the seconds and the best answer's error (geodesic m) each way, and the
medians; the first frame is searched once before, untimed (loading).

Run: .venv/bin/python benchmarks/lost_search.py CATALOG FLIGHT --frames 0,10,20,30
     [--runtime openvino --precision bf16]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("catalog", type=Path)
    ap.add_argument("flight", type=Path)
    ap.add_argument("--frames", default="0,10,20,30", help="Frame numbers, comma separated.")
    ap.add_argument("--runtime", default="torch", choices=["torch", "onnxruntime", "openvino"])
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    args = ap.parse_args()

    from pyproj import Geod

    from catalog.build import INDEX_PARAMS
    from catalog.flights import FlightLocators, store_windows
    from catalog.store import DistrictCatalog
    from localize.backbones import load_backbone
    from localize.flight import read_flight
    from localize.queries import gsd_from_camera, read_image
    from localize.track import Tracker, TrackOptions

    geod = Geod(ellps="WGS84")
    flight = read_flight(args.flight)
    backbone = load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"], runtime=args.runtime,
                             precision=args.precision)
    ways = {"store_scale": 1.0, "locator": None}
    rows, warm = [], True
    with FlightLocators(store_windows(DistrictCatalog.open(args.catalog)), backbone, None, refine=True,
                        fine=True) as locators:
        for k in (int(v) for v in args.frames.split(",")):
            r, truth = flight.readings[k], flight.truth[k]
            image = read_image(flight.image_path(k))
            gsd = gsd_from_camera(r.altitude_m, r.fov_deg, image.shape[1])
            loc = locators(gsd * image.shape[1])
            own = [truth.district] if truth.district in loc.stores else list(loc.stores)[:1]
            districts = own + [d for d in loc.stores if d not in own][:1]
            row = {"frame": k, "districts": len(districts)}
            for name, scale in ways.items():
                tracker = Tracker(loc, TrackOptions(search_fine_scale=scale))
                if warm:
                    tracker.search(image, gsd, r.heading_deg, own)
                t0 = time.perf_counter()
                found = tracker.search(image, gsd, r.heading_deg, districts)
                row[f"{name}_s"] = round(time.perf_counter() - t0, 3)
                row[f"{name}_error_m"] = (round(float(geod.inv(truth.lon, truth.lat, found[0].lon, found[0].lat)[2]), 1)
                                          if found else None)
            warm = False
            rows.append(row)
            print(json.dumps(row), flush=True)
    med = {f"{n}_s": round(float(np.median([r[f"{n}_s"] for r in rows])), 2) for n in ways}
    print(json.dumps({"catalog": str(args.catalog), "flight": str(args.flight), "runtime": args.runtime,
                      "precision": args.precision, "frames": rows, "median": med,
                      "ratio": round(med["store_scale_s"] / med["locator_s"], 2)}, indent=2))


if __name__ == "__main__":
    main()
