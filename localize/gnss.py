"""The track as a GNSS receiver would report it: a fix at any moment, predicted from the filter.

:class:`TrackState` is the tracker's filter after a frame (:meth:`localize.track.Tracker.state`):
its position, velocity and covariance in a local metric plane. :meth:`TrackState.fix_at`
predicts it to any later moment, with the covariance growing as the filter's model says
(constant velocity, the drone's unmodelled acceleration), and returns a :class:`GnssFix`: what
a GPS receiver would send then. Only a confirmed track that has passed its probation gives a
fix; any other state is *no fix* (``fix_type`` 0, no position), never a stale or look-alike
position.

Accuracy: ``horiz_accuracy_m`` is the 95 % radius of the position (2.45 standard deviations of
the larger axis, with the error consecutive answers share); ``hdop`` is the standard deviation
over :data:`HDOP_UERE_M`, the range error a standalone GNSS receiver's DOP is commonly scaled
by, so an autopilot's HDOP gate sees a number of the usual size.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import asdict, dataclass

import numpy as np

from geotiles.geodesy import GEOD

#: The 95 % radius of a circular 2-D normal, in standard deviations (sqrt of chi2(2, 0.95)).
RADIUS95 = 2.4477
#: Metres of position error per unit of HDOP (see the module's docstring).
HDOP_UERE_M = 3.0
#: Satellites reported with a fix. Autopilots gate on a count (ArduPilot arms from 6); a visual
#: fix has none, so this is a constant that says "usable", and 0 while there is no fix.
FIX_SATELLITES = 10
#: GPS time's start (1980-01-06 UTC) and its offset from UTC (leap seconds since then).
GPS_EPOCH = dt.datetime(1980, 1, 6, tzinfo=dt.timezone.utc)
GPS_LEAP_S = 18
#: MAVLink's GPS_FIX_TYPE: no fix, 2-D, 3-D.
NO_FIX, FIX_2D, FIX_3D = 0, 2, 3


def constant_velocity(dt_s: float, accel_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """The constant-velocity model over ``dt_s`` seconds of a state (x, y, vx, vy; metres and
    m/s): its transition (4 x 4) and the process noise (4 x 4) of an unmodelled acceleration
    of ``accel_mps2`` (m/s^2, one standard deviation), white over the interval. The tracker's
    filter (:class:`localize.track.Tracker`) predicts with it between frames, and
    :meth:`TrackState.fix_at` between messages."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt_s
    g = np.array([[dt_s * dt_s / 2, 0], [0, dt_s * dt_s / 2], [dt_s, 0], [0, dt_s]])
    return f, accel_mps2 ** 2 * g @ g.T


@dataclass(frozen=True)
class TrackState:
    """The tracker's filter after a frame: ``time_s`` (the frame's, s of flight), where it was
    (lon, lat, degrees), its velocity (m/s east, north), its covariance (4 x 4, metres and m/s:
    x, y, vx, vy in the plane of the filter), the error answers share (m, added to every
    accuracy), the drone's unmodelled acceleration (m/s^2), and whether it is a fix (a confirmed
    track past its probation). ``frame`` and ``confidence`` are the frame's and its answer's."""

    time_s: float
    tracking: bool
    lon: float | None = None
    lat: float | None = None
    v_east: float = 0.0
    v_north: float = 0.0
    cov: tuple[tuple[float, ...], ...] | None = None
    shared_sigma_m: float = 0.0
    accel_mps2: float = 0.0
    frame: int = -1
    confidence: float | None = None

    def fix_at(self, time_s: float, unix_s: float, alt_amsl_m: float | None = None) -> GnssFix:
        """The fix a receiver would send at ``time_s`` (s of flight, not before the state's)
        stamped ``unix_s`` (UTC seconds): the position moved by the velocity, its covariance
        grown by the filter's model. ``alt_amsl_m`` (above sea level, from the autopilot or the
        telemetry) makes it a 3-D fix; without it, 2-D."""
        if not self.tracking or self.lon is None:
            return GnssFix(unix_s=unix_s, flight_s=time_s, fix_type=NO_FIX, frame=self.frame)
        dt_s = max(0.0, time_s - self.time_s)
        f, q = constant_velocity(dt_s, self.accel_mps2)
        p = f @ np.asarray(self.cov, np.float64) @ f.T + q
        east, north = self.v_east * dt_s, self.v_north * dt_s
        lon, lat = self.lon, self.lat
        if east or north:
            az = math.degrees(math.atan2(east, north))
            lon, lat, _ = GEOD.fwd(self.lon, self.lat, az, math.hypot(east, north))
        sigma = math.hypot(math.sqrt(max(np.linalg.eigvalsh(p[:2, :2]))), self.shared_sigma_m)
        speed = math.hypot(self.v_east, self.v_north)
        speed_sigma = math.sqrt(max(np.linalg.eigvalsh(p[2:, 2:])))
        return GnssFix(unix_s=unix_s, flight_s=time_s, fix_type=FIX_2D if alt_amsl_m is None else FIX_3D,
                       lat=float(lat), lon=float(lon), alt_amsl_m=alt_amsl_m, v_north=self.v_north,
                       v_east=self.v_east, speed_mps=speed,
                       course_deg=math.degrees(math.atan2(self.v_east, self.v_north)) % 360.0,
                       sigma_m=sigma, horiz_accuracy_m=RADIUS95 * sigma, hdop=sigma / HDOP_UERE_M,
                       speed_accuracy_mps=speed_sigma, satellites=FIX_SATELLITES, frame=self.frame)


@dataclass(frozen=True)
class GnssFix:
    """What a GNSS receiver sends at one moment: UTC (``unix_s``) and the flight's time (s), the
    fix type (:data:`NO_FIX`, :data:`FIX_2D`, :data:`FIX_3D`), position (degrees; altitude above
    sea level, m, when known), velocity (m/s north, east; speed, course degrees from north),
    the standard deviation and 95 % radius of the position (m), HDOP, the speed's standard
    deviation (m/s), satellites, and the frame whose state it was predicted from."""

    unix_s: float
    flight_s: float
    fix_type: int
    lat: float | None = None
    lon: float | None = None
    alt_amsl_m: float | None = None
    v_north: float = 0.0
    v_east: float = 0.0
    speed_mps: float = 0.0
    course_deg: float = 0.0
    sigma_m: float | None = None
    horiz_accuracy_m: float | None = None
    hdop: float | None = None
    speed_accuracy_mps: float | None = None
    satellites: int = 0
    frame: int = -1

    @property
    def fix(self) -> bool:
        return self.fix_type >= FIX_2D

    def to_dict(self) -> dict:
        return asdict(self)


def gps_week(unix_s: float) -> tuple[int, int]:
    """GPS week and milliseconds into it of a UTC time (seconds since 1970)."""
    gps_s = unix_s - GPS_EPOCH.timestamp() + GPS_LEAP_S
    week = int(gps_s // (7 * 86400))
    return week, int(round((gps_s - week * 7 * 86400) * 1000))


# -- NMEA 0183 ------------------------------------------------------------------------------

def _angle(value: float, width: int) -> str:
    """Degrees as NMEA's (d)ddmm.mmmmm."""
    value = abs(value)
    d = int(value)
    m = (value - d) * 60
    if round(m, 5) >= 60:
        d, m = d + 1, 0.0
    return f"{d:0{width}d}{m:08.5f}"


def nmea_sentences(fix: GnssFix, talker: str = "GP") -> list[str]:
    """GGA, RMC and VTG sentences (with checksums, no line ends) for a fix; with no fix, GGA's
    quality is 0, RMC's status V and the modes N, and no position is given."""
    import pynmea2

    t = dt.datetime.fromtimestamp(fix.unix_s, dt.timezone.utc)
    hms, date = t.strftime("%H%M%S.") + f"{t.microsecond // 10000:02d}", t.strftime("%d%m%y")
    if fix.fix:
        lat, ns = _angle(fix.lat, 2), "N" if fix.lat >= 0 else "S"
        lon, ew = _angle(fix.lon, 3), "E" if fix.lon >= 0 else "W"
        alt = "" if fix.alt_amsl_m is None else f"{fix.alt_amsl_m:.1f}"
        knots, kmh, course = fix.speed_mps * 3600 / 1852, fix.speed_mps * 3.6, f"{fix.course_deg:.1f}"
        gga = (hms, lat, ns, lon, ew, "1", f"{fix.satellites:02d}", f"{fix.hdop:.1f}", alt, "M" if alt else "",
               "", "", "", "")
        rmc = (hms, "A", lat, ns, lon, ew, f"{knots:.2f}", course, date, "", "", "A")
        vtg = (course, "T", "", "M", f"{knots:.2f}", "N", f"{kmh:.2f}", "K", "A")
    else:
        gga = (hms, "", "", "", "", "0", "00", "", "", "", "", "", "", "")
        rmc = (hms, "V", "", "", "", "", "", "", date, "", "", "N")
        vtg = ("", "T", "", "M", "", "N", "", "K", "N")
    return [str(pynmea2.GGA(talker, "GGA", gga)), str(pynmea2.RMC(talker, "RMC", rmc)),
            str(pynmea2.VTG(talker, "VTG", vtg))]
