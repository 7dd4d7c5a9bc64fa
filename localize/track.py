"""Tracking a flight: every frame localized from its image and the drone's readings, fused over time.

Filters in a local metric plane (azimuthal equidistant about the first answer) follow the
drone; they never see the true poses. Between frames each filter moves by the *frame-to-frame
motion* (:mod:`localize.motion`: the ground's shift between consecutive frames, turned by the
heading and scaled by the altitude, with its covariance), or, where none is measured, by its
velocity, which the motions measure (:meth:`_Filter.move`) and which may turn as fast as the
compass does (:meth:`_Filter.turn_mps2`). The compass is read steadied by the rotations the
motion measures between frames (``steady_compass``): its noise and the wander of its bias
leave the heading, whose error, the mean of the readings' before it, the fixes learn.

* **Lost** (take-off, or after a track was lost): the frame is searched over
  ``search_districts`` districts: the leading hypothesis's, and the others taken in turn in the
  order of the classifier's votes (a classifier that is sure and wrong cannot keep the right
  district from being searched), at the compass heading within its tolerance
  (:meth:`localize.locate.Locator.locate`). Each
  confident answer (up to ``candidates`` of them, distinct places) agrees with a *hypothesis*
  (a filter moved by the same motion) or starts one. The state is *tentative* while
  hypotheses wait.
* A hypothesis that answers from frames of their own agree with (``confirm_score``), through the
  measured motion between them (each scores its confidence; one not its frame's best, half of
  it times one less the best one's confidence, as the drone is in one place;
  nothing when the frame's two most confident answers tie, as a street grid's copies do;
  a frame that searched its district and was sure of other places fades it, ``miss_decay``),
  that no rival comes close to (``confirm_margin``; hypotheses whose positions gate each
  other are one place, merged, not rivals),
  once every district has been searched since the track was lost, becomes the **track**, on
  probation: it reports no position until ``probation_fixes`` searches around it were fixes,
  and is dropped by a confident answer outside its gate or more searches than that without
  a fix.
  A look-alike that does not move with the drone never gathers the score.
* **Tracking**: the track predicts where the drone is; if a district's map holds that position,
  the frame is searched only there, within three standard deviations
  (:meth:`~localize.locate.Locator.near`; over the map's edge with the window cut inwards off
  the frame's centre), at the compass heading less its estimated bias (and, while that bias is
  unlearnt, ``near_turn_deg`` either side when the answer is too unsure for a fix). A
  confident answer inside the gate is a *fix*: it updates the track, the compass bias and the
  motion's calibration; anything else leaves the prediction standing (the track coasts on the
  motion over water, changed fields and featureless ground, growing unsure with the distance
  flown, ``drift_deg``). When its filter is less certain than ``lost_sigma_m``,
  ``max_misses`` frames in a row gave no fix, or ``max_contradictions`` confident answers in
  a row disagree with it, it is lost, and becomes a hypothesis again.

Only a tracking frame has a position; its ``sigma_m`` adds ``shared_sigma_m`` to the filter's
and its ``radius95_m`` is 2.45 times that. A frame's district is the one whose own map (not a
halo of its neighbours' pixels) holds the track's position (none between maps), or, when lost,
the votes' best. The locator may be
chosen per frame by its footprint (a callable, :class:`catalog.flights.FlightLocators`).
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from pyproj import Transformer

from geotiles.geodesy import geodesic_m

from .errors import OffNadir, QueryError
from .gnss import RADIUS95, TrackState, constant_velocity
from .locate import Locator
from .motion import Motion, MotionEstimator, SteadyCompass
from .perspective import MAX_OFF_NADIR_DEG, nadir_view
from .queries import gsd_from_camera
from .refine import check_fine_scale
from .search import Candidate
from .views import Pose


@dataclass(frozen=True, kw_only=True)
class TrackOptions:
    """How a flight is tracked.

    Parameters
    ----------
    heading_tolerance_deg:
        The compass error searched when lost (degrees either side of the reading); also the
        heading's standard error in the motion before the motion is calibrated from fixes.
    search_fine_scale:
        The fine stage's scale in a lost frame's search (None: the locator's; see
        :class:`~localize.search.SearchOptions`). At the store's own scale (1) its query maps come
        from the search's own pass; the twice finer stage a single query searched at several
        poses gets costs two more passes of four times the pixels, a quarter to a third of the search, and
        moved no tracked flight by more than half a metre (docs/results.md).
    min_confidence:
        A lost frame's answer counts for a hypothesis at or above this confidence.
    fix_confidence:
        A tracking frame's answer, inside the track's gate, is a fix at or above this
        confidence (the gate already rules out what lies far from the track).
    fix_sigma_m:
        Standard error of a fully confident answer (m; see :meth:`Tracker.answer_sigma_m`).
    accel_mps2:
        The drone's unmodelled acceleration (m/s^2): how fast a prediction without measured
        motion grows unsure, and the velocity may change between motions; more in a turn
        (the speed times the compass's turn rate, :meth:`_Filter.turn_mps2`) or a manoeuvre
        the motions show (:meth:`_Filter.manoeuvre_mps2`).
    max_speed_mps:
        The drone's top speed (m/s): bounds a new hypothesis's velocity and where the drone can
        be found again after a track was lost.
    lost_sigma_m:
        The track is lost when its filter's standard deviation exceeds this (m): its 95 %
        radius stays near 50 m.
    shared_sigma_m:
        The part of the answers' error that consecutive answers share (the same ground, seen
        alike), which fusing them does not average out (m): added to the filter's in the
        reported ``sigma_m`` and ``radius95_m``.
    drift_deg:
        The heading error of the motion while the track coasts (degrees): its position grows
        unsure by this angle's tangent times the distance flown since the last fix (the compass
        bias wanders faster than fixes can learn it, and its error adds up along the way, where
        the motion's own error grows as a random walk).
    max_search_m:
        The widest search around a prediction (m).
    near_turn_deg, near_turn_fixes:
        Until the compass bias has been learnt from ``near_turn_fixes`` fixes (and while a track
        is on probation), a search around the prediction whose answer is too unsure for a fix is
        tried again at the heading turned ``near_turn_deg`` either way (0: never); the most
        confident answer is kept.
    weigh_fits:
        Learn the compass bias from each fix's heading by the standard error of its quadrant fit
        (a Kalman filter: a sharp map's fixes set it at once), rather than by a fixed 0.3 of
        each fix's difference (:meth:`Tracker._learn`).
    max_misses:
        Frames in a row without a fix before the track is lost (it coasts on the motion until
        then).
    max_contradictions:
        Confident answers in a row outside the track's gate before it is lost.
    candidates:
        Confident answers of a lost frame's search kept as hypotheses (best first).
    search_districts:
        Districts a lost frame's search covers: the leading hypothesis's, and the others taken
        in turn, best first by the classifier's votes, so that every district is searched
        within a few frames however wrong the votes are.
    confirm_score, confirm_margin:
        A hypothesis becomes the track when the answers that agree with it score
        ``confirm_score`` (each its confidence; for an answer not its frame's best, halved and
        times the doubt in that best answer, one less its confidence;
        nothing from a frame whose two most confident answers lie within ``tie_confidence``) and
        it leads every rival by ``confirm_margin``, and not before every district has been
        searched since the track was lost. 1.9: two frames sure of one place (0.95 each) that
        agree through the motion between them; the probation then checks it (2.5 held Joplin
        seed 4 until frame 15, four frames after the right place first answered at 0.99).
    tie_confidence:
        A lost frame whose two most confident answers (distinct places) are closer than this in
        confidence scores no hypothesis.
    probation_fixes:
        A new track reports no position until this many searches around it were fixes; a
        confident answer outside its gate, or more searches in a row without a fix than this,
        drops it.
    established_fixes:
        A lost track bounds where the drone can be found again only if it had this many fixes.
    hypotheses, hypothesis_s:
        The most hypotheses kept, and how long one lasts without an answer agreeing (s).
    miss_decay:
        What a hypothesis's score is multiplied by for each lost frame that searched its
        district, counted answers, and none of them agreed with it: its place was looked at
        and not found (a missed detection), so a look-alike that answered early and then no
        more stops blocking a place that answers now. Joplin seed 4: a look-alike's 1.70 from
        frames 1-4 held off the right place's 2.97 at frame 14 (docs/results.md, Flights).
    context_fix, context_sure:
        A near answer less confident than ``context_sure`` is no fix when the frame's ground
        beyond the store's window agrees with the map about it less than ``context_fix`` (the
        cosine of :meth:`localize.search.DistrictSearch.context`; None: never asked). On NAIP
        the answers within 17 m of the truth scored 0.23-0.34 and those 20-89 m off 0.19-0.21;
        the synthetic city's true answers about 0.65 (docs/results.md, Flights).
    forget_s:
        After a track is lost, new answers must lie within the speed limit's reach of where it
        was, for this long (s).
    motion, shift_sigma_px:
        Measure the frame-to-frame motion (:mod:`localize.motion`), and its standard error in
        frame pixels (a gimbal's jitter).
    steady_compass, compass_memory_s:
        Steady the compass by the rotation the motion measures between frames
        (``Motion.rotation_deg``, the change of the reading's error): each reading is taken with
        the offset those rotations summed (:class:`localize.motion.SteadyCompass`): the reading's
        noise and the wander of its bias leave the heading (on NAIP seed 4 the bias wanders by
        5 degrees in 55 s, faster than fixes can follow), whose error is the mean error of the
        readings before it, a bias that moves ever more slowly and that the fixes learn
        (:attr:`Tracker.compass_bias`). The mean is over the last ``compass_memory_s`` seconds
        at most: the imagery's rotations err by hundredths of a degree, but a frame whose motion
        is not measured passes on its reading's noise.
    votes:
        Frames whose district probabilities are summed.
    single_frame, single_every:
        Also localize every ``single_every``-th frame on its own (a full search), to report
        beside the track.
    """

    heading_tolerance_deg: float = 10.0
    search_fine_scale: float | None = 1.0
    min_confidence: float = 0.5
    fix_confidence: float = 0.45
    fix_sigma_m: float = 3.0
    accel_mps2: float = 0.5
    max_speed_mps: float = 60.0
    lost_sigma_m: float = 20.0
    shared_sigma_m: float = 6.0
    drift_deg: float = 5.0
    max_search_m: float = 150.0
    near_turn_deg: float = 4.0
    near_turn_fixes: int = 5
    max_misses: int = 30
    max_contradictions: int = 3
    candidates: int = 3
    search_districts: int = 2
    confirm_score: float = 1.9
    confirm_margin: float = 1.5
    tie_confidence: float = 0.05
    probation_fixes: int = 2
    established_fixes: int = 10
    hypotheses: int = 8
    hypothesis_s: float = 15.0
    miss_decay: float = 0.8
    context_fix: float | None = 0.22
    context_sure: float = 0.7
    forget_s: float = 120.0
    motion: bool = True
    shift_sigma_px: float = 1.5
    steady_compass: bool = True
    compass_memory_s: float = 600.0
    votes: int = 5
    single_frame: bool = False
    single_every: int = 1
    weigh_fits: bool = True

    def __post_init__(self) -> None:
        if self.search_fine_scale is not None:
            check_fine_scale(self.search_fine_scale)
        if not self.compass_memory_s > 0:
            raise QueryError(f"compass_memory_s must be positive (s), got {self.compass_memory_s}")
        if not 0.0 < self.miss_decay <= 1.0:  # above 1 a place searched and not found would gain
            raise QueryError(f"miss_decay must lie in (0, 1] (1: no fading), got {self.miss_decay}")


@dataclass
class FrameTrack:
    """One frame of a tracked flight: the track's position (None unless tracking), what was done
    (``search``: full, ``near``: around the prediction, ``coast``: no map under it), whether its
    answer was taken as a fix, and the truth and errors when known."""

    frame: int
    image: str
    time_s: float
    state: str  # "lost" (no hypothesis), "tentative" (hypotheses, none confirmed), "tracking"
    mode: str  # "search", "near", "coast"
    fix: bool  # the frame's answer updated the track
    lon: float | None  # the track's position (tracking frames only)
    lat: float | None
    sigma_m: float | None  # its standard deviation, the larger axis (m)
    district: str | None
    confidence: float | None  # the frame's answer's
    heading_deg: float | None  # the heading the frame was searched at (or estimated)
    seconds: float
    answer_lon: float | None = None  # the frame's own answer (before fusion)
    answer_lat: float | None = None
    radius95_m: float | None = None  # the 95 % radius of the track's position (m)
    motion: bool = False  # whether the motion from the previous frame was measured
    motion_ms: float | None = None  # its cost
    hypotheses: int = 0  # hypotheses held after this frame (tentative)
    single: bool = False  # whether this frame was also searched on its own (single_frame)
    single_lon: float | None = None  # that search's answer
    single_lat: float | None = None
    single_district: str | None = None
    single_confidence: float | None = None
    true_lon: float | None = None
    true_lat: float | None = None
    true_district: str | None = None
    outside: bool = False  # the truth lies off the area where the maps can localize a frame
    error_m: float | None = None  # the track's position to the truth (geodesic m)
    answer_error_m: float | None = None  # the frame's answer to the truth
    single_error_m: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class _Filter:
    """Kalman filter, state (x, y, vx, vy) in metres and m/s, moved by the measured motion
    (:meth:`move`) or its velocity (:meth:`predict`)."""

    def __init__(self, xy: np.ndarray, v: np.ndarray, sigma_m: float, sigma_v: float) -> None:
        self.x = np.array([xy[0], xy[1], v[0], v[1]], np.float64)
        self.p = np.diag([sigma_m ** 2, sigma_m ** 2, sigma_v ** 2, sigma_v ** 2])
        self.recent: deque[tuple[np.ndarray, float]] = deque(maxlen=4)  # the last motions' (m/s, dt)

    def predict(self, dt: float, accel: float) -> None:
        """Move on the velocity alone for ``dt`` seconds (:func:`localize.gnss.constant_velocity`)."""
        f, q = constant_velocity(dt, accel)
        self.x = f @ self.x
        self.p = f @ self.p @ f.T + q
        self.recent.clear()  # no motion measured: the next ones start afresh

    def move(self, motion: Motion, dt: float, accel: float) -> None:
        """Move by a measured motion over ``dt`` seconds: the position by its vector, with its
        covariance added. The velocity takes the motion's mean velocity as a measurement with
        the motion's covariance, and changes between motions by the drone's unmodelled
        acceleration ``accel`` (m/s^2) or the acceleration the last motions show
        (:meth:`manoeuvre_mps2`), whichever is more: one motion is the difference of two frames'
        jitter (a gimbal's tilt of 0.5 degrees moves a frame's ground 2-3 m at 333 m), so alone
        it is metres a second off, where consecutive ones cancel; in a turn the velocity follows."""
        self.x[:2] += motion.vector
        self.p[:2, :2] += motion.cov_m2
        if dt <= 0:
            return
        u = motion.vector / dt  # the motion's mean velocity (m/s)
        self.recent.append((u, dt))
        q = max(accel, self.manoeuvre_mps2())
        pv = self.p[2:, 2:] + (q * dt) ** 2 * np.eye(2)
        k = pv @ np.linalg.inv(pv + motion.cov_m2 / dt ** 2)
        self.x[2:] += k @ (u - self.x[2:])
        self.p[2:, 2:] = (np.eye(2) - k) @ pv
        self.p[:2, 2:] = self.p[2:, :2] = 0.0

    def turn_mps2(self, turn_rad: float, dt: float) -> float:
        """The acceleration (m/s^2) of the velocity turned by ``turn_rad`` over ``dt`` seconds: the
        speed times the turn rate (0 for ``dt`` <= 0). A drone that flies where it points turns its
        velocity with its heading; the velocity the motions measure lags such a turn."""
        return float(np.hypot(*self.x[2:])) * abs(turn_rad) / dt if dt > 0 else 0.0

    def manoeuvre_mps2(self) -> float:
        """The acceleration the last four motions show (m/s^2; 0 with fewer): the change between
        the mean velocity of the last two and of the two before, over the time between them
        (a pair's mean cancels most of the frames' jitter)."""
        if len(self.recent) < 4:
            return 0.0
        (u0, t0), (u1, t1), (u2, t2), (u3, t3) = self.recent
        return float(np.hypot(*((u2 + u3) - (u0 + u1)) / 2) / ((t0 + t1 + t2 + t3) / 2))

    @property
    def sigma_m(self) -> float:
        """The position's standard deviation along its larger axis (m)."""
        return float(math.sqrt(max(np.linalg.eigvalsh(self.p[:2, :2]))))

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


@dataclass
class _Hypothesis:
    """Where the drone may be: a filter, the score of the answers that agreed with it, and when
    the last did."""

    filter: _Filter
    score: float
    last_s: float
    last: Candidate


#: A fix's position error in the motion's calibration (m): answers on the same ground share errors
#: of about 10 m, so fixes along a short stretch say little about the motion's turn and scale.
CALIBRATION_FIX_M = 10.0
#: The motion's scale error before it is calibrated (the altimeter's bias, as a fraction).
SCALE_SIGMA = 0.06
#: The motion's heading (degrees) and scale errors however well calibrated: the compass bias
#: wanders faster than the fixes can follow, and they share their errors.
LEAST_TURN_DEG, LEAST_SCALE = 5.0, 0.04
#: The calibration's scale error under which the searches take its scale (:attr:`Tracker.altitude_scale`).
#: A search at the wrong scale answers off (NAIP seed 4, searched 3.7% over the truth: its near
#: answers 8.6 m off at the median, 4.1 m at the altimeter's reading, 1.6% under), and its answers,
#: as fixes, hold the calibration where it is: taken at any error, the calibration's scale kept
#: NAIP seed 1 3-5% over the truth for a dozen frames, its answers 14-23 m off.
SEARCH_SCALE_SIGMA = 0.02
#: A quadrant fit's standard error is taken this many times larger: consecutive fixes over the
#: same ground share their fits' errors (lag-1 correlation 0.2-0.9 on the 13 flights), and the
#: four quadrants' misses understate them (by 0.9-1.2 times).
FIT_INFLATION = 2.5
#: How fast the compass bias left after steadying wanders (degrees^2 a second): with a coarse
#: map's fits (NAIP's: 3 degrees each, inflated) a fix then moves the bias by 0.28 of its
#: difference, as the fixed share of 0.3 that it replaces did.
COMPASS_WANDER_DEG2_S = 1.0
#: Squared Mahalanobis distance a fix may lie from the prediction (99.9 % of a 2-D normal).
GATE = 13.8


def answer_weights(answers: list[Candidate], best: Candidate | None, tie_confidence: float) -> list[float]:
    """What each of a lost frame's counted ``answers`` scores for the hypothesis it agrees with:
    the frame's ``best`` answer its confidence, another half its confidence times the doubt in the
    best one (one less its confidence: the drone is in one place, so a frame sure of one place says
    little for another); nothing at all when the two most confident lie within ``tie_confidence``
    (a street grid answers alike in many places: its answers keep their hypotheses, unscored)."""
    sure = sorted((float(c.confidence) for c in answers), reverse=True)
    if len(sure) > 1 and sure[0] - sure[1] < tie_confidence:
        return [0.0] * len(answers)
    doubt = 1.0 - float(best.confidence or 0.0) if best is not None else 1.0
    return [float(c.confidence) * (1.0 if c is best else 0.5 * doubt) for c in answers]


def fade_missed(hypotheses: list[_Hypothesis], answered: set[int], districts: list[str], decay: float) -> None:
    """Multiply by ``decay`` the score of every hypothesis not in ``answered`` (indices) whose
    district (its last answer's) is among the ``districts`` a frame searched: the frame looked
    there and was sure of other places."""
    for k, h in enumerate(hypotheses):
        if k not in answered and h.last.district in districts:
            h.score *= decay


def _merged(hypotheses: list[_Hypothesis]) -> list[_Hypothesis]:
    """Hypotheses (best first) whose positions gate each other are one place, not rivals: each
    is taken into the first better one it gates with (its position a fix of that filter, its
    last answer kept if later). The score kept is the better one's: the same frames may have
    scored both (a frame's best answer one, its second the other)."""
    kept: list[_Hypothesis] = []
    for h in hypotheses:
        for k in kept:
            d = h.filter.x[:2] - k.filter.x[:2]
            if float(d @ np.linalg.solve(k.filter.p[:2, :2] + h.filter.p[:2, :2], d)) <= GATE:
                k.filter.update(h.filter.x[:2], h.filter.sigma_m)
                if h.last_s > k.last_s:
                    k.last_s, k.last = h.last_s, h.last
                break
        else:
            kept.append(h)
    return kept


class Tracker:
    """Tracks a flight's frames against a :class:`~localize.locate.Locator`'s district stores
    (refinement on); see the module's docstring."""

    def __init__(self, locator: Locator | Callable[[float], Locator], options: TrackOptions | None = None) -> None:
        #: picks each frame's locator by its footprint (ground metres across), when given one
        self.choose = None if isinstance(locator, Locator) else locator
        self.loc: Locator | None = locator if self.choose is None else None
        if self.loc is not None and not self.loc.refine:
            raise QueryError("tracking needs refinement: give VGG16 stores with refinement cells")
        self.opt = options or TrackOptions()
        self._proj: Transformer | None = None
        self._inv: Transformer | None = None
        self.track: _Filter | None = None
        self.hypotheses: list[_Hypothesis] = []
        self.compass_bias = 0.0  # degrees: steadied compass reading minus the estimated heading
        self.compass = SteadyCompass(self.opt.compass_memory_s)  # see steady_compass
        self.heading_fixes = 0  # fixes the compass bias was learnt from
        self.bias_var = self.opt.heading_tolerance_deg ** 2  # the compass bias's variance (degrees^2)
        self.bias_time: float | None = None  # when it was last learnt (s)
        self.last_time: float | None = None
        self.last_heading: float | None = None  # the compass's reading at the last frame (degrees)
        self.turn = (0.0, 0.0)  # the compass's turn over the last interval (radians, seconds)
        self.misses = self.contradictions = 0
        self.probation = 0  # fixes a new track still needs before it reports positions
        self.track_fixes = 0  # fixes since the track was confirmed
        self.coast_m = 0.0  # metres flown since the track's last fix
        self.last_known: tuple[float, np.ndarray, float] | None = None  # (time, xy, sigma) of a lost track
        self.votes: deque[np.ndarray] = deque(maxlen=self.opt.votes)
        self.searched: set[str] = set()  # districts searched whole since the track was lost
        self.cycle: set[str] = set()  # those searched in the current turn (see search_districts)
        self.motion = MotionEstimator(self.opt.shift_sigma_px, align=self.opt.steady_compass)
        self.correction = complex(1.0, 0.0)  # turns and scales the measured motion (see _calibrate)
        # the correction's standard errors: turn (radians), scale (fraction)
        self.correction_sigma = (math.radians(self.opt.heading_tolerance_deg), SCALE_SIGMA)
        self.odometry = complex(0.0, 0.0)  # the motion summed since the start, uncorrected (m east + i north)
        self.odometry_pairs: deque[tuple[complex, complex]] = deque(maxlen=60)
        #: why searches could not run (the frame too small for a store's window ...), and how often
        self.refusals: Counter[str] = Counter()

    @property
    def altitude_scale(self) -> float:
        """The true GSD over the altimeter's, as the searches take it: the motion calibration's scale
        (:meth:`_calibrate`: the fixes against the motion summed between them) once its standard
        error is under :data:`SEARCH_SCALE_SIGMA`, else 1 (the altimeter as it reads). Not each
        fix's own scale: its quadrant fit (:meth:`localize.search.DistrictSearch.turn`) spans half
        a window (40 px on NAIP's 5 m map, 2.5% a pixel), and consecutive frames over the same
        ground share its error. (Taken by their standard errors, the sharp fits of the synthetic
        city and Joplin set it within 0.3% at once, and changed the tracks' medians by 0.1 m
        at most, either way: docs/experiments.md.)"""
        c = self.correction
        return float(abs(c)) if self.correction_sigma[1] <= SEARCH_SCALE_SIGMA else 1.0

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
    def _vote(self, image: np.ndarray, gsd_m: float, heading_deg: float | None) -> list[str]:
        """The districts with a store, best first by the votes with this frame's (its north-up
        view, :meth:`~localize.classifier.DistrictClassifier.predict_view`); in the stores' order
        without a classifier (or any vote: a frame too small to classify adds none)."""
        clf = self.loc.classifier
        if clf is None:
            return list(self.loc.stores)
        try:
            p = clf.predict_view(image, gsd_m, heading_deg, self.loc.classifier_backbone)
        except QueryError as exc:
            self.refusals[str(exc)] += 1
        else:
            self.votes.append(np.log(np.clip(p, 1e-4, 1.0)))
        return self._ranked() or list(self.loc.stores)

    def _turn(self, ranked: list[str]) -> list[str]:
        """The districts a lost frame searches (``search_districts`` of them): the leading
        hypothesis's, then the best by the votes of those not yet searched in this turn (a new
        turn when none is left)."""
        lead = self.hypotheses[0].last.district if self.hypotheses else None
        first = [lead] if lead in ranked else []
        left = [d for d in ranked if d not in self.cycle and d not in first]
        if not left:
            self.cycle.clear()
            left = [d for d in ranked if d not in first]
        chosen = (first + left)[:self.opt.search_districts]
        self.cycle.update(chosen)
        return chosen

    def _ranked(self) -> list[str]:
        """The districts with a store, best first by the summed votes (none before any vote)."""
        clf = self.loc.classifier
        if clf is None or not self.votes:
            return []
        total = np.sum(self.votes, axis=0)
        return [clf.classes[int(k)] for k in np.argsort(-total) if clf.classes[int(k)] in self.loc.stores]

    def _voted(self) -> str | None:
        return next(iter(self._ranked()), None)

    def _pick(self, footprint_m: float) -> bool:
        """Take the locator for a frame covering ``footprint_m`` metres (with a chooser); True when
        none fits it (the reason counted in :attr:`refusals`)."""
        if self.choose is None:
            return False
        try:
            loc = self.choose(footprint_m)
        except QueryError as exc:
            self.refusals[str(exc)] += 1
            return True
        if not loc.refine:
            raise QueryError("tracking needs refinement: give VGG16 stores with refinement cells")
        self.loc = loc
        return False

    def search(self, image: np.ndarray, gsd_m: float, heading_deg: float | None, districts: list[str]) -> list[Candidate]:
        """A full search of the frame over ``districts``: its refined answers, best first (a
        district the frame is too small for is skipped)."""
        found: list[Candidate] = []
        tol = self.opt.heading_tolerance_deg if heading_deg is not None else 0.0
        shared: dict = {}  # the frame's network maps, one pass for every district alike
        for d in districts:
            try:
                found += self.loc.locate(image, gsd_m, heading_deg, heading_tolerance_deg=tol, districts=[d],
                                         fine_scale=self.opt.search_fine_scale, shared=shared)
            except QueryError as exc:
                self.refusals[str(exc)] += 1
        return sorted((c for c in self.loc.one_per_place(found) if c.refined), key=lambda c: -c.support)

    # -- one frame -----------------------------------------------------------------------------
    def _turn_rad(self, heading_deg: float | None) -> float:
        """The compass's turn since the last frame (radians, signed; 0 when either reading is
        unknown); the reading is kept for the next frame."""
        last, self.last_heading = self.last_heading, heading_deg
        if last is None or heading_deg is None:
            return 0.0
        return math.radians((heading_deg - last + 180.0) % 360.0 - 180.0)

    def _accel_mps2(self, f: _Filter) -> float:
        """The acceleration a filter's velocity may have had over the last interval (m/s^2): the
        unmodelled ``accel_mps2``, or more where the compass turned (:meth:`_Filter.turn_mps2`)."""
        return max(self.opt.accel_mps2, f.turn_mps2(*self.turn))

    def _motion(self, image: np.ndarray, heading_deg: float | None, gsd_m: float) -> Motion | None:
        """The motion from the last frame, turned and scaled by the calibration (:meth:`_calibrate`),
        with the calibration's errors as its heading and scale errors (at least LEAST_TURN_DEG and
        LEAST_SCALE)."""
        c = self.correction
        turn, scale = self.correction_sigma
        sigmas = (max(LEAST_TURN_DEG, math.degrees(turn)), max(LEAST_SCALE, scale))
        turn = math.degrees(np.angle(c))
        heading = None if heading_deg is None else (heading_deg - turn) % 360.0
        # the correction taken off the compass's own reading: the calibration's turn, less the
        # steadying's offset (each frame's view is then compared at the same correction)
        m = self.motion.step(image, heading, gsd_m * abs(c), *sigmas, turn_deg=turn - self.compass.offset_deg)
        if m is None:
            self.odometry_pairs.clear()  # the odometry has a gap: start the pairs again
        else:
            v = complex(m.east_m, m.north_m) / c  # as the uncorrected compass and altimeter measure it
            self.odometry += v
        return m

    def _calibrate(self, answer: Candidate) -> None:
        """Learn how the compass turns and the altimeter scales the motion: a fix's position beside
        the odometry summed to its frame; the turn and scale that best map the odometry onto the
        fixes (about their means), one complex number 1 + scale + i turn, least squares with each
        fix CALIBRATION_FIX_M off and a prior of no turn within the compass tolerance and no scale
        within SCALE_SIGMA (so fixes along a short stretch move it little); kept within +-20
        degrees and a scale of 0.8-1.25."""
        z = self._xy(answer.lon, answer.lat)
        self.odometry_pairs.append((self.odometry, complex(z[0], z[1])))
        if len(self.odometry_pairs) < 5:
            return
        o, x = (np.array(v) for v in zip(*self.odometry_pairs))
        do, dx = o - o.mean(), x - x.mean()
        # the data's precision is the same for both parts (a complex product turns and scales alike)
        data = float(np.sum(np.abs(do) ** 2)) / CALIBRATION_FIX_M ** 2
        fit = complex(np.sum(np.conj(do) * dx)) / CALIBRATION_FIX_M ** 2
        turn_p, scale_p = math.radians(self.opt.heading_tolerance_deg) ** -2, SCALE_SIGMA ** -2
        c = complex((fit.real + scale_p) / (data + scale_p), fit.imag / (data + turn_p))
        if abs(math.degrees(np.angle(c))) <= 20 and 0.8 <= abs(c) <= 1.25:
            self.correction = c
            self.correction_sigma = ((data + turn_p) ** -0.5, (data + scale_p) ** -0.5)

    def step(self, image: np.ndarray, time_s: float, heading_deg: float | None, altitude_m: float, fov_deg: float,
             frame: int = 0, name: str = "", pitch_deg: float = 0.0, roll_deg: float = 0.0) -> FrameTrack:
        """Track one frame (RGB (H, W, 3) uint8) from its readings: compass ``heading`` (degrees,
        None if unknown), ``altitude_m`` above the ground, horizontal ``fov_deg``, and the
        camera's pitch and roll off nadir (degrees, :mod:`localize.perspective`): a tilted frame
        is warped to its nadir view first; one more than 30 degrees off is not searched."""
        t0 = time.perf_counter()
        opt = self.opt
        gsd_m = gsd_from_camera(altitude_m, fov_deg, image.shape[1])
        dt = 0.0 if self.last_time is None else time_s - self.last_time
        self.last_time = time_s
        if heading_deg is not None and opt.steady_compass:
            heading_deg = self.compass.read(heading_deg, dt)
        tilted = False
        try:
            image = nadir_view(image, fov_deg, pitch_deg, roll_deg)
        except OffNadir:
            self.refusals[f"frames more than {MAX_OFF_NADIR_DEG:.0f} degrees off nadir"] += 1
            self.motion.reset()  # the next frame's motion would span this one's interval too
            tilted = True
        motion, motion_ms = None, None
        if opt.motion and not tilted:
            t1 = time.perf_counter()
            motion = self._motion(image, heading_deg, gsd_m)
            motion_ms = 1000 * (time.perf_counter() - t1)
            if motion is not None and motion.rotation_deg is not None:  # measured only when steadying
                # the reading was off by this much more than the last frame's: take it off
                self.compass.rotated(motion.rotation_deg)
                heading_deg = (heading_deg - motion.rotation_deg) % 360.0
        unsearchable = tilted or self._pick(gsd_m * image.shape[1])
        self.turn = (self._turn_rad(heading_deg), dt)
        for f in [self.track] + [h.filter for h in self.hypotheses]:
            if f is None:
                continue
            accel = self._accel_mps2(f)
            if motion is not None:
                f.move(motion, dt, accel)
            else:
                f.predict(dt, accel)
        if self.track is not None:  # coasting since its last fix: the drift adds up (see drift_deg)
            k = math.tan(math.radians(opt.drift_deg))
            before = self.coast_m
            self.coast_m += float(np.hypot(*motion.vector)) if motion is not None else float(
                np.hypot(*self.track.x[2:])) * dt
            self.track.p[:2, :2] += np.eye(2) * k ** 2 * (self.coast_m ** 2 - before ** 2)
        self.hypotheses = [h for h in self.hypotheses if time_s - h.last_s <= opt.hypothesis_s
                           and h.filter.sigma_m <= 4 * opt.lost_sigma_m]
        if unsearchable:  # no store fits this frame: the filters moved, nothing is searched
            mode, fix, answer = "coast", False, None
        elif self.track is not None:
            mode, fix, answer = self._tracking_step(image, gsd_m, heading_deg, time_s)
        else:
            mode, fix, answer = self._lost_step(image, gsd_m, heading_deg, time_s)
        # lost when too unsure even after this frame's search (frames far apart, as when the loop
        # skips frames it cannot keep up with, move it far before the search can fix it)
        if self.track is not None and self.track.sigma_m > opt.lost_sigma_m:
            self._drop(time_s, None)
        out = FrameTrack(
            frame=frame, image=name, time_s=time_s, state="lost", mode=mode, fix=fix, lon=None, lat=None,
            sigma_m=None, district=None, confidence=None if answer is None else answer.confidence,
            heading_deg=None if answer is None else answer.heading_deg, seconds=0.0,
            answer_lon=None if answer is None else answer.lon, answer_lat=None if answer is None else answer.lat,
            motion=motion is not None, motion_ms=motion_ms, hypotheses=len(self.hypotheses))
        if self.track is not None and not self.probation:
            out.state = "tracking"
            out.lon, out.lat = self._lonlat(self.track.x[:2])
            out.sigma_m = math.hypot(self.track.sigma_m, opt.shared_sigma_m)
            out.radius95_m = RADIUS95 * out.sigma_m
            out.district = self.district_at(out.lon, out.lat)
        else:
            out.state = "tentative" if self.hypotheses or self.track is not None else "lost"
            out.fix = False  # a track on probation takes answers, but vouches for none yet
            # a confident answer names its district; else the classifier's votes
            out.district = ((self.district_at(answer.lon, answer.lat) or answer.district) if self._counts(answer)
                            else None if self.loc is None else self._voted())
        out.seconds = time.perf_counter() - t0
        return out

    def warm_up(self, image: np.ndarray, heading_deg: float | None, altitude_m: float, fov_deg: float,
                pitch_deg: float = 0.0, roll_deg: float = 0.0) -> None:
        """Track one frame with a throwaway tracker that shares this one's locators, leaving this
        one as it was: a process's first search opens the stores and maps and makes the network's
        first passes (NAIP in the loop: 1.7-2.0 s, where the next lost frames take 0.9-1.1 s),
        which in real time would drop the frames that come meanwhile."""
        Tracker(self.choose or self.loc, self.opt).step(image, 0.0, heading_deg, altitude_m, fov_deg,
                                                         pitch_deg=pitch_deg, roll_deg=roll_deg)

    def state(self, time_s: float, frame: int = -1, confidence: float | None = None) -> TrackState:
        """The filter after the frame at ``time_s`` as :class:`~localize.gnss.TrackState`: a fix
        only for a confirmed track past its probation (what a tracking frame reports)."""
        if self.track is None or self.probation:
            return TrackState(time_s, False, frame=frame, confidence=confidence)
        lon, lat = self._lonlat(self.track.x[:2])
        # the plane's axes are east and north at its centre; over a flight's few km they turn by
        # well under a degree, so its velocity is taken as east and north where the drone is
        return TrackState(time_s, True, lon, lat, float(self.track.x[2]), float(self.track.x[3]),
                          tuple(tuple(float(v) for v in row) for row in self.track.p), self.opt.shared_sigma_m,
                          self._accel_mps2(self.track), frame, confidence)

    def _tracking_step(self, image: np.ndarray, gsd_m: float, heading_deg: float | None,
                       time_s: float) -> tuple[str, bool, Candidate | None]:
        """A frame while the track holds: searched near its prediction ("near") when a store
        covers it, else the track coasts ("coast"); returns (mode, fix, answer)."""
        opt = self.opt
        lon, lat = self._lonlat(self.track.x[:2])
        # no window about the prediction on any map: one cut off the frame's centre may still fit
        # (:meth:`localize.search.DistrictSearch.near`), on the map that holds the prediction
        edge = (district := self.loc.covering(lon, lat)) is None
        district = district or self.loc.district_of(lon, lat)
        if district is None:
            return "coast", False, None
        radius = min(3 * self.track.sigma_m + 10.0, opt.max_search_m)
        answer, fix = None, False
        if heading_deg is not None:  # the near search turns the image by its heading: none, no search
            h = heading_deg - self.compass_bias
            # before the compass bias is learnt (a new track on probation, the first fixes) an
            # answer too unsure for a fix may come from a heading a few degrees off: the turns
            # either side are tried too (later they would only add chances of a wrong fix)
            unsure = bool(opt.near_turn_deg) and (self.probation or self.heading_fixes < opt.near_turn_fixes)
            for turn in (0.0, -opt.near_turn_deg, opt.near_turn_deg) if unsure else (0.0,):
                if turn and self._counts(answer, opt.fix_confidence):
                    break
                try:
                    a = self.loc.near(image, gsd_m * self.altitude_scale, (h + turn) % 360.0, district, lon, lat,
                                      radius)
                except QueryError as exc:  # the image cannot hold the store's window at this heading
                    self.refusals[str(exc)] += 1
                    continue
                if a is not None and (answer is None or (a.confidence or 0.0) > (answer.confidence or 0.0)):
                    answer = a
        if edge and answer is None:  # nothing of the frame fits the map there
            return "coast", False, None
        if self._counts(answer, opt.fix_confidence):
            z = self._xy(answer.lon, answer.lat)
            sigma = self.answer_sigma_m(answer)
            if self.track.gate(z, sigma) <= GATE and not self._out_of_context(image, gsd_m, answer):
                self.track.update(z, sigma)
                fix = True
                if not self.probation:  # the biases are learnt from a track that has shown itself
                    self._learn(answer, heading_deg, time_s)
                    self._calibrate(answer)
        contradicted = not fix and self._counts(answer)
        self.misses = 0 if fix else self.misses + 1
        self.contradictions = self.contradictions + 1 if contradicted else 0
        self.track_fixes += fix
        if fix:
            self.coast_m = 0.0
        if self.probation:  # a new track must show itself soon, and never be contradicted
            self.probation -= fix
            if contradicted or self.misses > opt.probation_fixes:
                self._drop(time_s, answer)
        elif self.misses >= opt.max_misses or self.contradictions >= opt.max_contradictions:
            self._drop(time_s, answer)
        return "near", fix, answer

    def _lost_step(self, image: np.ndarray, gsd_m: float, heading_deg: float | None,
                   time_s: float) -> tuple[str, bool, Candidate | None]:
        """A frame with no track ("search"): the districts of this turn searched whole (see
        ``search_districts``); each confident answer agrees with a hypothesis or starts one; a
        hypothesis enough answers agree with becomes the track, on probation. Returns (mode,
        fix, answer)."""
        opt = self.opt
        districts = self._turn(self._vote(image, gsd_m, heading_deg))
        found = self.search(image, gsd_m * self.altitude_scale, heading_deg, districts)
        self.searched.update(districts)  # tried: one the frame is too small for would block every confirmation
        answer = found[0] if found else None
        taken: set[int] = set()
        counted = [c for c in found if self._counts(c)][:opt.candidates]
        for c, weight in zip(counted, answer_weights(counted, answer, opt.tie_confidence)):
            z = self._xy(c.lon, c.lat)
            if not self._reachable(z, time_s):
                continue
            sigma = self.answer_sigma_m(c)
            fits = [(h.filter.gate(z, sigma), k) for k, h in enumerate(self.hypotheses) if k not in taken]
            g, k = min(fits, default=(math.inf, -1))
            if g <= GATE:
                h = self.hypotheses[k]
                h.filter.update(z, sigma)
                h.score, h.last_s, h.last = h.score + weight, time_s, c
                taken.add(k)
            else:  # its velocity is unknown (the motion moves it)
                f = _Filter(z, np.zeros(2), sigma, opt.max_speed_mps / 2)
                self.hypotheses.append(_Hypothesis(f, weight, time_s, c))
                taken.add(len(self.hypotheses) - 1)
        if counted:
            fade_missed(self.hypotheses, taken, districts, opt.miss_decay)
        self.hypotheses = _merged(sorted(self.hypotheses, key=lambda h: (-h.score, -h.last_s)))[:opt.hypotheses]
        if not self.hypotheses:
            return "search", False, answer
        best, rival = self.hypotheses[0], max((h.score for h in self.hypotheses[1:]), default=0.0)
        whole = self.searched >= set(self.loc.stores)  # no district left that might hold a better place
        if (whole and best.score >= opt.confirm_score and best.score - rival >= opt.confirm_margin
                and best.last_s == time_s):
            self.track, self.misses, self.contradictions = best.filter, 0, 0
            self.probation, self.track_fixes, self.coast_m = opt.probation_fixes, 0, 0.0
            self.hypotheses = []
            return "search", False, best.last
        return "search", False, answer

    def _out_of_context(self, image: np.ndarray, gsd_m: float, answer: Candidate) -> bool:
        """Whether an unsure near answer's ground beyond the window disagrees with the map about it
        (see ``context_fix``); False when not asked, or when the frame reaches too little past
        the window for a context."""
        opt = self.opt
        if opt.context_fix is None or (answer.confidence or 0.0) >= opt.context_sure or answer.heading_deg is None:
            return False
        s = self.loc.search(self.loc.stores[answer.district], image, gsd_m * self.altitude_scale,
                            [Pose(answer.heading_deg % 360.0)])
        c = replace(answer)
        s.context([c])
        return c.context is not None and c.context < opt.context_fix

    def answer_sigma_m(self, answer: Candidate) -> float:
        """An answer's standard error (m): ``fix_sigma_m`` at confidence 1, growing as the
        confidence falls (ten times at 0; a less confident answer misses by more)."""
        return self.opt.fix_sigma_m * (1.0 + 9.0 * (1.0 - float(answer.confidence or 0.0)))

    def _drop(self, time_s: float, answer: Candidate | None) -> None:
        """Lose the track. One that held (``established_fixes`` fixes) bounds where the drone can
        be found again (:meth:`_reachable`) and stays as a hypothesis that answers may confirm
        again; one that failed its probation is forgotten."""
        if self.track is not None and not self.probation:
            if self.track_fixes >= self.opt.established_fixes:
                self.last_known = (time_s, self.track.x[:2].copy(), self.track.sigma_m)
            if answer is not None:
                self.hypotheses.append(_Hypothesis(self.track, 1.0, time_s, answer))
        self.track, self.misses, self.contradictions, self.probation = None, 0, 0, 0
        self.searched.clear()

    def _reachable(self, z: np.ndarray, time_s: float) -> bool:
        """Whether a position (local metres) can be reached at the speed limit from where a
        lost track was (always, with no such track, or after ``forget_s``)."""
        if self.last_known is None:
            return True
        t, xy, sigma = self.last_known
        if time_s - t > self.opt.forget_s:
            self.last_known = None
            return True
        return float(np.linalg.norm(z - xy)) <= self.opt.max_speed_mps * (time_s - t) + 3 * sigma + 50.0

    def _counts(self, answer: Candidate | None, min_confidence: float | None = None) -> bool:
        """Whether an answer counts: at least ``min_confidence`` confident (default the options'),
        and not on the edge of where its map's windows fit."""
        least = self.opt.min_confidence if min_confidence is None else min_confidence
        return (answer is not None and answer.confidence is not None and answer.confidence >= least
                and self.loc.inland(answer))

    def district_at(self, lon: float, lat: float) -> str | None:
        """The district at (lon, lat): the one it lies in (:meth:`localize.locate.Locator.district_of`,
        even where no whole window fits), else whose store covers it, else None."""
        if self.loc is None:
            return None
        return self.loc.district_of(lon, lat) or self.loc.covering(lon, lat)

    def _learn(self, answer: Candidate, heading_deg: float | None, time_s: float) -> None:
        """The compass bias from a fix's estimated heading. With ``weigh_fits``, a scalar Kalman
        filter that wanders by :data:`COMPASS_WANDER_DEG2_S`, each fix weighed by its quadrant
        fit's standard error (:attr:`~localize.search.Candidate.heading_sigma_deg`) times
        :data:`FIT_INFLATION`: a sharp map's fits (the synthetic city, Joplin: 0.16-0.3 degrees)
        set it at once, a coarse one's (NAIP: 1.2 degrees) move it by about 0.3 of their
        difference; an answer without a fit, at a heading tried off the reading
        (``near_turn_deg``), counts with that turn as its error. Else a running mean (0.3 of
        each difference). The altimeter's scale is the motion calibration's (:attr:`altitude_scale`)."""
        if heading_deg is None or answer.heading_deg is None:
            return
        miss = (heading_deg - answer.heading_deg - self.compass_bias + 180) % 360 - 180  # reading less heading, less the bias
        if not self.opt.weigh_fits:
            self.compass_bias += 0.3 * miss
        elif answer.heading_sigma_deg is not None or abs(miss) > 1e-6:  # else the search's own heading: no news
            sigma = (FIT_INFLATION * answer.heading_sigma_deg if answer.heading_sigma_deg is not None
                     else self.opt.near_turn_deg)
            var = self.bias_var + COMPASS_WANDER_DEG2_S * (0.0 if self.bias_time is None else
                                                           max(time_s - self.bias_time, 0.0))
            gain = var / (var + sigma ** 2)
            self.compass_bias += gain * miss
            self.bias_var, self.bias_time = (1 - gain) * var, time_s
        self.heading_fixes += 1


class SingleFrames:
    """Localizes every ``single_every``-th frame on its own too (a full search over the two districts
    the classifier votes for), to report beside the track: ``single(frame_track, footage_frame)``."""

    def __init__(self, locator: Locator | Callable[[float], Locator], options: TrackOptions) -> None:
        # a frame on its own is searched as dus locate searches it
        self.solo = Tracker(locator, TrackOptions(**{**asdict(options), "votes": 1, "search_fine_scale": None}))
        self.every = max(1, options.single_every)

    def __call__(self, ft: FrameTrack, fr) -> None:
        if fr.index % self.every:
            return
        ft.single = True
        gsd_m = gsd_from_camera(fr.altitude_m, fr.fov_deg, fr.image.shape[1])
        skip = self.solo._pick(gsd_m * fr.image.shape[1])
        districts = [] if skip else self.solo._vote(fr.image, gsd_m, fr.heading_deg)[:2]
        c = next(iter(self.solo.search(fr.image, gsd_m, fr.heading_deg, districts)), None)
        if c is not None:
            ft.single_lon, ft.single_lat = c.lon, c.lat
            ft.single_district = self.solo.district_at(c.lon, c.lat) or c.district
            ft.single_confidence = c.confidence


def add_truth(ft: FrameTrack, pose) -> None:
    """Put a frame's true pose (:class:`localize.flight.FramePose`) and its errors (geodesic m) on it."""
    ft.true_lon, ft.true_lat, ft.true_district = pose.lon, pose.lat, pose.district
    ft.outside = pose.outside
    for attr, lon, lat in (("error_m", ft.lon, ft.lat), ("answer_error_m", ft.answer_lon, ft.answer_lat),
                           ("single_error_m", ft.single_lon, ft.single_lat)):
        if lon is not None:
            setattr(ft, attr, float(geodesic_m(pose.lon, pose.lat, lon, lat)))


#: A position this far from the truth (m) is a wrong fix.
WRONG_M = 50.0


def is_wrong(f: FrameTrack) -> bool:
    """Whether a frame reports a position, or takes a fix whose answer lies, more than
    :data:`WRONG_M` from the truth."""
    return ((f.error_m is not None and f.error_m > WRONG_M)
            or (f.fix and f.answer_error_m is not None and f.answer_error_m > WRONG_M))


@dataclass
class TrackSummary:
    """Figures of a tracked flight (errors in geodesic metres, when the truth is known)."""

    frames: int
    tracked: int  # frames with a position (tracking)
    fixes: int
    converged_at: int | None  # first tracking frame
    district_accuracy: float | None
    error_m: dict[str, float] = field(default_factory=dict)  # of every position from convergence on
    district_accuracy_after: float | None = None  # from convergence on, frames over a map
    wrong: int | None = None  # positions and fixes more than WRONG_M off
    coverage95: float | None = None  # share of positions whose radius95_m holds the truth
    single_error_m: dict[str, float] = field(default_factory=dict)
    single_district_accuracy: float | None = None
    seconds_per_frame: dict[str, float] = field(default_factory=dict)  # by mode, and the motion's

    def to_dict(self) -> dict:
        return asdict(self)


def _figures(errors: list[float]) -> dict[str, float]:
    e = np.asarray([v for v in errors if v is not None], np.float64)
    if not len(e):
        return {}
    return {"n": len(e), "median": float(np.median(e)), "p90": float(np.percentile(e, 90)),
            "p95": float(np.percentile(e, 95)), "max": float(e.max()), "within_10m": float(np.mean(e <= 10)),
            "within_25m": float(np.mean(e <= 25)), "within_50m": float(np.mean(e <= WRONG_M))}


def summarize(frames: list[FrameTrack]) -> TrackSummary:
    """The figures of a tracked flight: district accuracy per frame (the truth's district, or
    none between maps); from the first tracking frame on, the errors of every position (and
    ``tracked_share``, the share of frames from there on that have one); the wrong positions
    and fixes (more than :data:`WRONG_M` off) over the whole flight; the share of positions
    whose 95 % radius holds the truth."""
    start = next((f.frame for f in frames if f.state == "tracking"), None)
    known = [f for f in frames if f.true_lon is not None]
    acc = float(np.mean([f.district == f.true_district for f in known])) if known else None
    after = [f for f in frames if start is not None and f.frame >= start]
    errors: dict = {}
    wrong = coverage = None
    if known:
        errors = _figures([f.error_m for f in after])
        if after:
            errors["tracked_share"] = float(np.mean([f.lon is not None for f in after]))
        wrong = sum(is_wrong(f) for f in known)
        held = [f for f in known if f.error_m is not None and f.radius95_m is not None]
        coverage = float(np.mean([f.error_m <= f.radius95_m for f in held])) if held else None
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
    ms = [f.motion_ms for f in frames if f.motion_ms is not None]
    if ms:
        secs["motion"] = float(np.mean(ms)) / 1000
    over = [f for f in after if f.true_district is not None]
    acc_after = float(np.mean([f.district == f.true_district for f in over])) if over else None
    return TrackSummary(len(frames), sum(f.lon is not None for f in frames), sum(f.fix for f in frames), start, acc,
                        errors, acc_after, wrong, coverage, single, sacc, secs)
