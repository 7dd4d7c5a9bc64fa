"""Benchmark: the compass steadied by the imagery's rotation between frames, against the truth.

Reads each flight folder (as ``dus fly`` or ``benchmarks/flight.py --workdir DIR`` writes them,
with its ``poses.geojson``) frame by frame through the tracker's motion
(:class:`localize.motion.MotionEstimator`) and :class:`localize.motion.SteadyCompass`, as
:class:`localize.track.Tracker` reads them (the motion's calibration left out: no fixes here),
and prints one JSON row per flight:

- ``rotation_error_deg``: each measured rotation against the true change of the heading's error
  between the two views (median / p90 / max of its size);
- ``raw_error_deg`` and ``steady_error_deg``: the compass's error and the steadied reading's,
  each about its own mean (standard deviation, range), and the largest change of each between
  consecutive frames;
- ``steady_vs_mean_deg``: the steadied error against the mean error of the readings before it
  (what it should be: its largest miss);
- ``ms``: a frame's motion with the alignment and, side by side in the same process, without it
  (medians).

Run: .venv/bin/python benchmarks/compass.py FLIGHT... [--memory-s 600]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def _spread(e: list[float]) -> dict:
    a = np.asarray(e, np.float64)
    return {"std": round(float(a.std()), 3), "range": round(float(a.max() - a.min()), 3),
            "largest_step": round(float(np.abs(np.diff(a)).max()), 3) if len(a) > 1 else None}


def measure(flight, memory_s: float) -> dict:
    """The figures of one flight (:class:`localize.flight.Flight` with its truth; see the module's
    docstring)."""
    import cv2

    from localize.motion import MotionEstimator, SteadyCompass
    from localize.queries import gsd_from_camera

    est, plain, compass = MotionEstimator(), MotionEstimator(align=False), SteadyCompass(memory_s)
    raw, steady, means, rot_err, ms_align, ms_plain = [], [], [], [], [], []
    last_time, last_view_error = None, None
    for k, (r, pose) in enumerate(zip(flight.readings, flight.truth)):
        image = cv2.cvtColor(cv2.imread(str(flight.image_path(k))), cv2.COLOR_BGR2RGB)
        gsd = gsd_from_camera(r.altitude_m, r.fov_deg, image.shape[1])
        dt = 0.0 if last_time is None else r.time_s - last_time
        last_time = r.time_s
        before = compass.offset_deg
        heading = compass.read(r.heading_deg, dt)
        if last_view_error is not None:  # the estimator turns the last view by the fading first
            last_view_error += compass.offset_deg - before
        view_error = _wrap(heading - pose.heading_deg)  # this frame's view before its rotation is known
        t0 = time.perf_counter()
        m = est.step(image, heading, gsd, 5.0, 0.04, turn_deg=-compass.offset_deg)
        t1 = time.perf_counter()
        plain.step(image, r.heading_deg, gsd, 5.0, 0.04)
        t2 = time.perf_counter()
        if k:
            ms_align.append(1000 * (t1 - t0))
            ms_plain.append(1000 * (t2 - t1))
        if m is not None and m.rotation_deg is not None:
            rot_err.append(abs(_wrap(m.rotation_deg - (view_error - last_view_error))))
            compass.rotated(m.rotation_deg)
            heading = (heading - m.rotation_deg) % 360.0
        err = _wrap(heading - pose.heading_deg)
        means.append(float(np.mean(raw)) if raw else _wrap(r.heading_deg - pose.heading_deg))
        raw.append(_wrap(r.heading_deg - pose.heading_deg))
        steady.append(err)
        # the view kept for the next frame is at the steadied heading (the rotation taken off)
        last_view_error = err if m is not None else view_error
    e = np.asarray(rot_err, np.float64)
    return {"flight": flight.root.name, "frames": len(raw), "rotations": len(e),
            "rotation_error_deg": {"median": round(float(np.median(e)), 4), "p90": round(float(np.percentile(e, 90)), 4),
                                   "max": round(float(e.max()), 4)} if len(e) else None,
            "raw_error_deg": _spread(raw), "steady_error_deg": _spread(steady),
            "steady_vs_mean_deg": round(float(np.max(np.abs(np.subtract(steady, means)))), 3),
            "ms": {"aligned": round(float(np.median(ms_align)), 2), "plain": round(float(np.median(ms_plain)), 2)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("flights", type=Path, nargs="+")
    ap.add_argument("--memory-s", type=float, default=600.0, help="SteadyCompass's memory (s).")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from flight import read_flights

    flights = read_flights(ap, args.flights, "the truth is needed")
    if not args.memory_s > 0:
        ap.error(f"--memory-s must be positive, got {args.memory_s}")
    for flight in flights:
        print(json.dumps(measure(flight, args.memory_s)), flush=True)


if __name__ == "__main__":
    main()
