"""Benchmark: the fixes' quadrant fits of heading and scale against the truth.

Tracks each flight folder (as ``benchmarks/flight.py --workdir DIR`` or ``dus fly`` writes them,
with ``poses.geojson``) as ``dus track --refine`` does, and for every near answer that became a fix
within ``--within-m`` of the truth compares its quadrant fit (``DistrictSearch.turn``) with the
true heading and GSD, beside the heading and GSD the search ran at:

* heading: the fit's error and the searched heading's (mean / sd, degrees), the fit's own standard
  error (``Candidate.heading_sigma_deg``, median), the errors over it (sd, about their mean) and
  the lag-1 correlation of consecutive fits' errors;
* scale: the same as fractions of the true GSD (a fit's scale error has the heading's standard
  error in radians), and the share of fits sure enough on their own for the searches (2.5 times
  their standard error under 2%) with their errors' sd.

Prints one JSON row per flight and one pooled over them all. ``--fixed-share`` tracks with
``TrackOptions(weigh_fits=False)`` (the compass bias moved by 0.3 of each fix's difference, as
before the fits were weighed), whose searched headings the fits were first compared with.

Run: .venv/bin/python benchmarks/fits.py CATALOG FLIGHT... [--within-m 25] [--fixed-share]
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

#: A fit counts for the searches' scale when this many times its standard error is under 2%.
SURE_INFLATION, SURE_SCALE = 2.5, 0.02


def _stats(rows: list[dict]) -> dict:
    """The fits' figures over ``rows`` (each: fit and searched errors, standard errors)."""
    def col(key):
        return np.array([r[key] for r in rows], np.float64)

    def lag1(x):
        return round(float(np.corrcoef(x[:-1], x[1:])[0, 1]), 2) if len(x) > 3 and x.std() > 0 else None

    out: dict = {"fixes": len(rows)}
    if not rows:
        return out
    for name, fit, searched, sigma, unit in (("heading", "heading_fit", "heading_searched", "heading_sigma", 1.0),
                                             ("scale", "scale_fit", "scale_searched", "scale_sigma", 100.0)):
        f, s, e = col(fit), col(searched), col(sigma)
        out[name] = {
            "fit_mean": round(float(f.mean()) * unit, 3), "fit_sd": round(float(f.std()) * unit, 3),
            "searched_mean": round(float(s.mean()) * unit, 3), "searched_sd": round(float(s.std()) * unit, 3),
            "sigma_median": round(float(np.median(e)) * unit, 3),
            "errors_over_sigma_sd": round(float(np.std((f - f.mean()) / e)), 2), "lag1": lag1(f),
        }
    out["scale"]["unit"] = "%"
    out["heading"]["unit"] = "degrees"
    sure = col("scale_sigma") * SURE_INFLATION <= SURE_SCALE
    out["scale"]["sure_share"] = round(float(sure.mean()), 3)
    out["scale"]["sure_fit_sd"] = round(float(col("scale_fit")[sure].std()) * 100, 3) if sure.any() else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("catalog", type=Path)
    ap.add_argument("flights", type=Path, nargs="+")
    ap.add_argument("--within-m", type=float, default=25.0, help="Fixes this close to the truth count (m).")
    ap.add_argument("--fixed-share", action="store_true",
                    help="Track with TrackOptions(weigh_fits=False), the compass bias by a fixed share.")
    ap.add_argument("--runtime", default="torch", choices=["torch", "onnxruntime", "openvino"])
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    args = ap.parse_args()
    if not args.within_m > 0:
        ap.error("--within-m must be positive")

    from catalog.build import INDEX_PARAMS
    from catalog.flights import FlightLocators, classifier_path, store_windows
    from catalog.store import DistrictCatalog
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.loop import track_flight
    from localize.queries import gsd_from_camera
    from localize.track import TrackOptions

    flights = read_flights(ap, args.flights, "no truth to compare the fits with")  # before the network loads
    cat = DistrictCatalog.open(args.catalog)
    backbone = load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"], runtime=args.runtime,
                             precision=args.precision)
    model = classifier_path(cat)
    clf = DistrictClassifier.load(model) if model else None
    pooled: list[dict] = []
    for folder, flight in zip(args.flights, flights):
        searched: dict[tuple[float, float], tuple] = {}  # a near answer's place -> (width, gsd, heading, answer)

        with FlightLocators(store_windows(cat), backbone, clf, refine=True, fine=True) as locators:
            wrapped: set[int] = set()

            def choose(footprint_m: float):
                loc = locators(footprint_m)
                if id(loc) not in wrapped:  # record each near search of this locator
                    wrapped.add(id(loc))
                    near = loc.near

                    def recorded(image, gsd_m, heading_deg, *rest, _near=near):
                        c = _near(image, gsd_m, heading_deg, *rest)
                        if c is not None:
                            searched[(c.lon, c.lat)] = (image.shape[1], gsd_m, heading_deg, c)
                        return c

                    loc.near = recorded
                return loc

            frames = track_flight(flight, choose, TrackOptions(weigh_fits=not args.fixed_share))
        rows = []
        for k, ft in enumerate(frames):
            hit = searched.get((ft.answer_lon, ft.answer_lat)) if ft.mode == "near" and ft.fix else None
            if hit is None or hit[3].heading_sigma_deg is None or (ft.answer_error_m or math.inf) > args.within_m:
                continue
            width, gsd, heading, c = hit
            pose, reading = flight.truth[k], flight.readings[k]
            true_gsd = gsd_from_camera(pose.altitude_m, reading.fov_deg, width)
            rows.append({
                "heading_fit": (c.heading_deg - pose.heading_deg + 180) % 360 - 180,
                "heading_searched": (heading - pose.heading_deg + 180) % 360 - 180,
                "heading_sigma": c.heading_sigma_deg,
                "scale_fit": gsd * c.scale / true_gsd - 1, "scale_searched": gsd / true_gsd - 1,
                "scale_sigma": math.radians(c.heading_sigma_deg),
            })
        pooled += rows
        print(json.dumps({"flight": folder.name, **_stats(rows)}), flush=True)
    print(json.dumps({"pooled": _stats(pooled), "runtime": args.runtime, "precision": args.precision}), flush=True)


if __name__ == "__main__":
    main()
