"""The query as the network sees it: poses to try, and the store's window cut from the image.

A *pose* is a heading (where the image's top points, degrees clockwise from north) and a
factor on the image's ground sampling distance. :func:`to_network` resamples a query image
(H, W, 3) uint8 of ``gsd_m`` ground metres per pixel to a store's network scale, turns it
north-up and cuts the store's window about its centre; :func:`shifted_view` cuts it about a
point off the centre (an image over the map's edge), with the mask of its pixels on the image
(:func:`share_on_image`: their share, without cutting it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from .errors import QueryError
from .features import Grid

#: Headings tried when none is given (the refinement's block3 match fades beyond about 5 degrees
#: off: 10 degree steps leave at most 5), and the widest step inside a heading tolerance (degrees).
ROTATION_STEP_DEG = 10.0
TOLERANCE_STEP_DEG = 7.5
#: Scales tried inside a GSD tolerance, this far apart.
SCALE_STEP = 0.05
@dataclass(frozen=True)
class Pose:
    """How a query view is made: the heading its top points to (degrees clockwise from north)
    and the factor its ground sampling distance is multiplied by."""

    heading_deg: float
    scale: float = 1.0


def search_poses(heading_deg: float | None, heading_tolerance_deg: float = 0.0,
                 scale_tolerance: float = 0.0) -> list[Pose]:
    """The poses to try: headings (the given one, every :data:`TOLERANCE_STEP_DEG` or finer within
    the tolerance, or every :data:`ROTATION_STEP_DEG` of the circle when unknown) times scales
    (1, and every :data:`SCALE_STEP` within the GSD tolerance)."""
    if heading_deg is not None and not math.isfinite(heading_deg):
        raise QueryError(f"heading must be a finite number of degrees, got {heading_deg}")
    if not 0 <= heading_tolerance_deg <= 180:
        raise QueryError(f"heading tolerance must lie in [0, 180] degrees, got {heading_tolerance_deg}")
    if not 0 <= scale_tolerance < 0.5:
        raise QueryError(f"scale tolerance must lie in [0, 0.5), got {scale_tolerance}")
    if heading_deg is None:
        headings = list(np.arange(0.0, 360.0, ROTATION_STEP_DEG))
    elif heading_tolerance_deg > 0:
        n = max(1, math.ceil(heading_tolerance_deg / TOLERANCE_STEP_DEG))
        headings = [heading_deg + heading_tolerance_deg * k / n for k in range(-n, n + 1)]
    else:
        headings = [heading_deg]
    n = math.ceil(scale_tolerance / SCALE_STEP - 1e-9)
    scales = [1.0 + scale_tolerance * k / n for k in range(-n, n + 1)] if n else [1.0]
    return [Pose(float(h) % 360.0, float(s)) for h in headings for s in scales]


class Windowed(Protocol):
    """What :func:`to_network` needs of a store: its windows' grid and ground metres per map pixel."""

    grid: Grid
    gsd_m: float


def north_up_side_m(image: np.ndarray, gsd_m: float, heading_deg: float | None) -> float:
    """The side (ground m) of the largest north-up square about the centre of an image of
    ``gsd_m`` ground metres per pixel whose top points to ``heading_deg`` (clockwise from north)."""
    a = math.radians(heading_deg or 0.0)
    return min(image.shape[:2]) * gsd_m / (abs(math.cos(a)) + abs(math.sin(a)))


def covers(image: np.ndarray, gsd_m: float, store: Windowed, heading_deg: float | None) -> bool:
    """Whether the image holds the store's north-up window about its centre when turned from
    ``heading_deg`` (3% short is tolerated)."""
    need_m = store.grid.window_px * store.gsd_m
    return north_up_side_m(image, gsd_m, heading_deg) >= 0.97 * need_m


def to_network(image: np.ndarray, gsd_m: float, store: Windowed, heading_deg: float | None,
               size: int | None = None) -> np.ndarray:
    """The query (H, W, 3) uint8 as the store's network input (size, size, 3): the north-up window
    of the store's ground size about the image's centre, at the store's network scale.

    The image is area-averaged to the network scale first (as the store read its map), then
    turned so north is up (its top points to ``heading_deg``, clockwise from north) and cut
    about its exact centre (bilinear, sub-pixel); a north-up image whose centred window falls
    on whole pixels is cut and resized directly, with no interpolation beyond the area average.
    """
    _check(image, gsd_m)
    g = store.grid
    size = size or g.input_px
    h, w = image.shape[:2]
    if not covers(image, gsd_m, store, heading_deg):
        side_m = north_up_side_m(image, gsd_m, heading_deg)
        raise QueryError(f"the query covers {side_m:.0f} m, the store's windows {g.window_px * store.gsd_m:.0f} m: "
                         "use a store built with a smaller --window, or a wider image")
    if not heading_deg:
        c = int(round(g.window_px * store.gsd_m / gsd_m))  # query px the window spans
        if c <= min(h, w) and (h - c) % 2 == 0 and (w - c) % 2 == 0:
            r0, c0 = (h - c) // 2, (w - c) // 2
            return cv2.resize(image[r0:r0 + c, c0:c0 + c], (size, size), interpolation=cv2.INTER_AREA)
    return turned_square(image, gsd_m, heading_deg, g.window_px * store.gsd_m, size)


def shifted_view(image: np.ndarray, gsd_m: float, store: Windowed, heading_deg: float | None,
                 shift_px: tuple[float, float], size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The store's north-up window cut about a point ``shift_px`` map px (right, down) from the
    image's centre, as :func:`to_network` cuts it about the centre: (view (size, size, 3) uint8,
    on_image (size, size) bool, the view's pixels that lie on the image; the rest reflect it).

    Where the window about a frame's centre would reach past the map's edge, a window shifted
    inwards still lies on it, and on most of the frame.
    """
    _check(image, gsd_m)
    size = size or store.grid.input_px
    shift_m = (shift_px[0] * store.gsd_m, shift_px[1] * store.gsd_m)
    small, m = _affine(image, gsd_m, store.grid.window_px * store.gsd_m, heading_deg, size, shift_m)
    view = cv2.warpAffine(small, m, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)
    ones = np.ones(small.shape[:2], np.uint8)
    on = cv2.warpAffine(ones, m, (size, size), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return view, on.astype(bool)


def turned_square(image: np.ndarray, gsd_m: float, heading_deg: float | None, side_m: float,
                  size: int) -> np.ndarray:
    """The north-up square of ``side_m`` ground metres about the centre of an image of ``gsd_m``
    metres per pixel whose top points to ``heading_deg``, at ``size`` px (size, size, 3) uint8,
    as :func:`to_network` cuts a window (area-averaged first, then turned, bilinear); what lies
    beyond the image reflects it."""
    _check(image, gsd_m)
    small, m = _affine(image, gsd_m, side_m, heading_deg, size, (0.0, 0.0))
    return cv2.warpAffine(small, m, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


def share_on_image(shape: tuple[int, ...], gsd_m: float, store: Windowed, heading_deg: float | None,
                   shift_px: tuple[float, float], samples: int = 24) -> float:
    """The share of the window that :func:`shifted_view` cuts from an image of ``shape`` (H, W, ...)
    that lies on the image (from ``samples`` squared points spread over it)."""
    h, w = shape[:2]
    a = math.radians(heading_deg or 0.0)
    k = store.gsd_m / gsd_m  # image px per map px
    u = (np.arange(samples) + 0.5) / samples * store.grid.window_px - store.grid.window_px / 2
    du, dv = np.meshgrid(u + shift_px[0], u + shift_px[1])
    # a north-up offset turns by the heading into the image (as in _affine)
    x = (w - 1) / 2 + k * (math.cos(a) * du + math.sin(a) * dv)
    y = (h - 1) / 2 + k * (-math.sin(a) * du + math.cos(a) * dv)
    return float(np.mean((x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)))


def _check(image: np.ndarray, gsd_m: float) -> None:
    if image.ndim != 3 or image.shape[2] != 3:
        raise QueryError(f"query images must be RGB (H, W, 3), got shape {image.shape}")
    if not gsd_m > 0 or not math.isfinite(gsd_m):
        raise QueryError(f"ground sampling distance must be a positive number of metres, got {gsd_m}")


def _affine(image: np.ndarray, gsd_m: float, side_m: float, heading_deg: float | None, size: int,
            shift_m: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The image area-averaged towards the network scale, and the inverse map (2, 3) from network
    px (cv2 centres) to its px of the north-up square of ``side_m`` ground metres about the point
    ``shift_m`` metres (right, down) from its centre."""
    h, w = image.shape[:2]
    a = math.radians(heading_deg or 0.0)
    crop = side_m / gsd_m  # query px the window spans
    f = size / crop  # network px per query px
    if f < 1:
        nw, nh = max(1, round(w * f)), max(1, round(h * f))
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        kx, ky = w / nw / crop * size, h / nh / crop * size  # small px per network px, per axis (about 1)
        kx, ky = 1 / kx, 1 / ky
        h, w = nh, nw
    else:
        kx = ky = 1 / f
    # network px -> image px: the image shows north-up ground turned anticlockwise by the heading,
    # so a north-up offset turns by the heading into the image
    cos, sin = math.cos(a), math.sin(a)
    m = np.array([[kx * cos, kx * sin, 0.0], [-ky * sin, ky * cos, 0.0]])
    cout = (size - 1) / 2
    du, dv = (v * size / side_m for v in shift_m)  # the window's centre, network px from the image's
    m[:, 2] = [(w - 1) / 2 - (m[0, 0] + m[0, 1]) * cout + m[0, 0] * du + m[0, 1] * dv,
               (h - 1) / 2 - (m[1, 0] + m[1, 1]) * cout + m[1, 0] * du + m[1, 1] * dv]
    return image, m
