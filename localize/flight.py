"""Simulated drone flights: what a downward camera sees along a path, and what the drone knows.

A flight follows a path (lon/lat vertices, RFC 7946: its waypoints) at a constant ground speed,
turning at each waypoint as an aircraft does, on an arc (a coordinated turn at a bank angle,
30 degrees by default: a radius of ``v^2 / (g tan(bank))``), and takes a
square frame every ``1 / rate`` seconds with a nadir camera of a given altitude and field of
view (ground sampling distance ``2 h tan(fov / 2) / size``). The frame's top points along
the path (its heading, degrees clockwise from north). Frames are rendered from district maps
(the catalog's query role): each map paints the part of the frame it covers; ground that no
map covers is painted as bare, featureless land.

The faults of a real flight (:class:`Faults`, each seeded and on by default):

* compass: a bias that wanders within +-10 degrees over minutes, plus 1 degree of noise;
* altimeter: a bias within +-5 % of the height, plus 0.5 % of noise;
* tilt: the camera up to 0.5 degrees off nadir (a gimbal's error), in a random direction;
* motion blur: up to 3 px along the flight direction;
* exposure: gain within 1 +- 0.15 and gamma within 1 +- 0.1, plus sensor noise of 2 grey levels.

A flight folder holds ``frames/NNNNNN.png``, ``cameras.csv`` (what the drone knows: image,
time, heading, altitude, field of view; the table ``dus locate --cameras`` reads),
``poses.geojson`` (the truth: lon, lat, altitude, heading and time of each frame, and the
district under it) and ``flight.json`` (how it was made).
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from geotiles.files import atomic_write_text, dumps_json, temp_path
from geotiles.geodesy import GEOD, feature_collection, from_lonlat, ground_jacobian, point_feature
from geotiles.maps import DistrictMap
from geotiles.quantities import check_quantity

from .errors import FlightError

#: The paper's camera: 333 m above the ground, 94 degrees across the frame.
PAPER_ALTITUDE_M = 333.0
PAPER_FOV_DEG = 94.0
#: Frame edge in pixels.
FRAME_PX = 640
#: The colour of ground no map covers (bare land), and how much it varies.
BARE_RGB = (186, 170, 136)
FLIGHT_FILE, CAMERAS_FILE, POSES_FILE, FRAMES_DIR = "flight.json", "cameras.csv", "poses.geojson", "frames"
#: Written beside a flight whose frames went through a distorting lens (``fly(..., lens=)``).
CALIBRATION_FILE = "calibration.yaml"


@dataclass(frozen=True, kw_only=True)
class Camera:
    """A square nadir camera: height above the ground (m), field of view across the frame
    (degrees), frame edge (px)."""

    altitude_m: float = PAPER_ALTITUDE_M
    fov_deg: float = PAPER_FOV_DEG
    size_px: int = FRAME_PX

    def __post_init__(self) -> None:
        check_quantity("altitude_m", self.altitude_m, error=FlightError)
        check_quantity("fov_deg", self.fov_deg, error=FlightError)
        if not 64 <= self.size_px <= 4096:
            raise FlightError(f"frame size must lie in [64, 4096] px, got {self.size_px}")

    def gsd_m(self, altitude_m: float | None = None) -> float:
        """Ground metres per pixel at ``altitude_m`` (default the camera's)."""
        h = self.altitude_m if altitude_m is None else altitude_m
        return 2 * h * math.tan(math.radians(self.fov_deg) / 2) / self.size_px


@dataclass(frozen=True, kw_only=True)
class Faults:
    """The faults of a real flight, as bounds (see the module's docstring); :meth:`none` turns
    them all off."""

    compass_bias_deg: float = 10.0
    compass_noise_deg: float = 1.0
    altitude_bias: float = 0.05
    altitude_noise: float = 0.005
    tilt_deg: float = 0.5
    blur_px: float = 3.0
    gain: float = 0.15
    gamma: float = 0.1
    noise_grey: float = 2.0

    @classmethod
    def none(cls) -> Faults:
        return cls(**{k: 0.0 for k in asdict(cls())})


@dataclass(frozen=True)
class FramePose:
    """The truth of one frame: drone position (degrees), height above the ground (m), where
    the frame's top points (degrees clockwise from north), time (s), district under it."""

    index: int
    time_s: float
    lon: float
    lat: float
    altitude_m: float
    heading_deg: float
    district: str | None = None
    outside: bool = False  # off the area where the maps can localize a frame (no miss when lost)
    pitch_deg: float = 0.0  # the gimbal's, off nadir towards the frame's top (localize.perspective)
    roll_deg: float = 0.0

    @property
    def image(self) -> str:
        return f"{FRAMES_DIR}/{self.index:06d}.png"


@dataclass(frozen=True)
class Reading:
    """What the drone knows when it takes a frame: its compass and altimeter readings, and its
    gimbal's pitch and roll off nadir (degrees, :mod:`localize.perspective`)."""

    image: str
    time_s: float
    heading_deg: float
    altitude_m: float
    fov_deg: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0


# -- paths ---------------------------------------------------------------------------------

def check_path(coords: Sequence[Sequence[float]]) -> list[tuple[float, float]]:
    """A path's vertices as (lon, lat) degrees; at least two distinct points."""
    try:
        pts = [(float(p[0]), float(p[1])) for p in coords]
    except (TypeError, ValueError, IndexError):
        raise FlightError("a path is a list of [lon, lat] positions") from None
    if len(pts) < 2:
        raise FlightError(f"a path needs at least two points, got {len(pts)}")
    for lon, lat in pts:
        if not (math.isfinite(lon) and math.isfinite(lat) and -180 <= lon <= 180 and -85 <= lat <= 85):
            raise FlightError(f"path position ({lon}, {lat}) is not a lon/lat in degrees")
    if path_length_m(pts) <= 0:
        raise FlightError("the path has no length (all its points coincide)")
    return pts


def read_path(path: str | Path) -> list[tuple[float, float]]:
    """The LineString of a GeoJSON file (a geometry, a Feature, or a FeatureCollection holding
    exactly one LineString), as (lon, lat) vertices."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FlightError(f"cannot read path {path}: {exc}") from exc
    geoms = []
    if isinstance(doc, dict) and doc.get("type") == "FeatureCollection":
        geoms = [f.get("geometry") for f in doc.get("features") or [] if isinstance(f, dict)]
    elif isinstance(doc, dict) and doc.get("type") == "Feature":
        geoms = [doc.get("geometry")]
    elif isinstance(doc, dict):
        geoms = [doc]
    lines = [g for g in geoms if isinstance(g, dict) and g.get("type") == "LineString"]
    if len(lines) != 1:
        kinds = sorted({str(g.get("type")) for g in geoms if isinstance(g, dict)}) or ["nothing"]
        raise FlightError(f"{path}: a path must be exactly one LineString (found {', '.join(kinds)})")
    return check_path(lines[0].get("coordinates") or [])


def path_length_m(pts: Sequence[tuple[float, float]]) -> float:
    """Geodesic length of a path (m)."""
    lon, lat = np.array(pts, np.float64).T
    return float(np.sum(GEOD.inv(lon[:-1], lat[:-1], lon[1:], lat[1:])[2]))


def random_path(maps: dict[str, DistrictMap], rng: np.random.Generator, districts: int = 3,
                area=None) -> list[tuple[float, float]]:
    """A path through up to ``districts`` random districts: a random point in the middle 60 %
    of each map (three in a catalog of one district), visited in the order that keeps the path
    short. With ``area`` (a shapely geometry, lon/lat: where the maps can localize a frame, see
    :meth:`catalog.store.DistrictCatalog.flight_area`), every point lies in it, and so does the
    path wherever the area is convex."""
    if not maps:
        raise FlightError("no district maps to fly over")
    names = sorted(maps)
    chosen = [names[i] for i in rng.permutation(len(names))[:max(2, districts)]]
    if len(chosen) == 1:
        chosen *= 3
    pts = []
    for n in chosen:
        m = maps[n]
        for _ in range(1000):
            col, row = rng.uniform(0.2, 0.8) * m.width, rng.uniform(0.2, 0.8) * m.height
            lon, lat = (float(v) for v in m.lonlat(col, row))
            if area is None or area.contains(_point(lon, lat)):
                break
        else:
            raise FlightError(f"the middle of {n}'s map lies outside the area both maps cover")
        pts.append((lon, lat))
    order = [0]
    while len(order) < len(pts):
        last = pts[order[-1]]
        rest = [i for i in range(len(pts)) if i not in order]
        order.append(min(rest, key=lambda i: GEOD.inv(*last, *pts[i])[2]))
    return check_path([pts[i] for i in order])


#: Standard gravity (m/s^2): a coordinated turn at bank angle b and speed v has radius v^2 / (g tan b).
G_MPS2 = 9.80665
#: Degrees of turn between the vertices of a flown arc.
ARC_STEP_DEG = 2.0


def turn_radius_m(speed_mps: float, bank_deg: float) -> float:
    """The radius (m) of a coordinated turn at ``speed_mps`` (m/s) and ``bank_deg`` (degrees)."""
    return speed_mps ** 2 / (G_MPS2 * math.tan(math.radians(bank_deg)))


def flown_path(pts: Sequence[tuple[float, float]], radius_m: float,
               step_deg: float = ARC_STEP_DEG) -> list[tuple[float, float]]:
    """The path flown through the waypoints ``pts`` (lon, lat): at each inner waypoint the
    corner is cut by an arc of ``radius_m`` (m) tangent to both legs, tighter where a leg is too
    short for it (an arc takes at most half of either leg, so a turn that folds back on its leg
    is flown nearly on the spot). The arcs have a vertex every ``step_deg`` degrees of turn. The
    geometry is worked in an azimuthal equidistant plane centred on the path (true metres within
    a few kilometres of its centre); the first and last waypoints are kept as they are."""
    pts = [(float(x), float(y)) for x, y in pts]
    if len(pts) < 3 or radius_m <= 0:
        return pts
    plane = _Plane(pts)
    return plane.lonlat(_fillet(plane.xy, radius_m, step_deg), pts)


class _Plane:
    """An azimuthal equidistant plane (x east, y north, m) centred on a path's waypoints."""

    def __init__(self, pts: Sequence[tuple[float, float]]) -> None:
        from pyproj import Transformer

        lon0, lat0 = (float(v) for v in np.mean(np.array(pts, np.float64), axis=0))
        self.t = Transformer.from_crs("EPSG:4326", f"+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m",
                                      always_xy=True)
        self.xy = np.array(self.t.transform(*np.array(pts, np.float64).T)).T

    def lonlat(self, xy: np.ndarray, ends: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
        lon, lat = self.t.transform(*xy.T, direction="INVERSE")
        out = [(float(x), float(y)) for x, y in zip(lon, lat)]
        out[0], out[-1] = tuple(ends[0]), tuple(ends[-1])
        return out


def _fillet(xy: np.ndarray, radius_m: float, step_deg: float) -> np.ndarray:
    out = [xy[0]]
    for a, b, c in zip(xy[:-2], xy[1:-1], xy[2:]):
        u, w = b - a, c - b
        lu, lw = float(np.hypot(*u)), float(np.hypot(*w))
        if lu <= 0 or lw <= 0:
            out.append(b)
            continue
        u, w = u / lu, w / lw
        turn = math.atan2(u[0] * w[1] - u[1] * w[0], float(u @ w))  # signed, anticlockwise positive
        if abs(turn) < math.radians(0.5):
            out.append(b)
            continue
        half = math.tan(abs(turn) / 2)
        tangent = min(radius_m * half, 0.5 * lu, 0.5 * lw)
        r = tangent / half
        start = b - u * tangent
        centre = start + np.array([-u[1], u[0]]) * math.copysign(r, turn)  # on the inside of the turn
        steps = max(1, math.ceil(math.degrees(abs(turn)) / step_deg))
        a0 = math.atan2(*(start - centre)[::-1])
        ang = a0 + turn * np.arange(steps + 1) / steps
        out.extend(centre + r * np.stack([np.cos(ang), np.sin(ang)], 1))
    out.append(xy[-1])
    return np.array(out)


def _plane_length(xy: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))


def _point(lon: float, lat: float):
    from shapely.geometry import Point

    return Point(lon, lat)


def sample_path(pts: Sequence[tuple[float, float]], distances_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (lon, lat) and headings (degrees) at distances along the path (m, clipped to
    its length); the heading is the azimuth of the segment under each position."""
    lon, lat = np.array(pts, np.float64).T
    az, _, seg = GEOD.inv(lon[:-1], lat[:-1], lon[1:], lat[1:])
    ends = np.concatenate([[0.0], np.cumsum(seg)])
    d = np.clip(np.asarray(distances_m, np.float64), 0, ends[-1])
    k = np.clip(np.searchsorted(ends, d, side="right") - 1, 0, len(seg) - 1)
    k = np.where(seg[k] > 0, k, np.maximum(k - 1, 0))
    plon, plat, _ = GEOD.fwd(lon[k], lat[k], az[k], d - ends[k])
    # the azimuth changes along a geodesic: take it from each position to its segment's end
    head = np.asarray(GEOD.inv(plon, plat, lon[k + 1], lat[k + 1])[0])
    at_end = (ends[k + 1] - d) < 1e-6
    head = np.where(at_end, np.asarray(GEOD.inv(lon[k], lat[k], lon[k + 1], lat[k + 1])[1]) + 180.0, head)
    return np.asarray(plon), np.asarray(plat), np.asarray(head) % 360.0


# -- the plan --------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class FlightPlan:
    """A flight: its path (lon, lat), frame count, ground speed (m/s; default: the frames spread
    over the whole path), frame rate (Hz), camera, faults and seed."""

    path: tuple[tuple[float, float], ...]
    frames: int
    speed_mps: float | None = None
    rate_hz: float = 1.0
    camera: Camera = field(default_factory=Camera)
    faults: Faults = field(default_factory=Faults)
    seed: int = 0
    #: the gimbal's pitch off nadir towards the frame's top (degrees), and how far it jitters
    #: either side of it from frame to frame (uniform, seeded); the telemetry reports it
    pitch_deg: float = 0.0
    pitch_jitter_deg: float = 0.0
    #: the bank angle of the turns at the waypoints (degrees; see :func:`flown_path`)
    bank_deg: float = 30.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", tuple(check_path(self.path)))
        if not 2 <= self.frames <= 100_000:
            raise FlightError(f"a flight needs 2 to 100000 frames, got {self.frames}")
        check_quantity("rate_hz", self.rate_hz, error=FlightError)
        if self.speed_mps is not None:
            check_quantity("speed_mps", self.speed_mps, error=FlightError)
        check_quantity("tilt_deg", self.faults.tilt_deg, "the camera's ", error=FlightError)
        for name in ("pitch_deg", "pitch_jitter_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and abs(v) <= 60):
                raise FlightError(f"{name} must lie within +-60 degrees, got {v}")
        # the frame's far edge (half the field of view beyond the pitch, along the diagonal) must see the ground
        far = math.degrees(math.atan(math.hypot(1, 1) * math.tan(math.radians(self.camera.fov_deg / 2))))
        if abs(self.pitch_deg) + self.pitch_jitter_deg + far >= 85:
            raise FlightError(f"a camera {abs(self.pitch_deg) + self.pitch_jitter_deg:.0f} degrees off nadir with a "
                              f"{self.camera.fov_deg:.0f} degree field of view sees the horizon: pitch it down, or "
                              "narrow the field of view")
        if not 0 <= self.seed < 2 ** 63:
            raise FlightError(f"seed must be a whole number from 0 to 2**63 - 1, got {self.seed}")
        if not (math.isfinite(self.bank_deg) and 1 <= self.bank_deg <= 75):
            raise FlightError(f"bank_deg must lie within 1 to 75 degrees, got {self.bank_deg}")

    @cached_property
    def _flown(self) -> tuple[float, list[tuple[float, float]]]:
        pts = list(self.path)
        if len(pts) < 3:
            v = self.speed_mps if self.speed_mps is not None else path_length_m(pts) * self.rate_hz / (self.frames - 1)
            return v, pts
        plane = _Plane(pts)

        def flown(v: float) -> np.ndarray:
            return _fillet(plane.xy, turn_radius_m(v, self.bank_deg), ARC_STEP_DEG)

        per = self.rate_hz / (self.frames - 1)
        if self.speed_mps is not None:
            return self.speed_mps, plane.lonlat(flown(self.speed_mps), pts)
        # the default speed spreads the frames over the flown path, whose turns depend on the
        # speed: the one speed whose path is as long as the frames span (bisection; the flown
        # length falls as the speed, and so the radius, grows)
        lo, hi = 0.0, _plane_length(plane.xy) * per
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _plane_length(flown(mid)) * per > mid else (lo, mid)
        path = plane.lonlat(flown(lo), pts)
        return path_length_m(path) * per, path

    @property
    def speed(self) -> float:
        """Ground speed (m/s)."""
        return self._flown[0]

    @property
    def flown(self) -> list[tuple[float, float]]:
        """The path flown (lon, lat): the waypoints' corners cut by the turns."""
        return self._flown[1]

    def poses(self) -> list[FramePose]:
        """The true pose of every frame (frames past the path's end are not flown)."""
        t = np.arange(self.frames) / self.rate_hz
        d = self.speed * t
        keep = d <= path_length_m(self.flown) + 0.01 * self.speed / self.rate_hz  # the last frame at the end
        lon, lat, head = sample_path(self.flown, d[keep])
        n = int(keep.sum())
        pitch = np.full(n, float(self.pitch_deg))
        if self.pitch_jitter_deg:
            pitch += np.random.default_rng([self.seed, 3]).uniform(-self.pitch_jitter_deg, self.pitch_jitter_deg, n)
        return [FramePose(i, float(t[i]), float(lon[i]), float(lat[i]), self.camera.altitude_m, float(head[i]),
                          pitch_deg=float(pitch[i])) for i in range(n)]

    def readings(self, poses: list[FramePose]) -> list[Reading]:
        """The compass and altimeter readings of each frame (seeded faults)."""
        f, rng = self.faults, np.random.default_rng([self.seed, 1])
        t = np.array([p.time_s for p in poses])
        bias = _wander(rng, t, f.compass_bias_deg)
        heading = [p.heading_deg + b + rng.normal(0, f.compass_noise_deg) if f.compass_noise_deg else p.heading_deg + b
                   for p, b in zip(poses, bias)]
        alt_bias = _wander(rng, t, f.altitude_bias)
        alt = [p.altitude_m * (1 + b + (rng.normal(0, f.altitude_noise) if f.altitude_noise else 0.0))
               for p, b in zip(poses, alt_bias)]
        return [Reading(p.image, p.time_s, float(h % 360.0), float(a), self.camera.fov_deg, p.pitch_deg, p.roll_deg)
                for p, h, a in zip(poses, heading, alt)]


def _wander(rng: np.random.Generator, t: np.ndarray, bound: float) -> np.ndarray:
    """A bias that wanders within +-``bound``: a constant plus a slow sine (period 1-5 minutes)."""
    if not bound:
        return np.zeros_like(t)
    amp = rng.uniform(0, 0.3 * bound)
    const = rng.uniform(-(bound - amp), bound - amp)
    period, phase = rng.uniform(60, 300), rng.uniform(0, 2 * math.pi)
    return const + amp * np.sin(2 * math.pi * t / period + phase)


# -- rendering -----------------------------------------------------------------------------

class FrameRenderer:
    """Renders frames of a camera from district maps (the query role's), by district name."""

    def __init__(self, maps: dict[str, DistrictMap], camera: Camera) -> None:
        if not maps:
            raise FlightError("no district maps to render frames from")
        self.maps, self.camera = maps, camera

    def district_at(self, lon: float, lat: float) -> str | None:
        """The district whose map covers (lon, lat) with valid pixels, if any."""
        for name, m in self.maps.items():
            col, row = m.georef.px(lon, lat)
            if 0 <= col < m.width and 0 <= row < m.height:
                from rasterio.windows import Window

                _, valid = m.read(Window(int(col), int(row), 1, 1), (1, 1))
                if valid[0, 0]:
                    return name
        return None

    def render(self, pose: FramePose, faults: Faults, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """The frame (size, size, 3) uint8 at ``pose``, and the share of it the maps cover."""
        from .perspective import ground_homography

        s = self.camera.size_px
        # the gimbal's pitch and roll, and the tilt fault (its error, in a random direction)
        tilt, tilt_dir = rng.uniform(0, faults.tilt_deg), rng.uniform(0, 2 * math.pi)
        pitch, roll = pose.pitch_deg + tilt * math.cos(tilt_dir), pose.roll_deg + tilt * math.sin(tilt_dir)
        # frame px -> ground metres east/north of the drone: the frame's top points to the heading
        ground = ground_homography(s, self.camera.fov_deg, pose.altitude_m, pose.heading_deg, pitch, roll)
        out = np.zeros((s, s, 3), np.float32)
        covered = np.zeros((s, s), bool)
        for m in self.maps.values():
            part = self._paint(m, pose, ground, s)
            if part is None:
                continue
            rgb, valid = part
            new = valid & ~covered
            out[new] = rgb[new]
            covered |= new
        if not covered.all():
            out[~covered] = _bare(rng, s)[~covered]
        return _expose(out, pose, faults, rng), float(covered.mean())

    def _paint(self, m: DistrictMap, pose: FramePose, ground: np.ndarray, s: int):
        from rasterio.windows import Window

        x0, y0 = (float(v) for v in from_lonlat(m.crs, pose.lon, pose.lat))
        # ground metres east/north -> map units about the pose: a geographic map's degrees differ
        # east and north, a projected map's grid north is turned off true north
        j = ground_jacobian(m.crs, pose.lon, pose.lat)
        to_px = np.array(list(~m.transform)[:6] + [0, 0, 1], np.float64).reshape(3, 3)
        frame_to_map = to_px @ np.array([[j[0, 0], j[0, 1], x0], [j[1, 0], j[1, 1], y0], [0, 0, 1]]) @ ground
        corners = np.array([[0, 0, 1], [s, 0, 1], [0, s, 1], [s, s, 1]], np.float64) @ frame_to_map.T
        corners = corners[:, :2] / corners[:, 2:]
        (c0, r0), (c1, r1) = corners.min(0) - 2, corners.max(0) + 2
        if c1 < 0 or r1 < 0 or c0 > m.width or r0 > m.height:
            return None
        c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, m.width), min(r1, m.height)
        if c1 - c0 < 1 or r1 - r0 < 1:
            return None
        # read the map at about the frame's resolution (area-averaged when it is finer)
        zoom = max(1.0, self.camera.gsd_m(pose.altitude_m) / m.gsd_m)
        shape = (max(1, round((r1 - r0) / zoom)), max(1, round((c1 - c0) / zoom)))
        rgb, valid = m.read(Window(c0, r0, c1 - c0, r1 - r0), shape)
        to_region = np.array([[shape[1] / (c1 - c0), 0, -c0 * shape[1] / (c1 - c0)],
                              [0, shape[0] / (r1 - r0), -r0 * shape[0] / (r1 - r0)], [0, 0, 1]])
        # continuous region coordinates to cv2's, whose pixel centres lie on whole numbers
        hmat = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]]) @ to_region @ frame_to_map
        img = cv2.warpPerspective(np.ascontiguousarray(rgb.transpose(1, 2, 0)), hmat, (s, s),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT)
        ok = cv2.warpPerspective(valid.astype(np.uint8), hmat, (s, s),
                                 flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT)
        return img.astype(np.float32), ok.astype(bool)


def _bare(rng: np.random.Generator, s: int) -> np.ndarray:
    """Bare, featureless land: a sand colour with soft blotches and grain."""
    low = cv2.resize(rng.normal(0, 1, (6, 6)).astype(np.float32), (s, s), interpolation=cv2.INTER_CUBIC)
    grain = rng.normal(0, 1, (s, s)).astype(np.float32)
    shade = 10 * low + 3 * grain
    return np.clip(np.array(BARE_RGB, np.float32)[None, None] + shade[..., None], 0, 255)


def _expose(img: np.ndarray, pose: FramePose, faults: Faults, rng: np.random.Generator) -> np.ndarray:
    """Exposure, motion blur along the flight direction (the frame's vertical) and sensor noise."""
    gain = 1 + rng.uniform(-faults.gain, faults.gain)
    gamma = 1 + rng.uniform(-faults.gamma, faults.gamma)
    img = 255 * np.clip(img * gain / 255, 0, 1) ** gamma
    n = rng.uniform(0, faults.blur_px)
    if n >= 1:
        k = math.ceil(n) | 1
        kernel = np.zeros((k, k), np.float32)
        kernel[:, k // 2] = 1.0 / k
        img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if faults.noise_grey:
        img = img + rng.normal(0, faults.noise_grey, img.shape).astype(np.float32)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


# -- flight folders ---------------------------------------------------------------------------

@dataclass
class FlightSummary:
    """What :func:`fly` wrote."""

    path: Path
    frames: int
    covered: int  # frames mostly over a district map
    length_m: float
    seconds: float
    districts: list[str]
    outside: int = 0  # frames off the area where the maps can localize one

    def line(self) -> str:
        off = f", {self.outside} off the area both maps cover" if self.outside else ""
        return (f"{self.frames} frames ({self.covered} over the maps{off}) along {self.length_m:.0f} m, "
                f"{self.seconds:.0f} s of flight over {', '.join(self.districts) or 'no district'} -> {self.path}")


def fly(plan: FlightPlan, maps: dict[str, DistrictMap], out_dir: str | Path, *, overwrite: bool = False,
        progress: Callable[[str, int, int], None] | None = None, area=None, lens=None) -> FlightSummary:
    """Render a flight into ``out_dir`` (see the module's docstring for its files).

    The folder is written beside itself under a temporary name and renamed when complete;
    an existing folder is replaced only with ``overwrite``, and only if it is a flight folder.
    A path that passes over no district map is refused before anything is written. With
    ``area`` (a shapely geometry, lon/lat: where the maps can localize a frame), a frame whose
    centre lies off it is marked ``outside`` in the truth and has no district. With ``lens`` (a
    :class:`localize.lens.Calibration` of the camera's frames), each frame is recorded through it
    (distorted) and the calibration is written beside the frames (``calibration.yaml``).
    """
    out = Path(out_dir)
    if out.is_symlink():
        raise FlightError(f"{out} is a symbolic link: give the folder it points to, or another")
    if out.exists():
        if not out.is_dir():
            raise FlightError(f"{out} is a file, not a folder")
        if any(out.iterdir()) and not overwrite:
            raise FlightError(f"{out} exists and is not empty (use --overwrite to replace a flight's files there)")
    if not out.parent.is_dir():
        raise FlightError(f"parent folder does not exist: {out.parent}")
    renderer = FrameRenderer(maps, plan.camera)
    poses = [replace(p, district=renderer.district_at(p.lon, p.lat)) for p in plan.poses()]
    if area is not None:
        poses = [p if area.contains(_point(p.lon, p.lat)) else replace(p, district=None, outside=True) for p in poses]
    if not any(p.district for p in poses):
        raise FlightError("the path passes over no district of the catalog: draw it over the query maps")
    readings = plan.readings(poses)
    tmp = temp_path(out, suffix="", folder=True)
    try:
        (tmp / FRAMES_DIR).mkdir()
        covered = 0
        for i, pose in enumerate(poses):
            rng = np.random.default_rng([plan.seed, 2, pose.index])
            img, share = renderer.render(pose, plan.faults, rng)
            if lens is not None:
                from .lens import distort

                img = distort(img, lens)
            covered += int(share >= 0.5)
            ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if not ok:
                raise FlightError(f"cannot encode frame {pose.index} as PNG")
            (tmp / pose.image).write_bytes(png.tobytes())
            if progress:
                progress("frames", i + 1, len(poses))
        _write_cameras(tmp / CAMERAS_FILE, readings)
        if lens is not None:
            from .lens import write_calibration

            write_calibration(tmp / CALIBRATION_FILE, lens)
        _write_poses(tmp / POSES_FILE, poses, plan)
        doc = {"path": [list(p) for p in plan.path], "frames": len(poses), "speed_mps": plan.speed,
               "rate_hz": plan.rate_hz, "camera": asdict(plan.camera), "faults": asdict(plan.faults),
               "seed": plan.seed, "length_m": path_length_m(plan.flown), "bank_deg": plan.bank_deg,
               "pitch_deg": plan.pitch_deg, "pitch_jitter_deg": plan.pitch_jitter_deg}
        atomic_write_text(tmp / FLIGHT_FILE, dumps_json(doc, indent=2) + "\n")
        _move_in(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    names = sorted({p.district for p in poses if p.district})
    return FlightSummary(out, len(poses), int(covered), min(plan.speed * poses[-1].time_s, path_length_m(plan.flown)),
                         poses[-1].time_s, names, sum(p.outside for p in poses))


#: A frame's name in a flight folder (``frames/000012.png``): the files a flight owns there.
FRAME_NAME = re.compile(r"\d{6}\.png")


def _move_in(tmp: Path, out: Path) -> None:
    """Put a rendered flight (``tmp``) in place: as ``out`` when there is none, else file by file,
    each replacing only the flight's own file of that name (its frames, tables and flight.json);
    frames of an earlier, longer flight go, and anything else in the folder stays."""
    if not out.exists():
        tmp.rename(out)
        return
    (out / FRAMES_DIR).mkdir(exist_ok=True)
    new = {p.name for p in (tmp / FRAMES_DIR).iterdir()}
    for old in (out / FRAMES_DIR).iterdir():
        if FRAME_NAME.fullmatch(old.name) and old.name not in new and old.is_file():
            old.unlink()
    for name in sorted(new):
        os.replace(tmp / FRAMES_DIR / name, out / FRAMES_DIR / name)
    if not (tmp / CALIBRATION_FILE).exists():
        (out / CALIBRATION_FILE).unlink(missing_ok=True)  # an earlier flight's lens is not this one's
    for name in (CAMERAS_FILE, POSES_FILE, CALIBRATION_FILE, FLIGHT_FILE):  # flight.json last: it marks it complete
        if (tmp / name).exists():
            os.replace(tmp / name, out / name)


def _write_cameras(path: Path, readings: list[Reading]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    gimbal = any(r.pitch_deg or r.roll_deg for r in readings)  # the columns only where the camera tilts
    w.writerow(["image", "time", "heading", "altitude", "fov"] + (["pitch", "roll"] if gimbal else []))
    for r in readings:
        w.writerow([r.image, f"{r.time_s:.3f}", f"{r.heading_deg:.3f}", f"{r.altitude_m:.3f}", f"{r.fov_deg:.3f}"]
                   + ([f"{r.pitch_deg:.3f}", f"{r.roll_deg:.3f}"] if gimbal else []))
    atomic_write_text(path, buf.getvalue())


def _write_poses(path: Path, poses: list[FramePose], plan: FlightPlan) -> None:
    feats = [{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [list(p) for p in plan.path]},
              "properties": {"role": "path"}}]
    feats += [point_feature(p.lon, p.lat, {"frame": p.index, "image": p.image, "time_s": p.time_s,
                                           "altitude_m": p.altitude_m, "heading_deg": p.heading_deg,
                                           "pitch_deg": p.pitch_deg, "roll_deg": p.roll_deg,
                                           "district": p.district, "outside": p.outside}) for p in poses]
    atomic_write_text(path, dumps_json(feature_collection(feats)) + "\n")


def flight_files(root: str | Path) -> list[Path]:
    """A flight folder's own files: ``cameras.csv``, ``poses.geojson``, ``calibration.yaml``,
    ``flight.json`` and the ``frames`` folder (what :func:`fly` writes and tracking reads: no other
    output may be one)."""
    root = Path(root)
    return [root / CAMERAS_FILE, root / POSES_FILE, root / CALIBRATION_FILE, root / FLIGHT_FILE, root / FRAMES_DIR]


@dataclass(frozen=True)
class Flight:
    """A flight folder opened for tracking: its frames in order with the drone's readings,
    and the truth when ``poses.geojson`` is beside them."""

    root: Path
    readings: list[Reading]
    truth: list[FramePose] | None

    def image_path(self, k: int) -> Path:
        return self.root / self.readings[k].image

    @property
    def frame_px(self) -> int:
        """The first frame's width (px), from its header."""
        from geotiles.imaging import image_header_size

        return image_header_size(self.image_path(0))[0]


def read_flight(root: str | Path) -> Flight:
    """Open a flight folder: ``cameras.csv`` (image, time, heading, altitude, fov; heading may
    be empty when unknown) and, if present, ``poses.geojson``."""
    root = Path(root)
    table = root / CAMERAS_FILE
    if not root.is_dir():
        raise FlightError(f"no flight folder at {root}")
    if not table.is_file():
        raise FlightError(f"{root} holds no {CAMERAS_FILE} (make a flight with: dus fly ... --out-dir {root})")
    try:
        with open(table, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise FlightError(f"cannot read {table}: {exc}") from exc
    if not rows:
        raise FlightError(f"{root} holds no frames ({CAMERAS_FILE} is empty)")
    readings = []
    for n, row in enumerate(rows, start=2):
        try:
            image = (row.get("image") or "").strip()
            t, alt, fov = float(row["time"]), float(row["altitude"]), float(row["fov"])
            head = float(row["heading"]) if (row.get("heading") or "").strip() else math.nan
            pitch, roll = (float(row[k]) if (row.get(k) or "").strip() else 0.0 for k in ("pitch", "roll"))
        except (KeyError, TypeError, ValueError):
            raise FlightError(f"{table} line {n}: needs image, time, altitude and fov numbers") from None
        if not image or not (root / image).is_file():
            raise FlightError(f"{table} line {n}: no frame {image!r} in {root}")
        if not math.isfinite(t):
            raise FlightError(f"{table} line {n}: time must be a finite number of seconds, got {t}")
        check_quantity("altitude_m", alt, f"{table} line {n}: ", FlightError)
        check_quantity("fov_deg", fov, f"{table} line {n}: ", FlightError)
        if not (math.isfinite(pitch) and math.isfinite(roll)):
            raise FlightError(f"{table} line {n}: pitch and roll must be finite degrees")
        readings.append(Reading(image, t, head, alt, fov, pitch, roll))
    if any(b.time_s <= a.time_s for a, b in itertools.pairwise(readings)):
        raise FlightError(f"{table}: frame times must increase")
    truth = None
    poses = root / POSES_FILE
    if poses.is_file():
        by_image = {}
        try:
            doc = json.loads(poses.read_text())
            for f in doc.get("features", []):
                p = f.get("properties") or {}
                if (f.get("geometry") or {}).get("type") == "Point" and "image" in p:
                    lon, lat = f["geometry"]["coordinates"][:2]
                    by_image[p["image"]] = FramePose(int(p["frame"]), float(p["time_s"]), float(lon), float(lat),
                                                     float(p["altitude_m"]), float(p["heading_deg"]), p.get("district"),
                                                     bool(p.get("outside", False)), float(p.get("pitch_deg", 0.0)),
                                                     float(p.get("roll_deg", 0.0)))
        except (OSError, UnicodeDecodeError, ValueError, TypeError, KeyError, AttributeError) as exc:
            raise FlightError(f"{poses} is damaged ({type(exc).__name__}: {exc}): it holds the flight's truth; fly it "
                              f"again, or move it away to track without errors in metres") from None
        if all(r.image in by_image for r in readings):
            truth = [by_image[r.image] for r in readings]
    return Flight(root, readings, truth)
