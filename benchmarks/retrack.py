"""Benchmark: flight folders tracked again, with tracker options changed, side by side.

Tracks each flight folder (as ``benchmarks/flight.py --workdir DIR`` or ``dus fly`` writes them)
against a built catalog, once per variant, in one process: the default ``TrackOptions`` and each
``--variant`` (``KEY=VALUE[,KEY=VALUE]``, fields of :class:`localize.track.TrackOptions`; ``none``
for None), as ``dus track --refine`` tracks it. Prints one JSON row per flight and variant (the
figures ``benchmarks/flight.py`` gives a flight: the frame of convergence, median / p95 / max
error after it, positions and fixes more than 50 m off, the 95 % radius's coverage, the district
share, seconds per frame by mode) and the same pooled over the flights per variant. The errors
are deterministic; the seconds compare only within one run.

Run: .venv/bin/python benchmarks/retrack.py CATALOG FLIGHT... [--variant search_fine_scale=none]
     [--no-default] [--runtime openvino --precision bf16] [--frames-dir DIR] [--drop 0.4 --drop-seeds 0,1]

``--drop FRACTION`` tracks each flight with that share of its frames left out at random (never
the first; one draw per ``--drop-seeds`` seed, the flight's row named ``FLIGHT-dropSEED``; the
frames kept hold their times and are numbered afresh), as the loop skips frames it cannot keep
up with: the gaps between frames it tracks grow, and with them how far the filters move on their
velocity alone.

``--frames-dir`` also writes each flight's frames per variant, one CSV row a frame
(``FLIGHT--VARIANT.csv``, as ``dus track`` writes its ``track.csv``), to compare them frame by frame.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flight import pooled, read_flights, seeds_arg, track_row  # noqa: E402


def variant_arg(text: str) -> dict:
    """``KEY=VALUE[,KEY=VALUE]`` -> {key: value}, values read as JSON (``none`` is None)."""
    out = {}
    for part in text.split(","):
        key, _, value = part.partition("=")
        out[key.strip()] = None if value.strip().lower() == "none" else json.loads(value)
    return out


def dropped(flight, share: float, seed: int):
    """The flight with ``share`` of its frames after the first left out at random (``seed``)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    keep = [k for k in range(len(flight.readings)) if k == 0 or rng.random() >= share]
    truth = None if flight.truth is None else [flight.truth[k] for k in keep]
    return replace(flight, readings=[flight.readings[k] for k in keep], truth=truth)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("catalog", type=Path)
    ap.add_argument("flights", type=Path, nargs="+")
    ap.add_argument("--variant", type=variant_arg, action="append", default=[],
                    help="TrackOptions overrides tracked beside the defaults, e.g. search_fine_scale=none.")
    ap.add_argument("--runtime", default="torch", choices=["torch", "onnxruntime", "openvino"])
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--no-default", action="store_true",
                    help="Track only the variants, not the default options beside them.")
    ap.add_argument("--frames-dir", type=Path, help="Write each flight's frames per variant as CSV here.")
    ap.add_argument("--drop", type=float, default=0.0, help="Share of frames left out at random (0-1).")
    ap.add_argument("--drop-seeds", type=seeds_arg, default=[0],
                    help="Seeds of the frames left out, e.g. 0,1 or 0-2 (with --drop).")
    args = ap.parse_args()
    if not 0.0 <= args.drop < 1.0:
        ap.error(f"--drop must lie in [0, 1), got {args.drop}")

    from catalog.build import INDEX_PARAMS
    from catalog.flights import FlightLocators, classifier_path, store_windows
    from catalog.store import DistrictCatalog
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.errors import QueryError
    from localize.loop import track_flight
    from localize.track import TrackOptions, summarize
    from localize.trackreport import track_csv

    # the flights and the variants checked before the network loads (a bad one: one line, exit 2)
    flights = dict(zip(args.flights, read_flights(ap, args.flights)))
    for over in args.variant:
        try:
            TrackOptions(**over)
        except (TypeError, QueryError) as exc:
            ap.error(f"--variant {over}: {exc}")
    cat = DistrictCatalog.open(args.catalog)
    backbone = load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"], runtime=args.runtime,
                             precision=args.precision)
    model = classifier_path(cat)
    clf = DistrictClassifier.load(model) if model else None
    variants = {",".join(f"{k}={v}" for k, v in over.items()) or "default": over for over in
                ([] if args.no_default else [{}]) + args.variant}
    tracked: dict[str, list] = {name: [] for name in variants}
    runs = [(folder, None) for folder in args.flights] if not args.drop else [
        (folder, seed) for folder in args.flights for seed in args.drop_seeds]
    for folder, seed in runs:
        flight, label = flights[folder], folder.name
        if seed is not None:
            flight, label = dropped(flight, args.drop, seed), f"{folder.name}-drop{seed}"
        for name, over in variants.items():
            with FlightLocators(store_windows(cat), backbone, clf, refine=True, fine=True) as locators:
                t0 = time.perf_counter()
                frames = track_flight(flight, locators, TrackOptions(**over))
                took = time.perf_counter() - t0
            tracked[name].append(frames)
            if args.frames_dir:  # as dus track writes its track.csv (localize.trackreport.read_track_csv reads it)
                args.frames_dir.mkdir(parents=True, exist_ok=True)
                (args.frames_dir / f"{label}--{name}.csv").write_text(track_csv(frames))
            print(json.dumps({"flight": label, "variant": name, **track_row(summarize(frames), took)}),
                  flush=True)
    print(json.dumps({"runtime": args.runtime, "precision": args.precision,
                      "pooled": {name: pooled(frames) for name, frames in tracked.items()}}, indent=2))


if __name__ == "__main__":
    main()
