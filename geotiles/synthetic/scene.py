"""A district as vector primitives in local ground metres, and the builder that places them.

Coordinates are ground metres with u east and v north from the district's south-west
corner. Each primitive has an ``era``: 0 shown by both renderings, 1 only by the earlier
one (demolished before the query imagery), 2 only by the later one (built since).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .palette import ASPHALT, DIRT_ROAD, GROUND, ROOFS, STYLE_ROOF_WEIGHTS

Colour = tuple[float, float, float]


@dataclass(frozen=True)
class Polygon:
    """An area (drawn under everything) or a building (casts a shadow, drawn over roads)."""

    points: np.ndarray  # (n, 2) ground metres
    colour: Colour
    building: bool = False
    height_m: float = 0.0
    era: int = 0


@dataclass(frozen=True)
class Segment:
    """A straight piece of road."""

    u0: float
    v0: float
    u1: float
    v1: float
    width_m: float
    colour: Colour
    era: int = 0

    def row(self) -> tuple[float, ...]:
        return (self.u0, self.v0, self.u1, self.v1, self.width_m, *self.colour, self.era)


@dataclass(frozen=True)
class Circle:
    """A round feature: under buildings (a roundabout, a lawn) or over them (a tree, a dome)."""

    u: float
    v: float
    radius_m: float
    colour: Colour
    above: bool = True
    height_m: float = 0.0
    era: int = 0

    def row(self) -> tuple[float, ...]:
        return (self.u, self.v, self.radius_m, *self.colour, 2 if self.above else 0, self.height_m, self.era)


#: Columns of :attr:`Scene.segments_array` and :attr:`Scene.circles_array`.
SEGMENT_COLUMNS = ("u0", "v0", "u1", "v1", "width_m", "r", "g", "b", "era")
CIRCLE_COLUMNS = ("u", "v", "radius_m", "r", "g", "b", "layer", "height_m", "era")


@dataclass
class Scene:
    """Every primitive of one district, and arrays of them for picking what a tile shows."""

    width_m: float
    height_m: float
    ground: Colour
    polygons: list[Polygon] = field(default_factory=list)
    segments: list[Segment] = field(default_factory=list)
    circles: list[Circle] = field(default_factory=list)

    def finalize(self) -> None:
        """Build the arrays used to pick the primitives near a tile (bounding boxes in metres)."""
        self.polygon_bbox = np.array(
            [(*p.points.min(0), *p.points.max(0)) for p in self.polygons] or np.zeros((0, 4)), float
        ).reshape(-1, 4)
        self.segments_array = np.array([s.row() for s in self.segments] or np.zeros((0, 9)), float).reshape(-1, 9)
        self.circles_array = np.array([c.row() for c in self.circles] or np.zeros((0, 9)), float).reshape(-1, 9)

    @property
    def buildings(self) -> int:
        return sum(1 for p in self.polygons if p.building)


def rect(cx: float, cy: float, w: float, h: float, angle_deg: float) -> np.ndarray:
    """Corners (4, 2) of a w x h rectangle centred at (cx, cy), rotated by ``angle_deg``."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    dx = np.array([-w, w, w, -w]) / 2
    dy = np.array([-h, -h, h, h]) / 2
    return np.column_stack([cx + dx * c - dy * s, cy + dx * s + dy * c])


def rotate(u, v, cx, cy, angle_deg):
    """(u, v) turned anticlockwise by ``angle_deg`` about (cx, cy)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    du, dv = u - cx, v - cy
    return cx + du * c - dv * s, cy + du * s + dv * c


class SceneBuilder:
    """Scene construction with an occupancy grid (1 m cells) that keeps things from overlapping."""

    def __init__(self, width_m: float, height_m: float, style: str, rng: np.random.Generator) -> None:
        self.rng = rng
        self.style = style
        self.scene = Scene(width_m, height_m, GROUND[style])
        self.gw, self.gh = int(math.ceil(width_m)), int(math.ceil(height_m))
        self.occ = np.zeros((self.gh, self.gw), np.uint8)
        w = np.array(STYLE_ROOF_WEIGHTS[style], float)
        self.roof_p = w / w.sum()

    def roof(self) -> Colour:
        base = ROOFS[self.rng.choice(len(ROOFS), p=self.roof_p)]
        return tuple(np.clip(base + self.rng.normal(0, 9, 3), 0, 255))

    def block(self, pts: np.ndarray, margin: float, thickness: float = 0.0, closed: bool = True) -> None:
        """Mark ``pts`` (a polygon, or a polyline of ``thickness`` m) as occupied."""
        q = np.round(np.column_stack([pts[:, 0], self.gh - pts[:, 1]]) * 4).astype(np.int32)
        if thickness > 0:
            cv2.polylines(self.occ, [q], closed, 1, thickness=max(1, int(round(thickness + 2 * margin))), shift=2)
        else:
            cv2.fillPoly(self.occ, [q], 1, shift=2)

    def road(self, pts, width: float, colour: Colour = ASPHALT, era: int = 0, clearance: float = 1.5) -> None:
        pts = np.asarray(pts, float)
        for a, b in zip(pts[:-1], pts[1:]):
            # short pieces, so a tile selects and draws only the stretch of road near it
            n = max(1, int(np.ceil(np.hypot(*(b - a)) / 40.0)))
            for i in range(n):
                p, q = a + (b - a) * (i / n), a + (b - a) * ((i + 1) / n)
                self.scene.segments.append(Segment(p[0], p[1], q[0], q[1], width, tuple(colour), era))
        if era != 2:  # new roads cut through what was there
            self.block(pts, clearance, thickness=width, closed=False)

    def area(self, pts, colour: Colour, block: bool = True) -> None:
        pts = np.asarray(pts, float)
        self.scene.polygons.append(Polygon(pts, tuple(colour)))
        if block:
            self.block(pts, 0)

    def free(self, pts: np.ndarray, clearance: float) -> bool:
        """Whether polygon ``pts``, grown by ``clearance`` metres, overlaps nothing placed yet."""
        x0, y0 = pts.min(0) - clearance - 1
        x1, y1 = pts.max(0) + clearance + 1
        c0, c1 = int(math.floor(x0)), int(math.ceil(x1))
        r0, r1 = int(math.floor(self.gh - y1)), int(math.ceil(self.gh - y0))
        if c0 < 0 or r0 < 0 or c1 > self.gw or r1 > self.gh:
            return False
        region = self.occ[r0:r1, c0:c1]
        if not region.any():
            return True
        mask = np.zeros_like(region)
        q = np.round(np.column_stack([pts[:, 0] - c0, self.gh - pts[:, 1] - r0]) * 4).astype(np.int32)
        cv2.fillPoly(mask, [q], 1, shift=2)
        if clearance >= 0.5:
            cv2.polylines(mask, [q], True, 1, thickness=max(1, int(round(2 * clearance))), shift=2)
        return not (mask & region).any()

    def building(self, cx, cy, w, h, angle, height, clearance=1.0, *, colour=None, jitter=0.0, era=None,
                 block: bool = True) -> bool:
        """Place a w x h m building turned by ``angle`` degrees, ``height`` m tall, unless it would come
        within ``clearance`` m of something placed; returns whether it was placed. Unless ``era`` is
        given, 8% are demolished before the query imagery."""
        pts = rect(cx, cy, w, h, angle)
        if jitter:
            pts = pts + self.rng.normal(0, jitter, pts.shape)
        if not self.free(pts, clearance):
            return False
        if era is None:
            era = 1 if self.rng.random() < 0.08 else 0  # 8% demolished before the query was taken
        self.scene.polygons.append(Polygon(pts, tuple(colour or self.roof()), True, float(height), era))
        if block:
            self.block(pts, 0)
        return True

    def circle(self, x, y, r, colour: Colour, *, above: bool = True, height: float = 0.0, era: int = 0,
               block: bool = False) -> None:
        self.scene.circles.append(Circle(x, y, r, tuple(colour), above, height, era))
        if block:
            self.block(rect(x, y, 2 * r, 2 * r, 0), 0)

    def fill_new_buildings(self, count: int, size: tuple[float, float], height: tuple[float, float]) -> None:
        """Buildings that only the later (query) imagery shows, on land still free."""
        placed, tries = 0, 0
        while placed < count and tries < count * 30:
            tries += 1
            cx, cy = self.rng.uniform(5, self.gw - 5), self.rng.uniform(5, self.gh - 5)
            w, h = self.rng.uniform(*size), self.rng.uniform(*size)
            if self.building(cx, cy, w, h, self.rng.uniform(0, 180), self.rng.uniform(*height), 1.5, era=2):
                placed += 1

    def new_roads(self, n: int, width: float) -> None:
        """Roads that only the later imagery shows, across the middle of the district."""
        w_m, h_m = self.scene.width_m, self.scene.height_m
        for _ in range(n):
            y = self.rng.uniform(0.2, 0.8) * h_m
            x = self.rng.uniform(0.2, 0.8) * w_m
            ang = self.rng.uniform(0, math.pi)
            half = 0.25 * min(w_m, h_m)
            pts = [(x - half * math.cos(ang), y - half * math.sin(ang)),
                   (x + half * math.cos(ang), y + half * math.sin(ang))]
            self.road(pts, width, DIRT_ROAD, era=2)
