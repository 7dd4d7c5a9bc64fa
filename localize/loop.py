"""The drone's loop: footage in, the track out as a GNSS receiver's messages at a steady rate.

:class:`DroneLoop` runs a :class:`~localize.track.Tracker` over :mod:`localize.footage` and
sends, ``rate_hz`` times a second, the fix the track predicts for that moment
(:meth:`localize.gnss.TrackState.fix_at`) to its links (:mod:`localize.links`): a position
between frames comes from the filter's motion, with its accuracy growing; no fix while the track
is lost, tentative or on probation, nor once ``coast_s`` has passed since the last frame.

Two ways to run:

* **Real time** (live sources always; a file with ``realtime``): a reader takes frames as they
  come (a file's at their presentation times) and keeps only the newest: a frame never waits
  behind older ones, and the ones skipped are counted (``dropped``). A sender sends on its own
  clock; each fix's *latency* is from the frame's capture to the first message sent from it.
  The first frame is tracked once by a throwaway tracker before the clock starts
  (:meth:`~localize.track.Tracker.warm_up`): a process's first search costs about twice a later
  one, and would drop the frames behind it.
* **Replay** (a file, by default): every frame is tracked in turn and the messages are those a
  live run would have sent at each moment of the flight's own clock, as fast as the frames can
  be tracked; a fix's latency is the time its frame took to track.

The autopilot's readings (a :class:`~localize.links.MavlinkLink`), when they come and are fresh,
replace the footage's heading and height above the ground.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from geotiles.geodesy import geodesic_m

from .errors import FootageError
from .flight import Flight
from .footage import FolderFootage, Footage, FootageFrame
from .gnss import GnssFix, TrackState
from .lens import Calibration, undistort
from .links import AutopilotReadings, MessageLog
from .track import FrameTrack, SingleFrames, Tracker, TrackOptions, add_truth


@dataclass(frozen=True, kw_only=True)
class LoopOptions:
    """How the loop runs: messages a second; real time or replay (see the module's docstring);
    how long (s) the track coasts on its prediction with no frame before it sends no fix; the
    altitude above sea level to report when neither the autopilot nor the telemetry gives one
    (None: 2-D fixes); the lens's calibration."""

    rate_hz: float = 5.0
    realtime: bool = False
    coast_s: float = 5.0
    alt_amsl_m: float | None = None
    #: the camera's lens (:class:`localize.lens.Calibration`): every frame is undistorted with it,
    #: and its field of view is the calibration's
    calibration: Calibration | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 50):
            raise FootageError(f"the message rate must lie in (0, 50] Hz, got {self.rate_hz}")
        if not (math.isfinite(self.coast_s) and self.coast_s > 0):
            raise FootageError(f"coast_s must be a positive number of seconds, got {self.coast_s}")


@dataclass
class Sent:
    """One message sent: the fix, when (``time.monotonic()``), and for the first message from a
    frame's fix, its latency (s)."""

    fix: GnssFix
    at: float
    latency_s: float | None = None


@dataclass
class LoopResult:
    """What a run did: every frame tracked, every message sent, frames read and skipped (real
    time), the wall seconds it took, and how it ended (None: the footage ended)."""

    frames: list[FrameTrack] = field(default_factory=list)
    sent: list[Sent] = field(default_factory=list)
    read: int = 0
    dropped: int = 0
    seconds: float = 0.0
    realtime: bool = False
    stopped: str | None = None

    def summary(self) -> dict:
        """Frames read, tracked and dropped; messages, their rate (per second of wall time in real
        time, of flight time in replay) and how many were fixes; fix latency p50/p95 (s)."""
        lat = np.array([s.latency_s for s in self.sent if s.latency_s is not None], np.float64)
        if self.realtime:
            span = self.sent[-1].at - self.sent[0].at if len(self.sent) > 1 else 0.0
        else:
            span = self.sent[-1].fix.flight_s - self.sent[0].fix.flight_s if len(self.sent) > 1 else 0.0
        return {"frames_read": self.read, "frames_tracked": len(self.frames), "frames_dropped": self.dropped,
                "messages": len(self.sent), "fixes": sum(s.fix.fix for s in self.sent),
                "rate_hz": (len(self.sent) - 1) / span if span > 0 else None,
                "latency_s": {"n": int(len(lat)), "p50": float(np.median(lat)) if len(lat) else None,
                              "p95": float(np.percentile(lat, 95)) if len(lat) else None},
                "realtime": self.realtime, "seconds": self.seconds}


class DroneLoop:
    """Tracks footage and sends its fixes (see the module's docstring): ``links`` each have
    ``send(fix)``; ``log`` records every message; ``autopilot`` gives readings (``readings()``,
    a :class:`~localize.links.MavlinkLink`); ``progress(what, done, total)``; ``watchers`` are
    told of every frame (``frame(frame_track)``, its truth added) and message (``message(fix,
    latency_s)``), and must return at once (the live map: :class:`catalog.livemap.LiveMap`)."""

    def __init__(self, tracker: Tracker, links=(), options: LoopOptions | None = None, *,
                 log: MessageLog | None = None, autopilot=None, progress=None, on_frame=None, watchers=()) -> None:
        self.tracker, self.links, self.opt = tracker, list(links), options or LoopOptions()
        self.log, self.autopilot, self.progress = log, autopilot, progress
        self.on_frame = on_frame  # on_frame(frame_track, footage_frame) after each frame is tracked
        self.watchers = list(watchers)
        self.missing: dict[str, int] = {}  # frames skipped for a reading nobody gave, by reading

    # -- one frame ------------------------------------------------------------------------------
    def _readings(self, fr: FootageFrame) -> tuple[float | None, float | None, float | None, float | None]:
        """A frame's heading, altitude above the ground, field of view and altitude above sea level:
        the autopilot's where it gave them, else the footage's (the field of view the
        calibration's when one is given; the sea level's ``LoopOptions.alt_amsl_m`` last)."""
        ap = self.autopilot.readings() if self.autopilot is not None else AutopilotReadings()
        heading = ap.heading_deg if ap.heading_deg is not None else fr.heading_deg
        alt = ap.altitude_m if ap.altitude_m is not None else fr.altitude_m
        amsl = ap.alt_amsl_m if ap.alt_amsl_m is not None else fr.alt_amsl_m
        amsl = amsl if amsl is not None else self.opt.alt_amsl_m
        fov = fr.fov_deg if self.opt.calibration is None else self.opt.calibration.fov_deg()
        return heading, alt, fov, amsl

    def _image(self, fr: FootageFrame) -> np.ndarray:
        """The frame's image, undistorted by the calibration when one is given."""
        return fr.image if self.opt.calibration is None else undistort(fr.image, self.opt.calibration)

    def _warm_up(self, fr: FootageFrame) -> None:
        """Track the first frame once with a throwaway tracker (:meth:`Tracker.warm_up`) before the
        clock starts; skipped when its readings are not all known yet."""
        heading, alt, fov, _ = self._readings(fr)
        if alt is not None and fov is not None:
            self.tracker.warm_up(self._image(fr), heading, alt, fov, pitch_deg=fr.pitch_deg, roll_deg=fr.roll_deg)

    def _track(self, fr: FootageFrame, live: bool) -> tuple[FrameTrack | None, TrackState | None, float | None]:
        heading, alt, fov, amsl = self._readings(fr)
        for name, value in (("altitude", alt), ("field of view", fov)):
            if value is None:
                if not (live or self.autopilot is not None) or name == "field of view":
                    raise FootageError(f"frame {fr.index} of {fr.name or 'the footage'} has no {name}: give its "
                                       f"telemetry (--srt), --{'altitude' if name == 'altitude' else 'fov'}, or "
                                       "an autopilot link that sends it")
                self.missing[name] = self.missing.get(name, 0) + 1
                return None, None, amsl
        ft = self.tracker.step(self._image(fr), fr.time_s, heading, alt, fov, frame=fr.index, name=fr.name,
                               pitch_deg=fr.pitch_deg, roll_deg=fr.roll_deg)
        if self.on_frame is not None:
            self.on_frame(ft, fr)
        if fr.truth is not None:
            truth = fr.truth
            if truth.district is None and not truth.outside:  # an SRT's truth: the district from the maps
                truth = replace(truth, district=self.tracker.district_at(truth.lon, truth.lat))
            add_truth(ft, truth)
        for w in self.watchers:
            w.frame(ft)
        return ft, self.tracker.state(fr.time_s, fr.index, ft.confidence), amsl

    def _send(self, result: LoopResult, fix: GnssFix, latency: float | None) -> None:
        for link in self.links:
            link.send(fix)
        if self.log is not None:
            self.log.write(fix, latency)
        for w in self.watchers:
            w.message(fix, latency)
        result.sent.append(Sent(fix, time.monotonic(), latency))

    def _fix(self, state: TrackState | None, flight_s: float, unix_s: float, amsl: float | None) -> GnssFix:
        if state is None or flight_s - state.time_s > self.opt.coast_s:
            return GnssFix(unix_s=unix_s, flight_s=flight_s, fix_type=0, frame=-1 if state is None else state.frame)
        fix = state.fix_at(flight_s, unix_s, amsl)
        if fix.fix and fix.sigma_m > self.tracker.opt.lost_sigma_m:  # coasted too far: the track would be lost
            return GnssFix(unix_s=unix_s, flight_s=flight_s, fix_type=0, frame=state.frame)
        return fix

    # -- replay ---------------------------------------------------------------------------------
    def _replay(self, footage: Footage, result: LoopResult) -> None:
        period = 1.0 / self.opt.rate_hz
        start_unix = time.time()
        state, amsl, first_t, latency = None, None, None, None
        n = 0  # messages so far: message n goes at flight time first_t + n * period

        def flush(until: float) -> None:
            nonlocal n, latency
            while first_t + n * period < until - 1e-9:
                t = first_t + n * period
                fix = self._fix(state, t, start_unix + t, amsl)
                self._send(result, fix, latency if fix.fix else None)
                latency = None if fix.fix else latency
                n += 1

        for fr in footage:
            result.read += 1
            first_t = fr.time_s if first_t is None else first_t
            flush(fr.time_s)
            t0 = time.perf_counter()
            ft, st, amsl = self._track(fr, live=False)
            if ft is None:
                continue
            result.frames.append(ft)
            state = st
            latency = time.perf_counter() - t0 if st.tracking else None
            if self.progress:
                self.progress("frames", result.read, len(footage) if hasattr(footage, "__len__") else 0)
        if first_t is not None and state is not None:
            flush(state.time_s + period)

    # -- real time ------------------------------------------------------------------------------
    def _realtime(self, footage: Footage, result: LoopResult) -> None:
        cond = threading.Condition()
        box: dict = {"frame": None, "done": False, "error": None, "state": None, "captured": None, "amsl": None,
                     "unsent": False}
        stop = threading.Event()
        clock = threading.Event()  # set when the reader's clock starts (after the warm-up)

        def read() -> None:
            t0, first = None, None
            try:
                for fr in footage:
                    if stop.is_set():
                        return
                    if t0 is None:  # the searches warmed up on the first frame before the clock starts
                        self._warm_up(fr)
                        t0 = time.monotonic()
                        clock.set()
                    if not footage.live:  # a file: each frame when the camera would have taken it
                        first = fr.time_s if first is None else first
                        wait = t0 + (fr.time_s - first) - time.monotonic()
                        if wait > 0 and stop.wait(wait):
                            return
                    fr.captured = fr.captured or time.monotonic()
                    with cond:
                        result.read += 1
                        if box["frame"] is not None:
                            result.dropped += 1
                        box["frame"] = fr
                        cond.notify_all()
            except Exception as exc:  # noqa: BLE001 - handed to the main thread, raised there
                box["error"] = exc
            finally:
                clock.set()
                with cond:
                    box["done"] = True
                    cond.notify_all()

        def send() -> None:
            # the messages start with the footage's clock, so their times are the flight's
            while not clock.wait(0.05):
                if stop.is_set():
                    return
            period, start, n = 1.0 / self.opt.rate_hz, time.monotonic(), 0
            try:
                while not stop.is_set():
                    target = start + n * period
                    if stop.wait(max(0.0, target - time.monotonic())):
                        return
                    n += 1
                    now = time.monotonic()
                    with cond:
                        st, captured, amsl, unsent = box["state"], box["captured"], box["amsl"], box["unsent"]
                        box["unsent"] = False
                    flight_s = 0.0 if st is None else st.time_s + (now - captured)
                    fix = self._fix(st, flight_s, time.time(), amsl)
                    latency = now - captured if unsent and fix.fix else None
                    self._send(result, fix, latency)
            except Exception as exc:  # noqa: BLE001
                box["error"] = exc
                with cond:
                    cond.notify_all()

        reader = threading.Thread(target=read, name="footage-reader", daemon=True)
        sender = threading.Thread(target=send, name="fix-sender", daemon=True)
        reader.start()
        sender.start()
        try:
            while True:
                with cond:
                    while box["frame"] is None and not box["done"] and box["error"] is None:
                        cond.wait(0.5)
                    if box["error"] is not None:
                        raise box["error"]
                    fr, box["frame"] = box["frame"], None
                    if fr is None and box["done"]:
                        break
                ft, st, amsl = self._track(fr, live=footage.live)
                if ft is None:
                    continue
                result.frames.append(ft)
                with cond:
                    box.update(state=st, captured=fr.captured, amsl=amsl, unsent=st.tracking)
                if self.progress:
                    self.progress("frames", result.read, len(footage) if hasattr(footage, "__len__") else 0)
            if footage.live:  # the stream stopped: coast, then say so with no fix, then stop
                last = box["state"].time_s if box["state"] is not None else 0.0
                deadline = time.monotonic() + self.opt.coast_s + 1.0
                while time.monotonic() < deadline and box["error"] is None:
                    time.sleep(0.05)
                if box["error"] is not None:
                    raise box["error"]
                result.stopped = (f"the stream stopped after {result.read} frames (the last at {last:.1f} s): "
                                  f"no fix sent since {self.opt.coast_s:.0f} s after it")
        finally:
            stop.set()
            sender.join(timeout=2.0)
            reader.join(timeout=2.0)

    def run(self, footage: Footage) -> LoopResult:
        """Track ``footage`` and send its fixes (see the module's docstring); a link that fails
        raises :class:`~localize.errors.LinkError` (what was sent stays in the log)."""
        realtime = footage.live or self.opt.realtime
        result = LoopResult(realtime=realtime)
        t0 = time.perf_counter()
        try:
            (self._realtime if realtime else self._replay)(footage, result)
        finally:
            result.seconds = time.perf_counter() - t0
        return result


def message_errors(sent: list[Sent], frames: list[FrameTrack]) -> list[float]:
    """The geodesic error (m) of every fix message against the truth at its moment, the frames'
    true positions interpolated linearly in time (messages outside the frames' span are left out)."""
    known = sorted((f.time_s, f.true_lon, f.true_lat) for f in frames if f.true_lon is not None)
    if len(known) < 2:
        return []
    t = np.array([k[0] for k in known])
    lon, lat = np.array([k[1] for k in known]), np.array([k[2] for k in known])
    out = []
    for s in sent:
        if s.fix.fix and t[0] <= s.fix.flight_s <= t[-1]:
            tl = float(np.interp(s.fix.flight_s, t, lon))
            tt = float(np.interp(s.fix.flight_s, t, lat))
            out.append(float(geodesic_m(tl, tt, s.fix.lon, s.fix.lat)))
    return out


def track_flight(flight: Flight, locator, options: TrackOptions | None = None, progress=None,
                 tracker: Tracker | None = None) -> list[FrameTrack]:
    """Track every frame of a flight folder (see :class:`~localize.track.Tracker`: ``locator`` may
    pick a locator by each frame's footprint; ``tracker``, if given, is used: its
    :attr:`~localize.track.Tracker.refusals` say which searches could not run); with
    ``single_frame``, each frame is also localized on its own. Errors are geodesic metres to the
    true poses, when the folder holds them. The loop in replay, with no link."""
    opt = options or TrackOptions()
    tracker = tracker or Tracker(locator, opt)
    single = SingleFrames(locator, opt) if opt.single_frame else None
    return DroneLoop(tracker, progress=progress, on_frame=single).run(FolderFootage(flight)).frames
