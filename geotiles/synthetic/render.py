"""Rendering a district's scene into any Web Mercator window, as one provider would show it.

Two *roles* render the same city as two providers would see it (:data:`LOOKS`):

``reference`` (the map the drone carries, "Google")
    neutral colour, slightly sharpened, JPEG quality 90, sun from the south-east.
``query`` (stands in for drone footage, "Bing")
    warmer and darker colour balance, softer, JPEG quality 72, sun from the
    south-west, shifted by a few metres (misregistration), and taken "later":
    some buildings demolished, new ones built, a few new roads.

A window is drawn from the geometry at its own pixel size, 2x supersampled, so
tiles are seamless and a tile matches its children downsampled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import mercantile
import numpy as np

from ..errors import ProviderError
from .palette import DESERT
from .scene import Polygon, Scene
from .specs import DistrictSpec
from .styles import generate_scene


@dataclass(frozen=True)
class RoleLook:
    """How one provider renders the city."""

    gains: tuple[float, float, float]
    gamma: float
    offset: float
    sharpen: float  # > 0 unsharp amount, < 0 Gaussian blur sigma in ground metres
    jpeg_quality: int
    sun_azimuth_deg: float  # direction the sun shines *towards*, clockwise from north
    sun_elevation_deg: float
    shift_m: tuple[float, float]  # misregistration (east, north), ground metres
    era: int  # which changes it shows: 1 earlier, 2 later
    vegetation: tuple[float, float, float]


LOOKS = {
    "reference": RoleLook((1.0, 1.0, 1.0), 1.0, 0.0, 0.6, 90, 315.0, 58.0, (0.0, 0.0), 1, (1.0, 1.0, 1.0)),
    "query": RoleLook((1.10, 0.98, 0.86), 1.18, -6.0, -0.9, 72, 40.0, 50.0, (3.5, -2.5), 2, (1.1, 0.95, 0.8)),
}
#: The renderings of the city: the on-board map and the stand-in for drone footage.
ROLES = tuple(LOOKS)


def _hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    h = (ix.astype(np.int64) * 374761393 + iy.astype(np.int64) * 668265263 + seed * 144665) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65535.0


def value_noise(u: np.ndarray, v: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] at world positions (metres): seamless by construction."""
    x, y = u / cell, v / cell
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    a, b_ = _hash2(ix, iy, seed), _hash2(ix + 1, iy, seed)
    c, d = _hash2(ix, iy + 1, seed), _hash2(ix + 1, iy + 1, seed)
    return (a * (1 - fx) + b_ * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def clip_polygon(pts: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (n, 2) to a rectangle, in float."""
    out = pts
    for axis, bound, keep_less in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        if len(out) == 0:
            break
        inside = out[:, axis] <= bound if keep_less else out[:, axis] >= bound
        if inside.all():
            continue
        res = []
        prev, prev_in = out[-1], inside[-1]
        for cur, cur_in in zip(out, inside):
            if cur_in != prev_in:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                res.append(prev + t * (cur - prev))
            if cur_in:
                res.append(cur)
            prev, prev_in = cur, cur_in
        out = np.array(res).reshape(-1, 2)
    return out


def fill_polygon(canvas: np.ndarray, pts: np.ndarray, colour) -> None:
    """Fill a polygon given in float canvas pixels (OpenCV fixed point, 4 fractional bits).

    Shapes reaching far beyond the canvas are clipped here first, in float, so
    their fixed-point coordinates stay in range. OpenCV still clips edges that
    cross the canvas border itself, which can flip single pixels along long
    edges; the render margin keeps most of those outside the tile.
    """
    h, w = canvas.shape[:2]
    guard = 4096.0
    if pts.min() < -guard or pts[:, 0].max() > w + guard or pts[:, 1].max() > h + guard:
        pts = clip_polygon(pts, -guard, -guard, w + guard, h + guard)
        if len(pts) < 3:
            return
    cv2.fillPoly(canvas, [np.round(pts * 16).astype(np.int32)], colour, shift=4)


def _is_green(c) -> bool:
    return c[1] > c[0] + 10 and c[1] > c[2] + 10


class _Canvas:
    """One supersampled window being drawn: an image and the map from scene metres to its pixels."""

    def __init__(self, u0: float, v0: float, gsd_m: float, width: int, height: int) -> None:
        self.u0, self.v0, self.gsd_m = u0, v0, gsd_m  # upper-left corner (metres), metres per canvas px
        self.u1, self.v1 = u0 + width * gsd_m, v0 - height * gsd_m
        self.img = np.empty((height, width, 3), np.float32)
        uu = u0 + (np.arange(width, dtype=np.float32) + 0.5) * gsd_m
        vv = v0 - (np.arange(height, dtype=np.float32) + 0.5) * gsd_m
        self.u, self.v = np.meshgrid(uu, vv)

    def pxf(self, pts: np.ndarray) -> np.ndarray:
        """Scene metres (n, 2) to float canvas pixels."""
        return np.column_stack([(pts[:, 0] - self.u0) / self.gsd_m, (self.v0 - pts[:, 1]) / self.gsd_m])

    def px(self, pts: np.ndarray) -> np.ndarray:
        """Scene metres (n, 2) to OpenCV fixed point (4 fractional bits)."""
        return np.round(self.pxf(pts) * 16).astype(np.int32)

    def visible(self, bbox: np.ndarray, pad: float) -> np.ndarray:
        """Which boxes (n, 4: u0, v0, u1, v1 metres) come within ``pad`` metres of the window."""
        return ((bbox[:, 2] >= self.u0 - pad) & (bbox[:, 0] <= self.u1 + pad)
                & (bbox[:, 3] >= self.v1 - pad) & (bbox[:, 1] <= self.v0 + pad))


class DistrictRenderer:
    """Renders one district's scene, in one role, into any Web Mercator window."""

    SS = 2  # supersampling factor
    MARGIN = 24  # output pixels rendered around a tile: filters see real neighbours, and most of
    # the pixel flips OpenCV's clipping makes near the canvas edge fall outside the tile

    def __init__(self, spec: DistrictSpec, role: str, seed: int = 0) -> None:
        if role not in LOOKS:
            raise ProviderError(f"unknown role {role!r}: use {' or '.join(ROLES)}")
        self.spec, self.role, self.look, self.seed = spec, role, LOOKS[role], seed
        self.mercator_per_ground = 1.0 / math.cos(math.radians(spec.lat))
        bbox = spec.bbox
        self.x0, self.y0 = mercantile.xy(bbox.west, bbox.south)
        self.x1, self.y1 = mercantile.xy(bbox.east, bbox.north)

    @cached_property
    def scene(self) -> Scene:
        return generate_scene(self.spec, self.seed)

    def intersects(self, left: float, bottom: float, right: float, top: float) -> bool:
        """Whether a Web Mercator box touches this district."""
        return left < self.x1 and right > self.x0 and bottom < self.y1 and top > self.y0

    def _shown(self, era) -> np.ndarray | bool:
        return (era == 0) | (era == self.look.era)

    def _colour(self, c, vegetation: bool = False) -> tuple:
        c = np.asarray(c, np.float32)
        return tuple(float(x) for x in (c * np.array(self.look.vegetation, np.float32) if vegetation else c))

    def render(self, left: float, top: float, mercator_m_per_px: float, width: int, height: int) -> np.ndarray:
        """RGB float image (H, W, 3) of a window: ``left``/``top`` in Web Mercator metres, pixels of
        ``mercator_m_per_px`` Web Mercator metres."""
        sc, look = self.scene, self.look
        # the canvas in local ground metres (the query sees the world shifted)
        cv = _Canvas((left - self.x0) / self.mercator_per_ground - look.shift_m[0],
                     (top - self.y0) / self.mercator_per_ground - look.shift_m[1],
                     mercator_m_per_px / self.mercator_per_ground / self.SS, width * self.SS, height * self.SS)
        inside = (cv.u >= 0) & (cv.u <= sc.width_m) & (cv.v >= 0) & (cv.v <= sc.height_m)
        cv.img[:] = DESERT
        cv.img[inside] = sc.ground
        sel = np.nonzero(cv.visible(sc.polygon_bbox, 60))[0] if len(sc.polygon_bbox) else []
        polys = [sc.polygons[i] for i in sel if self._shown(sc.polygons[i].era)]
        early, late = self._roads(cv)
        circles = self._circles(cv)
        for p in polys:
            if not p.building:
                fill_polygon(cv.img, cv.pxf(p.points), self._colour(p.colour, _is_green(p.colour)))
        self._draw_roads(cv, early)
        self._draw_circles(cv, circles, above=False)
        self._draw_shadows(cv, polys, circles)
        self._draw_buildings(cv, polys)
        self._draw_circles(cv, circles, above=True)
        self._draw_roads(cv, late)
        # surface texture: world-anchored noise at three scales
        tex = (0.5 * value_noise(cv.u, cv.v, 1.3, self.seed + 1) + 0.3 * value_noise(cv.u, cv.v, 5.0, self.seed + 2)
               + 0.2 * value_noise(cv.u, cv.v, 23.0, self.seed + 3))
        cv.img *= (0.86 + 0.28 * tex)[..., None]
        return cv2.resize(cv.img, (width, height), interpolation=cv2.INTER_AREA)

    def _roads(self, cv: _Canvas) -> tuple[np.ndarray, np.ndarray]:
        """Road pieces near the window that this role shows: those drawn early, and the new ones
        (drawn over buildings: they cut through what was there)."""
        segs = self.scene.segments_array
        if not len(segs):
            return segs, segs
        bb = np.column_stack([np.minimum(segs[:, 0], segs[:, 2]), np.minimum(segs[:, 1], segs[:, 3]),
                              np.maximum(segs[:, 0], segs[:, 2]), np.maximum(segs[:, 1], segs[:, 3])])
        segs = segs[cv.visible(bb, 30) & self._shown(segs[:, 8])]
        return segs[segs[:, 8] != 2], segs[segs[:, 8] == 2]

    def _circles(self, cv: _Canvas) -> np.ndarray:
        circ = self.scene.circles_array
        if not len(circ):
            return circ
        r = circ[:, 2]
        bb = np.column_stack([circ[:, 0] - r, circ[:, 1] - r, circ[:, 0] + r, circ[:, 1] + r])
        return circ[cv.visible(bb, 60) & self._shown(circ[:, 8])]

    @staticmethod
    def _draw_roads(cv: _Canvas, rows: np.ndarray) -> None:
        for u0, v0, u1, v1, w, r, g, b, _ in rows:
            d = np.array([u1 - u0, v1 - v0])
            n = np.hypot(*d)
            if n == 0:
                continue
            nv = np.array([-d[1], d[0]]) / n * (w / 2)
            quad = np.array([[u0, v0] + nv, [u1, v1] + nv, [u1, v1] - nv, [u0, v0] - nv])
            fill_polygon(cv.img, cv.pxf(quad), (r, g, b))
            for pu, pv in ((u0, v0), (u1, v1)):
                c = cv.px(np.array([[pu, pv]]))[0]
                cv2.circle(cv.img, (int(c[0]), int(c[1])), int(round(w / 2 / cv.gsd_m * 16)), (r, g, b), -1, shift=4)

    def _draw_circles(self, cv: _Canvas, rows: np.ndarray, above: bool) -> None:
        for u, v, radius, cr, cg, cb, layer, _, _ in rows:
            if (int(layer) == 2) != above:
                continue
            c = cv.px(np.array([[u, v]]))[0]
            cv2.circle(cv.img, (int(c[0]), int(c[1])), max(1, int(round(radius / cv.gsd_m * 16))),
                       self._colour((cr, cg, cb), _is_green((cr, cg, cb))), -1, shift=4)

    def _draw_shadows(self, cv: _Canvas, polys: list[Polygon], circles: np.ndarray) -> None:
        """Darken the ground where buildings and trees cast shadows: each footprint swept along the
        sun direction by height / tan(elevation)."""
        shadow = np.zeros(cv.img.shape[:2], np.float32)
        az = math.radians(self.look.sun_azimuth_deg)
        reach = 1.0 / math.tan(math.radians(self.look.sun_elevation_deg))
        sdir = np.array([math.sin(az), math.cos(az)]) * reach
        for p in polys:
            if p.building and p.height_m > 0:
                hull = cv2.convexHull(cv.pxf(np.vstack([p.points, p.points + sdir * p.height_m])).astype(np.float32))
                fill_polygon(shadow, hull.reshape(-1, 2).astype(np.float64), 1.0)
        for u, v, radius, _, _, _, _, height, _ in circles:
            if height > 0:
                a = cv.px(np.array([[u, v], [u, v] + sdir * height]))
                cv2.line(shadow, tuple(map(int, a[0])), tuple(map(int, a[1])), 1.0,
                         max(1, int(round(2 * radius / cv.gsd_m))), shift=4)
        cv.img *= (1.0 - 0.5 * shadow)[..., None]

    def _draw_buildings(self, cv: _Canvas, polys: list[Polygon]) -> None:
        for p in polys:
            if p.building:
                pf = cv.pxf(p.points)
                fill_polygon(cv.img, pf, self._colour(p.colour))
                if p.height_m > 4 and cv.gsd_m < 1.5:  # parapet: a darker roof edge
                    edge = tuple(float(c) * 0.8 for c in p.colour)
                    q = np.round(pf * 16).astype(np.int32)
                    cv2.polylines(cv.img, [q], True, edge, max(1, int(round(0.6 / cv.gsd_m))), shift=4)

    def finish(self, img: np.ndarray, mercator_m_per_px: float) -> np.ndarray:
        """Apply the provider's look (colour, sharpness) to a rendered float image; returns uint8."""
        look = self.look
        gsd_m = mercator_m_per_px / self.mercator_per_ground
        if look.sharpen > 0:
            blur = cv2.GaussianBlur(img, (0, 0), 1.0)
            img = img + look.sharpen * (img - blur)
        elif look.sharpen < 0:
            img = cv2.GaussianBlur(img, (0, 0), max(0.3, -look.sharpen / gsd_m))
        x = np.clip(img / 255.0, 0, 1) ** look.gamma
        x = x * np.array(look.gains, np.float32) * 255.0 + look.offset
        return np.clip(x + 0.5, 0, 255).astype(np.uint8)
