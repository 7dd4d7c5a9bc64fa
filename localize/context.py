"""The query's ground beyond the searched window, as evidence for where it lies.

A search compares the store's north-up window about the image's centre; an image turned to any
heading holds more ground than that, out to its inscribed disc (a turned square of side ``s``
holds a north-up window of side ``s / (|cos| + |sin|)``, at least ``s / sqrt(2)``, but a disc of
diameter ``s``). Where the heading is unknown, a window's look-alikes at other headings are the
misses (docs/experiments.md): ground the window never saw tells them apart. The image is turned
north-up at a candidate's pose, the disc about its centre given to the backbone, and so is the
reference map about the candidate; the cosine of their cells beyond the window, averaged, is the
candidate's *context* (about 0.15-0.25 at look-alikes, 0.3-0.55 at the right place on the NAIP
and Joplin pairs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from rasterio.windows import Window

from .refine import unit_cells
from .views import turned_square

#: Cells beyond the window that must lie on the disc and the map for a context to be measured.
MIN_CONTEXT_CELLS = 8
#: A context needs the disc to reach this far past the window (its diameter over the window's side),
#: and reaches no farther than MAX_REACH windows across (a photo many windows wide would cost passes
#: of many times the window's pixels for ground the look-alikes rarely share anyway).
MIN_REACH = 1.1
MAX_REACH = 2.0


@dataclass(frozen=True)
class ContextView:
    """How the ground about one image's centre is shown to the network: the north-up square of
    ``side_m`` ground metres at ``size_px`` network px, its cells (``cells`` across, of the tap's
    stride) and which of them count (on the image's disc, beyond the window: (cells, cells) bool)."""

    side_m: float
    size_px: int
    cells: int
    ring: np.ndarray


def context_view(image_shape: tuple[int, ...], gsd_m: float, window_m: float, input_px: int,
                 stride: int) -> ContextView | None:
    """The :class:`ContextView` of an image of ``image_shape`` (H, W, ...) at ``gsd_m`` ground metres
    per pixel, for a store whose windows span ``window_m`` metres at ``input_px`` network px and
    whose tap has ``stride``: the image's inscribed disc, at most :data:`MAX_REACH` windows across.
    None when the disc reaches too little past the window."""
    disc_m = min(image_shape[:2]) * gsd_m
    if disc_m < MIN_REACH * window_m:
        return None
    disc_m = min(disc_m, MAX_REACH * window_m)
    cells = max(1, int(round(disc_m / window_m * input_px / stride)))
    size = cells * stride
    side_m = size / input_px * window_m
    u = (np.arange(cells) + 0.5) * side_m / cells - side_m / 2  # cell centres, metres from the image's
    du, dv = np.meshgrid(u, u)
    cell_m = side_m / cells
    on_disc = np.hypot(du, dv) <= disc_m / 2 - cell_m / 2
    beyond = (np.abs(du) > window_m / 2) | (np.abs(dv) > window_m / 2)
    ring = on_disc & beyond
    if int(ring.sum()) < MIN_CONTEXT_CELLS:
        return None
    return ContextView(side_m, size, cells, ring)


def query_context(image: np.ndarray, gsd_m: float, heading_deg: float, view: ContextView) -> np.ndarray:
    """The image (H, W, 3) uint8 turned north-up from ``heading_deg`` (where its top points,
    clockwise from north), the square of ``view`` about its centre, (size, size, 3) uint8."""
    return turned_square(image, gsd_m, heading_deg, view.side_m, view.size_px)


def map_context(ref, centre_px: tuple[float, float], map_gsd_m: float,
                view: ContextView) -> tuple[np.ndarray, np.ndarray]:
    """The reference map's square of ``view`` about ``centre_px`` (col, row map px; ``ref`` a
    :class:`geotiles.maps.DistrictMap` of ``map_gsd_m`` ground metres per px): (rgb (size, size, 3)
    uint8, which of the view's cells lie on the map (cells, cells) bool)."""
    side = view.side_m / map_gsd_m
    col, row = centre_px
    rgb, valid = ref.read(Window(col - side / 2, row - side / 2, side, side), (view.size_px, view.size_px))
    k = view.size_px // view.cells
    on_map = valid[k // 2::k, k // 2::k][:view.cells, :view.cells]
    return np.ascontiguousarray(rgb.transpose(1, 2, 0)), on_map


def ring_cosine(query: torch.Tensor, reference: torch.Tensor, counted: np.ndarray) -> float | None:
    """The cosine of two (C, h, w) maps cell by cell, averaged over the ``counted`` cells (h, w)
    bool; None when fewer than :data:`MIN_CONTEXT_CELLS` count."""
    if int(counted.sum()) < MIN_CONTEXT_CELLS:
        return None
    cos = (unit_cells(query) * unit_cells(reference)).sum(0).numpy()
    value = float(cos[counted].mean())
    return value if math.isfinite(value) else None
