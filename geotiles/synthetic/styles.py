"""The seven district styles, and the scene generator that builds a district in its style.

Each style function draws one kind of urban fabric like one of the paper's Cairo
districts (named in its docstring) with a :class:`~.scene.SceneBuilder`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..tilemath import mercator_m_per_px
from .palette import ASPHALT, DIRT_ROAD, FIELD, GREEN, POOL, SAND
from .scene import Polygon, Scene, SceneBuilder, rect, rotate
from .specs import SPEC_ZOOM, DistrictSpec


def _style_grid(b: SceneBuilder) -> None:
    """Nasr City: a Manhattan grid of wide avenues, apartment slabs in rows, a few parks."""
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    theta = rng.uniform(-20, 20)
    cx, cy = W / 2, H / 2
    block = rng.uniform(115, 140)
    ext = 0.75 * max(W, H)
    lines = np.arange(-ext, ext + 1, block)
    for i, t in enumerate(lines):
        width = 26 if i % 4 == 0 else 13
        for p, q in (((cx + t, cy - ext), (cx + t, cy + ext)), ((cx - ext, cy + t), (cx + ext, cy + t))):
            b.road([rotate(*p, cx, cy, theta), rotate(*q, cx, cy, theta)], width)
    for bu in lines[:-1]:
        for bv in lines[:-1]:
            if rng.random() < 0.1:  # a park
                pts = np.array([rotate(cx + bu + dx, cy + bv + dy, cx, cy, theta)
                                for dx, dy in ((16, 16), (block - 16, 16), (block - 16, block - 16), (16, block - 16))])
                b.area(pts, GREEN)
                for _ in range(12):
                    x, y = rotate(cx + bu + rng.uniform(20, block - 20), cy + bv + rng.uniform(20, block - 20), cx, cy, theta)
                    b.circle(x, y, rng.uniform(2.5, 4.5), (60, 92, 48), height=6)
                continue
            sw, sh = rng.uniform(20, 28), rng.uniform(11, 15)
            for du in np.arange(bu + 18, bu + block - 18, sw + 7):
                for dv in np.arange(bv + 18, bv + block - 18, sh + 9):
                    x, y = rotate(cx + du + sw / 2, cy + dv + sh / 2, cx, cy, theta)
                    b.building(x, y, sw, sh, theta, rng.uniform(15, 32), clearance=2)


def _style_radial(b: SceneBuilder) -> None:
    """Heliopolis: roundabouts joined by straight and diagonal roads into triangular blocks."""
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    sp = rng.uniform(300, 360)
    nodes = {}
    for i in range(-1, int(W / sp) + 2):
        for j in range(-1, int(H / sp) + 2):
            nodes[i, j] = (i * sp + rng.uniform(-40, 40), j * sp + rng.uniform(-40, 40))
    for (i, j), p in nodes.items():
        for di, dj, w in ((1, 0, 18), (0, 1, 18), (1, 1, 12), (1, -1, 12)):
            q = nodes.get((i + di, j + dj))
            if q is not None:
                b.road([p, q], w)
    for p in nodes.values():
        r = rng.uniform(16, 26)
        b.circle(p[0], p[1], r + 9, ASPHALT, above=False, block=True)
        b.circle(p[0], p[1], r, GREEN, above=False)
        for k in range(8):
            a = k * math.pi / 4
            b.circle(p[0] + 0.6 * r * math.cos(a), p[1] + 0.6 * r * math.sin(a), 3, (60, 92, 48), height=7)
    pts = np.array(list(nodes.values()))
    for _ in range(int(W * H / 90)):
        x, y = rng.uniform(0, W), rng.uniform(0, H)
        near = pts[np.argmin(((pts - (x, y)) ** 2).sum(1))]
        ang = math.degrees(math.atan2(y - near[1], x - near[0]))
        b.building(x, y, rng.uniform(14, 22), rng.uniform(12, 18), ang, rng.uniform(10, 24), clearance=2.5)


def _style_compounds(b: SceneBuilder) -> None:
    """Sheikh Zayed: curved roads, gated compounds of villas with pools, parks and bare land."""
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    xs = np.linspace(-50, W + 50, 80)
    for k in range(max(2, int(H / 350))):
        v0, amp, lam, ph = rng.uniform(0, H), rng.uniform(40, 120), rng.uniform(400, 900), rng.uniform(0, 6.3)
        b.road(np.column_stack([xs, v0 + amp * np.sin(xs / lam * 2 * math.pi + ph)]), rng.uniform(16, 22))
    ys = np.linspace(-50, H + 50, 80)
    for k in range(max(1, int(W / 450))):
        u0, amp, lam, ph = rng.uniform(0, W), rng.uniform(40, 120), rng.uniform(400, 900), rng.uniform(0, 6.3)
        b.road(np.column_stack([u0 + amp * np.sin(ys / lam * 2 * math.pi + ph), ys]), rng.uniform(14, 20))
    for _ in range(max(1, int(W * H / 250_000))):  # undeveloped land
        cx, cy, r = rng.uniform(0, W), rng.uniform(0, H), rng.uniform(60, 140)
        ang = np.sort(rng.uniform(0, 2 * math.pi, 9))
        rad = r * rng.uniform(0.6, 1.0, 9)
        b.area(np.column_stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)]), SAND)
    for _ in range(max(1, int(W * H / 400_000))):  # parks
        cx, cy, r = rng.uniform(0, W), rng.uniform(0, H), rng.uniform(40, 80)
        ang = np.linspace(0, 2 * math.pi, 14, endpoint=False)
        b.area(np.column_stack([cx + r * np.cos(ang), cy + 0.7 * r * np.sin(ang)]), GREEN)
        for _ in range(15):
            b.circle(cx + rng.uniform(-0.8, 0.8) * r, cy + rng.uniform(-0.5, 0.5) * r, rng.uniform(2, 4), (58, 90, 46), height=6)
    for _ in range(int(W * H / 1_500)):  # gated compounds (tries)
        cw, ch = rng.uniform(90, 200), rng.uniform(80, 170)
        cx, cy = rng.uniform(0, W), rng.uniform(0, H)
        outline = rect(cx, cy, cw, ch, 0)
        if not b.free(outline, 2):
            continue
        b.area(outline, (178, 170, 132), block=False)
        b.road(np.vstack([outline, outline[:1]]), 1.6, (222, 214, 196), clearance=0)
        b.road([(cx - cw / 2 + 4, cy), (cx + cw / 2 - 4, cy)], 7, (120, 118, 112), clearance=1)
        for du in np.arange(cx - cw / 2 + 14, cx + cw / 2 - 14, rng.uniform(24, 30)):
            for side in (-1, 1):
                for dv in np.arange(12, ch / 2 - 10, 26):
                    vy = cy + side * dv
                    if b.building(du, vy, rng.uniform(12, 16), rng.uniform(11, 14), 0, rng.uniform(7, 10), clearance=2):
                        if rng.random() < 0.5:
                            b.area(rect(du + 10, vy, 4, 8, 0), POOL, block=False)


def _irregular_fabric(b: SceneBuilder, size: tuple[float, float], clearance: float, jitter: float, height, n_per_m2: float) -> None:
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    for _ in range(int(W * H * n_per_m2)):
        x, y = rng.uniform(0, W), rng.uniform(0, H)
        b.building(x, y, rng.uniform(*size), rng.uniform(*size), rng.normal(8, 10), rng.uniform(*height),
                   clearance=clearance, jitter=jitter)


def _wandering(b: SceneBuilder, n: int, width: float, step: float, colour=DIRT_ROAD) -> None:
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    for _ in range(n):
        p = np.array([rng.uniform(0, W), rng.uniform(0, H)])
        ang = rng.uniform(0, 2 * math.pi)
        pts = [p.copy()]
        for _ in range(int(1.2 * max(W, H) / step)):
            ang += rng.normal(0, 0.35)
            p = p + step * np.array([math.cos(ang), math.sin(ang)])
            pts.append(p.copy())
        b.road(np.array(pts), width, colour)


def _style_historic(b: SceneBuilder) -> None:
    """Fatimid Cairo: dense old fabric, winding lanes, large mosques with courtyards and domes."""
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    _wandering(b, max(2, int(W * H / 200_000)), 9, 25, ASPHALT)
    for _ in range(max(2, int(W * H / 120_000))):
        s = rng.uniform(45, 75)
        x, y, ang = rng.uniform(0, W), rng.uniform(0, H), rng.uniform(0, 90)
        outer = rect(x, y, s, s, ang)
        if not b.free(outer, 3):
            continue
        b.building(x, y, s, s, ang, 14, clearance=3, colour=(212, 200, 176), era=0)
        b.scene.polygons.append(Polygon(rect(x, y, 0.55 * s, 0.55 * s, ang), (228, 220, 200), True, 0.5))
        ox, oy = rotate(x + 0.3 * s, y + 0.3 * s, x, y, ang)
        b.circle(ox, oy, 0.12 * s, (196, 188, 170), height=22)
        mx, my = rotate(x - 0.42 * s, y + 0.42 * s, x, y, ang)
        b.circle(mx, my, 2.2, (220, 214, 200), height=45)
    _wandering(b, int(W * H / 45_000), 3.5, 12)
    _irregular_fabric(b, (8, 17), 0.6, 0.8, (8, 18), 1 / 25)


def _style_informal(b: SceneBuilder) -> None:
    """Manshiet Naser: very dense, irregular small buildings, narrow clearances, roof clutter."""
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    _wandering(b, max(2, int(W * H / 60_000)), 3.0, 10)
    _irregular_fabric(b, (5, 10), 0.35, 0.5, (6, 15), 1 / 28)
    for _ in range(int(W * H / 60)):  # water tanks and clutter on roofs
        x, y = rng.uniform(0, W), rng.uniform(0, H)
        c = (225, 225, 220) if rng.random() < 0.5 else (70, 66, 62)
        b.circle(x, y, rng.uniform(0.5, 1.2), c, height=0.5)


def _style_alleys(b: SceneBuilder) -> None:
    """Al-Khsus: long narrow parallel alleys between strips of attached houses, fields at the edge."""
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    theta = rng.uniform(10, 35)
    cx, cy, ext = W / 2, H / 2, 0.8 * max(W, H)
    field_edge = rng.uniform(0.12, 0.22) * W
    b.area(np.array([(0, 0), (field_edge, 0), (field_edge, H), (0, H)]), FIELD)
    for k in range(int(H / 6)):
        y = k * 6.0
        b.area(np.array([(0, y), (field_edge, y), (field_edge, y + 2.5), (0, y + 2.5)]), (86, 116, 60), block=False)
    spacing = rng.uniform(26, 34)
    for t in np.arange(-ext, ext, spacing):
        b.road([rotate(cx - ext, cy + t, cx, cy, theta), rotate(cx + ext, cy + t, cx, cy, theta)], 3.2, DIRT_ROAD, clearance=0.8)
    for t in np.arange(-ext, ext, rng.uniform(260, 380)):
        b.road([rotate(cx + t, cy - ext, cx, cy, theta), rotate(cx + t, cy + ext, cx, cy, theta)], 10, ASPHALT)
    depth = (spacing - 9.0) / 2
    strips = []  # attached houses: each checked against roads, the strip blocked as a whole after
    for t in np.arange(-ext, ext, spacing):
        for dv in (t + 4.0 + depth / 2, t + spacing - 4.0 - depth / 2):
            s = -ext
            while s < ext:
                wu = rng.uniform(7, 13)
                x, y = rotate(cx + s + wu / 2, cy + dv, cx, cy, theta)
                if 0 < x < W and 0 < y < H:
                    b.building(x, y, wu - 0.4, depth - 0.3, theta, rng.uniform(8, 16), clearance=0.1, block=False)
                s += wu
            x, y = rotate(cx, cy + dv, cx, cy, theta)
            strips.append(rect(x, y, 2 * ext, depth, theta))
    for pts in strips:
        b.block(pts, 0)


def _style_rows(b: SceneBuilder) -> None:
    """5th Settlement: wide roads, back-to-back rows of townhouses with small green strips."""
    W, H, rng = b.scene.width_m, b.scene.height_m, b.rng
    theta = rng.uniform(-10, 10) + 45
    cx, cy, ext = W / 2, H / 2, 0.8 * max(W, H)
    bw, bh = rng.uniform(180, 240), rng.uniform(110, 140)
    for t in np.arange(-ext, ext, bw):
        b.road([rotate(cx + t, cy - ext, cx, cy, theta), rotate(cx + t, cy + ext, cx, cy, theta)], 24)
    for t in np.arange(-ext, ext, bh):
        b.road([rotate(cx - ext, cy + t, cx, cy, theta), rotate(cx + ext, cy + t, cx, cy, theta)], 14)
    for bu in np.arange(-ext, ext, bw):
        for bv in np.arange(-ext, ext, bh):
            x0, y0 = rotate(cx + bu + bw / 2, cy + bv + bh / 2, cx, cy, theta)
            if not (-bw < x0 < W + bw and -bh < y0 < H + bh):
                continue
            unit_w, unit_d = rng.uniform(8, 10), rng.uniform(12, 14)
            for r, dv in enumerate(np.arange(bv + 14, bv + bh - 14, 2 * unit_d + 10)):
                gx, gy = rotate(cx + bu + bw / 2, cy + dv + 2 * unit_d + 5, cx, cy, theta)
                b.area(rect(gx, gy, bw - 30, 5, theta), GREEN, block=False)
                for du in np.arange(bu + 16, bu + bw - 16, unit_w):
                    for k in (0, 1):
                        x, y = rotate(cx + du + unit_w / 2, cy + dv + unit_d * (k + 0.5), cx, cy, theta)
                        b.building(x, y, unit_w - 0.3, unit_d - 0.3, theta, rng.uniform(9, 13), clearance=0.1, block=False)
                    if rng.random() < 0.3:
                        tx, ty = rotate(cx + du + unit_w / 2, cy + dv + 2 * unit_d + 5, cx, cy, theta)
                        b.circle(tx, ty, rng.uniform(1.5, 2.8), (58, 92, 46), height=5)
                rx, ry = rotate(cx + bu + bw / 2, cy + dv + unit_d, cx, cy, theta)
                b.block(rect(rx, ry, bw - 32, 2 * unit_d, theta), 0)


STYLES: dict[str, Callable[[SceneBuilder], None]] = {
    "grid": _style_grid,
    "radial": _style_radial,
    "compounds": _style_compounds,
    "historic": _style_historic,
    "informal": _style_informal,
    "alleys": _style_alleys,
    "rows": _style_rows,
}


def generate_scene(spec: DistrictSpec, seed: int = 0) -> Scene:
    """Build the vector scene of one district (deterministic in ``spec`` and ``seed``)."""
    mercator_per_ground = 1.0 / math.cos(math.radians(spec.lat))  # Web Mercator metres per ground metre
    width_m = spec.width_px * mercator_m_per_px(SPEC_ZOOM) / mercator_per_ground
    height_m = spec.height_px * mercator_m_per_px(SPEC_ZOOM) / mercator_per_ground
    key = sum((i + 1) * ord(c) for i, c in enumerate(spec.slug))
    rng = np.random.default_rng([seed, key])
    b = SceneBuilder(width_m, height_m, spec.style, rng)
    STYLES[spec.style](b)
    n_new = max(1, int(0.05 * b.scene.buildings))
    small = spec.style in ("informal", "historic", "alleys")
    b.fill_new_buildings(n_new, (6, 10) if small else (10, 18), (6, 14))
    b.new_roads(max(1, int(width_m * height_m / 1_500_000)), 8)
    b.scene.finalize()
    return b.scene
