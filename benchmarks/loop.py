"""Benchmark: the drone's loop, end to end, as a drone would run it.

For each seed a random flight (``dus fly --random``, default faults, ``--pitch-jitter-deg`` of
gimbal pitch jitter) is rendered at each of ``--rates`` frames per second along the same path
and speed, written as an H.264 video with its DJI-style SRT (``dus fly --video``), and tracked
by ``dus track VIDEO --mavlink udpout:127.0.0.1:PORT --refine`` (a subprocess, as a user runs
it) while this process plays the autopilot's receiving end (pymavlink on 127.0.0.1). With
``--realtime`` the video is played at its own pace and frames the track cannot keep up with are
skipped; otherwise it is replayed frame by frame at the flight's own clock.

Per flight and rate: frames dropped, messages received and their rate (per second of wall time
in real time, of flight time in replay), fix latency p50/p95 (capture to message; in replay,
the frame's tracking time), the first fix message's time, and the error of every fix message
the receiver got against the truth at its moment (median / p95 / max after the first fix,
count more than 50 m off), with the fix type of every message before it; beside it the same
flight tracked from its PNG folder (``dus track FOLDER``: the track's median) when
``--compare-png`` is given.

Data: ``naip`` (``--shared``/naip, 2010 reference, 2020 frames) or ``synthetic`` (the adjoining
city, ``--size`` px districts, stores fitted to the frames).

Run: .venv/bin/python benchmarks/loop.py --data naip --seeds 0-2 --pitch-jitter-deg 15 [--realtime --rates 1,2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flight import local_catalog, seeds_arg, synthetic_catalog  # noqa: E402

DUS = [sys.executable, "-m", "catalog"]


class Receiver:
    """The autopilot's end of the link: records every GPS_INPUT and when it came."""

    def __init__(self) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1,
                                               dialect="common")
        self.port = self.conn.port.getsockname()[1]
        self.got: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(type="GPS_INPUT", blocking=True, timeout=0.1)
            if m is not None:
                self.got.append((time.monotonic(), m))

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.conn.close()


def truth(flight: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    feats = json.loads((flight / "poses.geojson").read_text())["features"]
    pts = [f for f in feats if f["geometry"]["type"] == "Point"]
    lon, lat = (np.array([f["geometry"]["coordinates"][i] for f in pts]) for i in (0, 1))
    return np.array([f["properties"]["time_s"] for f in pts]), lon, lat


def message_row(got, flight: Path, realtime: bool) -> dict:
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    t, lon, lat = truth(flight)
    msgs = [m for _, m in got]
    if not msgs:
        return {"messages": 0}
    t0 = msgs[0].time_usec / 1e6
    first = next((k for k, m in enumerate(msgs) if m.fix_type > 0), None)
    err = []
    for m in msgs[first or 0:] if first is not None else []:
        if m.fix_type <= 0:
            continue
        # the message's moment of flight: its stamp since the first message (both clocks tick alike)
        s = m.time_usec / 1e6 - t0
        if s > t[-1]:
            continue
        err.append(geod.inv(np.interp(s, t, lon), np.interp(s, t, lat), m.lon / 1e7, m.lat / 1e7)[2])
    e = np.array(err)
    when = np.array([w for w, _ in got])
    span = (when[-1] - when[0]) if realtime else (msgs[-1].time_usec - msgs[0].time_usec) / 1e6
    return {"messages": len(msgs), "fix_messages": int(sum(m.fix_type > 0 for m in msgs)),
            "rate_hz": round((len(msgs) - 1) / span, 2) if span > 0 else None,
            "first_fix_s": None if first is None else round(msgs[first].time_usec / 1e6 - t0, 1),
            "fix_type_0_before_first_fix": first is None or all(m.fix_type == 0 for m in msgs[:first]),
            "error_m": {"n": len(e), "median": round(float(np.median(e)), 1) if len(e) else None,
                        "p95": round(float(np.percentile(e, 95)), 1) if len(e) else None,
                        "max": round(float(e.max()), 1) if len(e) else None,
                        "over_50m": int((e > 50).sum())},
            "horiz_accuracy_covers": round(float(np.mean([ee <= m.horiz_accuracy for ee, m in zip(
                err, [m for m in msgs[first or 0:] if m.fix_type > 0])])), 3) if len(e) else None}


def track_figures(summary: dict) -> dict:
    """A `dus track` summary's figures for a row: convergence, wrong positions, coverage, district
    accuracy after convergence, the share of frames with a position and the error's median / p95 / max."""
    e = summary.get("error_m") or {}
    return {**{k: summary.get(k) for k in ("converged_at", "wrong", "coverage95", "district_accuracy_after")},
            **{k: e.get(k) for k in ("tracked_share", "median", "p95", "max")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", choices=["naip", "synthetic"], default="naip")
    ap.add_argument("--seeds", type=seeds_arg, default=[0])
    ap.add_argument("--rates", default="1", help="Frames per second to render and play, e.g. 1,2.")
    ap.add_argument("--seconds", type=float, default=None,
                    help="Frames at 1 Hz [default: 100; synthetic 200]; at R Hz, R times as many along the same path.")
    ap.add_argument("--pitch-jitter-deg", type=float, default=0.0)
    ap.add_argument("--realtime", action="store_true", help="Play the video at its own pace (dus track --realtime).")
    ap.add_argument("--rate-hz", type=float, default=5.0, help="Messages a second (dus track --rate-hz).")
    ap.add_argument("--compare-png", action="store_true", help="Also track each flight from its PNG folder.")
    ap.add_argument("--size", type=int, default=1024, help="Synthetic district edge, px.")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--runtime", default="torch", help="dus track --runtime: torch, onnxruntime, openvino.")
    ap.add_argument("--precision", default="fp32", help="dus track --precision: fp32, bf16.")
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()

    from catalog.flights import query_maps
    from catalog.store import DistrictCatalog
    from localize.flight import Camera, FlightPlan, fly, random_path
    from localize.footage import video_codec, write_video

    work = args.workdir or Path(tempfile.mkdtemp(prefix="dus-loop-"))
    work.mkdir(parents=True, exist_ok=True)
    camera = Camera()
    seconds = args.seconds or (200.0 if args.data == "synthetic" else 100.0)
    if args.data == "naip":
        d = args.shared / "naip"
        root = local_catalog(work, "naip", d / "m_4709963_se_14_1_20100629.tif", d / "m_4709963_se_14_1_20200831.tif",
                             None)
    else:
        foot = 2 * camera.altitude_m * math.tan(math.radians(camera.fov_deg) / 2)
        root, _ = synthetic_catalog(work, args.size, round(foot / math.sqrt(2) * 0.95))
    cat = DistrictCatalog.open(root)
    area = cat.flight_area()
    rows = []
    for seed in args.seeds:
        for rate in [float(r) for r in args.rates.split(",")]:
            name = f"{args.data}-{seed}-{rate:g}hz-{args.pitch_jitter_deg:g}deg"
            flight = work / f"loop-{name}"
            maps = query_maps(cat)
            try:
                path = random_path(maps, np.random.default_rng([seed, 0]), area=area)
                # at 1 Hz and no jitter, the very flight benchmarks/flight.py flies for that seed and frame count
                probe = FlightPlan(path=tuple(map(tuple, path)), frames=int(seconds), camera=camera, seed=seed)
                plan = FlightPlan(path=probe.path, frames=int(seconds * rate), speed_mps=probe.speed, rate_hz=rate,
                                  camera=camera, seed=seed, pitch_jitter_deg=args.pitch_jitter_deg)
                if not (flight / "flight.json").exists():
                    fly(plan, maps, flight, overwrite=True, area=area)
            finally:
                for m in maps.values():
                    m.close()
            video = work / f"loop-{name}.mp4"
            if not video.exists():
                write_video(flight, video)
            rx = Receiver()
            cmd = [*DUS, "track", str(video), "-c", str(root), "--refine", "--mavlink", f"udpout:127.0.0.1:{rx.port}",
                   "--rate-hz", str(args.rate_hz), "--device", args.device, "--runtime", args.runtime,
                   "--precision", args.precision, "-o", str(work / f"track-{name}.geojson"),
                   "--overwrite", "-q", "--log", str(work / f"sent-{name}.csv")]
            if args.realtime:
                cmd.append("--realtime")
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ})
            wall = time.perf_counter() - t0
            time.sleep(0.3)
            rx.close()
            if proc.returncode != 0:
                raise SystemExit(f"dus track failed: {proc.stderr.strip()}")
            summary = json.loads(proc.stdout)
            r = {"seed": seed, "frame_rate_hz": rate, "frames": plan.frames, "realtime": args.realtime,
                 "loop": summary["loop"], "received": message_row(rx.got, flight, args.realtime),
                 "track": track_figures(summary),
                 "track_median_m": (summary.get("error_m") or {}).get("median"), "wall_s": round(wall, 1)}
            if args.compare_png:
                png = subprocess.run([*DUS, "track", str(flight), "-c", str(root), "--refine", "--device", args.device,
                                      "-o", str(work / f"track-{name}-png.geojson"), "--overwrite", "-q"],
                                     capture_output=True, text=True)
                if png.returncode == 0:
                    r["png_track"] = track_figures(json.loads(png.stdout))
                    r["png_track_median_m"] = r["png_track"]["median"]
            rows.append(r)
            print(json.dumps(r), flush=True)
    print(json.dumps({"data": args.data, "seeds": args.seeds, "rates": args.rates, "seconds": seconds,
                      "pitch_jitter_deg": args.pitch_jitter_deg, "realtime": args.realtime, "rate_hz": args.rate_hz,
                      "codec": video_codec(), "device": args.device, "cpu_count": os.cpu_count(),
                      "flights": rows}, indent=2))


if __name__ == "__main__":
    main()
