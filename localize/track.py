"""Tracking a flight: every frame localized from its image and the drone's readings, fused over time.

A constant-velocity Kalman filter in a local metric plane (azimuthal equidistant about the
first fix) follows the drone; it never sees the true poses.

* **Lost** (take-off, or after the filter lost its way): the frame is searched over the
  districts the classifier's votes point to (every district without a classifier), at the
  compass heading within its tolerance (:meth:`localize.locate.Locator.locate`). A confident
  answer starts a tentative track; a second one within reach of it (the speed limit) starts
  the filter, which is *confirming* until its searches have been good for ``quality_frames``
  frames, then *tracking* (converged). The votes are the classifier's log-probabilities summed over the last few
  frames, so one misclassified frame changes nothing.
* **Tracking**: the filter predicts where the drone is; if a district's map holds the window
  about that position, the frame is searched only there, within three standard deviations
  (:meth:`~localize.locate.Locator.near`: one forward pass, no retrieval), at the compass
  heading less its estimated bias. A confident answer inside the gate updates the filter and
  the compass and altimeter biases (from the quadrant fit's heading and scale); anything
  else leaves the prediction standing. Over ground no map covers, the filter coasts. When
  its position is less certain than ``lost_sigma_m``, or ``max_misses`` searches in a row
  found nothing (it may have locked onto a look-alike), it is lost again.

A frame's district is the one whose map holds the filter's position (none between maps),
or, when lost, the votes' best.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from pyproj import Transformer

from geotiles.geodesy import geodesic_m

from .errors import QueryError
from .flight import Flight
from .locate import Locator
from .queries import gsd_from_camera, read_image
from .search import Candidate


@dataclass(frozen=True, kw_only=True)
class TrackOptions:
    """How a flight is tracked.

    Parameters
    ----------
    heading_tolerance_deg:
        The compass error searched when lost (degrees either side of the reading).
    min_confidence:
        A frame's answer counts as a fix at or above this confidence.
    fix_sigma_m:
        Standard error of a fix (m).
    accel_mps2:
        The drone's unmodelled acceleration (m/s^2): how fast the prediction grows unsure.
    max_speed_mps:
        Two fixes farther apart than this speed allows are not the same flight.
    lost_sigma_m:
        The filter is lost when its position's standard deviation exceeds this (m).
    max_search_m:
        The widest search around a prediction (m).
    max_misses:
        Searches around the prediction in a row that find nothing before the filter is
        dropped as lost (featureless ground finds nothing too: the filter coasts over it).
    min_quality:
        The filter is dropped as lost when the median confidence of the last ``quality_frames``
        answers of its searches falls below this: a look-alike matches worse than the place
        itself. A new filter is *confirming* until ``quality_frames`` answers have passed.
    forget_s:
        After a confirmed filter is lost, new answers must lie within the speed limit's reach
        of where it was, for this long (s).
    votes:
        Frames whose district probabilities are summed.
    single_frame, single_every:
        Also localize every ``single_every``-th frame on its own (a full search), to report
        beside the track.
    """

    heading_tolerance_deg: float = 10.0
    min_confidence: float = 0.5
    fix_sigma_m: float = 4.0
    accel_mps2: float = 0.5
    max_speed_mps: float = 60.0
    lost_sigma_m: float = 120.0
    max_search_m: float = 150.0
    max_misses: int = 20
    forget_s: float = 120.0
    min_quality: float = 0.75
    quality_frames: int = 8
    votes: int = 5
    single_frame: bool = False
    single_every: int = 1


@dataclass
class FrameTrack:
    """One frame of a tracked flight: the filter's position (None while lost), what was done
    (``search``: full, ``near``: around the prediction, ``coast``: no map under it), whether its
    answer was taken as a fix, and the truth and errors when known."""

    frame: int
    image: str
    time_s: float
    state: str  # "lost", "tentative", "confirming" (a new filter), "tracking" (confirmed)
    mode: str  # "search", "near", "coast"
    fix: bool
    lon: float | None
    lat: float | None
    sigma_m: float | None
    district: str | None
    confidence: float | None
    heading_deg: float | None  # the heading the frame was searched at (or estimated)
    seconds: float
    answer_lon: float | None = None  # the frame's own answer (before fusion)
    answer_lat: float | None = None
    single: bool = False  # whether this frame was also searched on its own (single_frame)
    single_lon: float | None = None  # that search's answer
    single_lat: float | None = None
    single_district: str | None = None
    single_confidence: float | None = None
    true_lon: float | None = None
    true_lat: float | None = None
    true_district: str | None = None
    error_m: float | None = None
    single_error_m: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class _Filter:
    """Constant-velocity Kalman filter, state (x, y, vx, vy) in metres and m/s."""

    def __init__(self, xy: np.ndarray, v: np.ndarray, sigma_m: float, sigma_v: float) -> None:
        self.x = np.array([xy[0], xy[1], v[0], v[1]], np.float64)
        self.p = np.diag([sigma_m ** 2, sigma_m ** 2, sigma_v ** 2, sigma_v ** 2])

    def predict(self, dt: float, accel: float) -> None:
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        g = np.array([[dt * dt / 2, 0], [0, dt * dt / 2], [dt, 0], [0, dt]])
        self.x = f @ self.x
        self.p = f @ self.p @ f.T + accel ** 2 * g @ g.T

    @property
    def sigma_m(self) -> float:
        return float(math.sqrt(max(self.p[0, 0], self.p[1, 1])))

    def gate(self, z: np.ndarray, sigma: float) -> float:
        """Mahalanobis distance squared of a position fix."""
        s = self.p[:2, :2] + sigma ** 2 * np.eye(2)
        d = z - self.x[:2]
        return float(d @ np.linalg.solve(s, d))

    def update(self, z: np.ndarray, sigma: float) -> None:
        h = np.zeros((2, 4))
        h[0, 0] = h[1, 1] = 1
        s = h @ self.p @ h.T + sigma ** 2 * np.eye(2)
        k = self.p @ h.T @ np.linalg.inv(s)
        self.x = self.x + k @ (z - h @ self.x)
        self.p = (np.eye(4) - k @ h) @ self.p


#: Squared Mahalanobis distance a fix may lie from the prediction (99.9 % of a 2-D normal).
GATE = 13.8


class Tracker:
    """Tracks a flight's frames against a :class:`~localize.locate.Locator`'s district stores
    (refinement on); see the module's docstring."""

    def __init__(self, locator: Locator, options: TrackOptions | None = None) -> None:
        if not locator.refine:
            raise QueryError("tracking needs refinement: give VGG16 stores with refinement cells")
        self.loc = locator
        self.opt = options or TrackOptions()
        self._proj: Transformer | None = None
        self._inv: Transformer | None = None
        self.filter: _Filter | None = None
        self.tentative: tuple[float, np.ndarray] | None = None  # (time, xy) of a first confident answer
        self.compass_bias = 0.0  # degrees: compass reading minus the estimated heading
        self.altitude_scale = 1.0  # the true GSD over the altimeter's
        self.last_time: float | None = None
        self.misses = 0
        self.quality: deque[float] = deque(maxlen=self.opt.quality_frames)
        self.confirmed = False  # the filter's last quality_frames searches were good enough
        self.last_known: tuple[float, np.ndarray, float] | None = None  # (time, xy, sigma) of a lost confirmed filter
        self.votes: deque[np.ndarray] = deque(maxlen=self.opt.votes)

    # -- coordinates ---------------------------------------------------------------------------
    def _xy(self, lon: float, lat: float) -> np.ndarray:
        if self._proj is None:
            crs = f"+proj=aeqd +lat_0={lat} +lon_0={lon} +ellps=WGS84 +units=m"
            self._proj = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
            self._inv = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
        return np.array(self._proj.transform(lon, lat), np.float64)

    def _lonlat(self, xy: np.ndarray) -> tuple[float, float]:
        lon, lat = self._inv.transform(float(xy[0]), float(xy[1]))
        return float(lon), float(lat)

    # -- the districts to search when lost ---------------------------------------------------------
    def _vote(self, image: np.ndarray) -> list[str]:
        """The districts to search for a lost frame: the two best by the votes with this frame's
        (every district without a classifier)."""
        clf = self.loc.classifier
        if clf is None:
            return list(self.loc.stores)
        p = clf.predict_image(image, self.loc.classifier_backbone)
        self.votes.append(np.log(np.clip(p, 1e-4, 1.0)))
        return self._ranked()[:2]

    def _ranked(self) -> list[str]:
        """The districts with a store, best first by the summed votes (none before any vote)."""
        clf = self.loc.classifier
        if clf is None or not self.votes:
            return []
        total = np.sum(self.votes, axis=0)
        return [clf.classes[int(k)] for k in np.argsort(-total) if clf.classes[int(k)] in self.loc.stores]

    def _voted(self) -> str | None:
        return next(iter(self._ranked()), None)

    def _search(self, image: np.ndarray, gsd_m: float, heading_deg: float | None, districts: list[str]) -> Candidate | None:
        """A full search of the frame over ``districts``; its best refined answer (a district the
        frame is too small for is skipped)."""
        found: list[Candidate] = []
        tol = self.opt.heading_tolerance_deg if heading_deg is not None else 0.0
        for d in districts:
            try:
                found += self.loc.locate(image, gsd_m, heading_deg, heading_tolerance_deg=tol, districts=[d])
            except QueryError:
                continue
        refined = [c for c in found if c.refined]
        return max(refined, key=lambda c: c.support) if refined else None

    # -- one frame -----------------------------------------------------------------------------
    def step(self, image: np.ndarray, time_s: float, heading_deg: float | None, altitude_m: float, fov_deg: float,
             frame: int = 0, name: str = "") -> FrameTrack:
        """Track one frame (RGB (H, W, 3) uint8) from its readings: compass ``heading`` (degrees,
        None if unknown), ``altitude_m`` above the ground, horizontal ``fov_deg``."""
        t0 = time.perf_counter()
        opt = self.opt
        gsd_m = gsd_from_camera(altitude_m, fov_deg, image.shape[1])
        dt = 0.0 if self.last_time is None else time_s - self.last_time
        self.last_time = time_s
        if self.filter is not None:
            self.filter.predict(dt, opt.accel_mps2)
            if self.filter.sigma_m > opt.lost_sigma_m:
                self._drop(time_s)
        if self.tentative is not None and time_s - self.tentative[0] > 10.0:
            self.tentative = None
        if self.filter is not None:
            mode, fix, answer = self._tracking_step(image, gsd_m, heading_deg, time_s)
        else:
            mode, fix, answer = self._lost_step(image, gsd_m, heading_deg, time_s)
        if self.filter is not None:
            state = "tracking" if self.confirmed else "confirming"
            lon, lat = self._lonlat(self.filter.x[:2])
            sigma = self.filter.sigma_m
            district = self.loc.covering(lon, lat) or self._inside(lon, lat)
        else:
            state = "tentative" if self.tentative is not None else "lost"
            lon = lat = sigma = None
            # a confident answer names its district; else the classifier's votes
            district = answer.district if self._counts(answer) else self._voted()
        return FrameTrack(
            frame=frame, image=name, time_s=time_s, state=state, mode=mode, fix=fix, lon=lon, lat=lat,
            sigma_m=sigma, district=district, confidence=None if answer is None else answer.confidence,
            heading_deg=None if answer is None else answer.heading_deg, seconds=time.perf_counter() - t0,
            answer_lon=None if answer is None else answer.lon, answer_lat=None if answer is None else answer.lat)

    def _tracking_step(self, image: np.ndarray, gsd_m: float, heading_deg: float | None,
                       time_s: float) -> tuple[str, bool, Candidate | None]:
        """A frame while the filter holds: searched near its prediction ("near") when a store
        covers it, else the filter coasts ("coast"); returns (mode, fix, answer)."""
        opt = self.opt
        lon, lat = self._lonlat(self.filter.x[:2])
        district = self.loc.covering(lon, lat)
        if district is None:
            return "coast", False, None
        radius = min(3 * self.filter.sigma_m + 10.0, opt.max_search_m)
        answer, fix = None, False
        if heading_deg is not None:  # the near search turns the image by its heading: none, no search
            h = (heading_deg - self.compass_bias) % 360.0
            try:
                answer = self.loc.near(image, gsd_m * self.altitude_scale, h, district, lon, lat, radius)
            except QueryError:  # the image cannot hold the store's window at this heading
                answer = None
        if self._counts(answer):
            z = self._xy(answer.lon, answer.lat)
            if self.filter.gate(z, opt.fix_sigma_m) <= GATE:
                self.filter.update(z, opt.fix_sigma_m)
                fix = True
                self._learn(answer, heading_deg)
        self.misses = 0 if fix else self.misses + 1
        if answer is not None and answer.confidence is not None:
            self.quality.append(answer.confidence)
        # judged from half the window on, so a look-alike is dropped soon after take-off
        poor = 2 * len(self.quality) >= self.quality.maxlen and float(np.median(self.quality)) < opt.min_quality
        if self.misses >= opt.max_misses or poor:
            self._drop(time_s)
        elif len(self.quality) == self.quality.maxlen:
            self.confirmed = True
        return "near", fix, answer

    def _lost_step(self, image: np.ndarray, gsd_m: float, heading_deg: float | None,
                   time_s: float) -> tuple[str, bool, Candidate | None]:
        """A frame with no filter ("search"): the classifier's districts searched whole; two
        answers that agree in time and place start the filter. Returns (mode, fix, answer)."""
        opt = self.opt
        answer = self._search(image, gsd_m * self.altitude_scale, heading_deg, self._vote(image))
        z = self._xy(answer.lon, answer.lat) if answer is not None else None
        if not (self._counts(answer) and self._reachable(z, time_s)):
            return "search", False, answer
        if self.tentative is None:
            self.tentative = (time_s, z)
            self._learn(answer, heading_deg)
            return "search", False, answer
        t1, z1 = self.tentative
        span = max(time_s - t1, 1e-3)
        if np.linalg.norm(z - z1) > opt.max_speed_mps * span + 3 * opt.fix_sigma_m:
            self.tentative = (time_s, z)
            return "search", False, answer
        self.filter = _Filter(z, (z - z1) / span, opt.fix_sigma_m,
                              math.sqrt(2) * opt.fix_sigma_m / span + opt.accel_mps2)
        self.tentative, self.misses, self.confirmed = None, 0, False
        self.quality.clear()
        self._learn(answer, heading_deg)
        return "search", True, answer

    def _drop(self, time_s: float) -> None:
        """Lose the filter; a confirmed one leaves where it was, which bounds where the drone
        can be found again (:meth:`_reachable`)."""
        if self.confirmed and self.filter is not None:
            self.last_known = (time_s, self.filter.x[:2].copy(), self.filter.sigma_m)
        self.filter, self.misses, self.confirmed = None, 0, False
        self.quality.clear()

    def _reachable(self, z: np.ndarray, time_s: float) -> bool:
        """Whether a position (local metres) can be reached at the speed limit from where a
        confirmed filter was lost (always, with no such filter, or after ``forget_s``)."""
        if self.last_known is None:
            return True
        t, xy, sigma = self.last_known
        if time_s - t > self.opt.forget_s:
            self.last_known = None
            return True
        return float(np.linalg.norm(z - xy)) <= self.opt.max_speed_mps * (time_s - t) + 3 * sigma + 50.0

    def _counts(self, answer: Candidate | None) -> bool:
        """Whether an answer is a fix: confident, and not on the edge of where its map's windows fit."""
        return (answer is not None and answer.confidence is not None
                and answer.confidence >= self.opt.min_confidence and self.loc.inland(answer))

    def _inside(self, lon: float, lat: float) -> str | None:
        """The district whose map holds (lon, lat), even where no whole window fits."""
        for name, st in self.loc.stores.items():
            col, row = st.georef.px(lon, lat)
            ref = st.reference
            i, j = int(row // ref.cell_px), int(col // ref.cell_px)
            if 0 <= i < ref.shape[0] and 0 <= j < ref.shape[1] and ref.valid[i, j] > 0.5:
                return name
        return None

    def _learn(self, answer: Candidate, heading_deg: float | None) -> None:
        """The compass bias and the altimeter's scale, from a fix's estimated heading and scale
        (a running mean, so one poor estimate moves them little)."""
        if heading_deg is not None and answer.heading_deg is not None:
            bias = (heading_deg - answer.heading_deg + 180) % 360 - 180
            self.compass_bias += 0.3 * ((bias - self.compass_bias + 180) % 360 - 180)
        if answer.scale and math.isfinite(answer.scale):
            # the answer's scale is relative to the GSD it was searched at (already corrected)
            self.altitude_scale = float(np.clip(self.altitude_scale * answer.scale ** 0.5, 0.8, 1.25))


def track_flight(flight: Flight, locator: Locator, options: TrackOptions | None = None,
                 progress: Callable[[str, int, int], None] | None = None) -> list[FrameTrack]:
    """Track every frame of a flight folder (see :class:`Tracker`); with ``single_frame``, each
    frame is also localized on its own. Errors are geodesic metres to the true poses, when the
    folder holds them."""
    opt = options or TrackOptions()
    tracker = Tracker(locator, opt)
    solo = Tracker(locator, TrackOptions(**{**asdict(opt), "votes": 1})) if opt.single_frame else None
    out = []
    n = len(flight.readings)
    for k, r in enumerate(flight.readings):
        image = read_image(flight.image_path(k))
        heading_deg = None if not math.isfinite(r.heading_deg) else r.heading_deg
        ft = tracker.step(image, r.time_s, heading_deg, r.altitude_m, r.fov_deg, frame=k, name=r.image)
        if solo is not None and k % max(1, opt.single_every) == 0:
            ft.single = True
            gsd_m = gsd_from_camera(r.altitude_m, r.fov_deg, image.shape[1])
            c = solo._search(image, gsd_m, heading_deg, solo._vote(image))
            if c is not None:
                ft.single_lon, ft.single_lat, ft.single_district = c.lon, c.lat, c.district
                ft.single_confidence = c.confidence
        if flight.truth is not None:
            p = flight.truth[k]
            ft.true_lon, ft.true_lat, ft.true_district = p.lon, p.lat, p.district
            if ft.lon is not None:
                ft.error_m = float(geodesic_m(p.lon, p.lat, ft.lon, ft.lat))
            if ft.single_lon is not None:
                ft.single_error_m = float(geodesic_m(p.lon, p.lat, ft.single_lon, ft.single_lat))
        out.append(ft)
        if progress:
            progress("frames", k + 1, n)
    return out


@dataclass
class TrackSummary:
    """Figures of a tracked flight (errors in geodesic metres, when the truth is known)."""

    frames: int
    tracked: int  # frames with a filter position
    fixes: int
    converged_at: int | None  # first frame of the filter
    district_accuracy: float | None
    error_m: dict[str, float] = field(default_factory=dict)  # median, p90, max after convergence
    single_error_m: dict[str, float] = field(default_factory=dict)
    single_district_accuracy: float | None = None
    seconds_per_frame: dict[str, float] = field(default_factory=dict)  # by mode

    def to_dict(self) -> dict:
        return asdict(self)


def _figures(errors: list[float]) -> dict[str, float]:
    e = np.asarray([v for v in errors if v is not None], np.float64)
    if not len(e):
        return {}
    return {"n": len(e), "median": float(np.median(e)), "p90": float(np.percentile(e, 90)),
            "max": float(e.max()), "within_10m": float(np.mean(e <= 10)), "within_25m": float(np.mean(e <= 25)),
            "within_50m": float(np.mean(e <= 50))}


def summarize(frames: list[FrameTrack]) -> TrackSummary:
    """The figures of a tracked flight: district accuracy per frame (the truth's district, or
    none between maps), and, from the first frame of a confirmed filter on, the errors of the
    frames the filter vouches for (state ``tracking``); ``tracked_share`` says how many of the
    frames from there on those are, and ``any_position`` gives the errors of every position
    reported from there on (confirming filters included)."""
    start = next((f.frame for f in frames if f.state == "tracking"), None)
    known = [f for f in frames if f.true_lon is not None]
    acc = float(np.mean([f.district == f.true_district for f in known])) if known else None
    after = [f for f in frames if start is not None and f.frame >= start]
    errors: dict = {}
    if known and after:
        errors = _figures([f.error_m for f in after if f.state == "tracking"])
        errors["tracked_share"] = float(np.mean([f.state == "tracking" for f in after]))
        errors["any_position"] = _figures([f.error_m for f in after if f.error_m is not None])
    tried = [f for f in known if f.single]
    single = _figures([f.single_error_m for f in tried]) if tried else {}
    if tried:
        single["attempted"] = len(tried)  # frames searched on their own; n of them found an answer
    sacc = float(np.mean([f.single_district == f.true_district for f in tried])) if tried else None
    secs = {}
    for mode in ("search", "near", "coast"):
        t = [f.seconds for f in frames if f.mode == mode]
        if t:
            secs[mode] = float(np.mean(t))
    return TrackSummary(len(frames), sum(f.lon is not None for f in frames), sum(f.fix for f in frames), start, acc,
                        errors, single, sacc, secs)
