"""Structure search: where a query's edges line up with the map's, over the whole district.

Field boundaries, roads, shelterbelts and building outlines stay where they are while the
look of what lies between them changes with the season, the year and the provider (a field
dark in one rendering is bright in another). A CNN descriptor sees the look; this sees the
layout. Each image is reduced to its *orientation field*: the gradient as a complex number
squared (doubled angle, so an edge counts the same whichever side is brighter), divided by
the local gradient energy (so faint and strong edges weigh alike), smoothed. The query's
field, at the pose tried, is correlated with the district map's at every offset by FFT
(normalised cross-correlation, one pass over the whole map), and the highest peaks are
candidates beside the descriptor's (:mod:`localize.locate`).

The field has :data:`CELLS_PER_WINDOW` cells across one store window (5 m per cell for 500 m
windows), whatever the map's resolution, so its smoothing scales are fixed in cells. A
store keeps the map's field (float16, two planes) with each cell's share of valid pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from rasterio.windows import Window

from geotiles.maps import DistrictMap

from .refine import window_sums

#: Field cells across one store window.
CELLS_PER_WINDOW = 100
#: Cells trimmed from each side of a query's field (its gradients there see past the view).
BORDER = 4
#: Gaussian scales in cells: before the gradient, of the local energy it is divided by, of the field.
SMOOTH, NORMALISE, INTEGRATE = 1.0, 3.0, 2.0
#: An offset whose window has a smaller share of valid map pixels is never a peak.
MIN_VALID = 0.95
#: Field rows computed at once when a map is described, and the context read either side (the
#: chain of blurs and the gradient reaches 25 cells).
BAND_CELLS, HALO_CELLS = 512, 32


def orientation_field(rgb: np.ndarray) -> np.ndarray:
    """The orientation field (H, W) complex64 of an RGB image (H, W, 3) uint8 whose pixels are
    field cells."""
    g = cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255, (0, 0), SMOOTH)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    energy = cv2.GaussianBlur(gx * gx + gy * gy, (0, 0), NORMALISE) + 1e-3
    re = cv2.GaussianBlur((gx * gx - gy * gy) / energy, (0, 0), INTEGRATE)
    im = cv2.GaussianBlur(2 * gx * gy / energy, (0, 0), INTEGRATE)
    return (re + 1j * im).astype(np.complex64)


def query_template(view: np.ndarray) -> np.ndarray:
    """The field (h, w) complex64 of a north-up query view (the store window at
    :data:`CELLS_PER_WINDOW` px), less :data:`BORDER` cells each side."""
    return orientation_field(view)[BORDER:-BORDER, BORDER:-BORDER]


@dataclass
class Peak:
    """A structure candidate: the window's upper-left map px (col, row) and its correlation."""

    col: float
    row: float
    score: float


class StructureMap:
    """A district map's orientation field (rows, cols) complex64, each cell's share of valid map
    pixels (rows, cols), and the map px per cell; cell (i, j) covers map px from (i, j) * cell_px."""

    def __init__(self, field: np.ndarray, valid: np.ndarray, cell_px: float) -> None:
        self.field, self.valid, self.cell_px = field, valid, float(cell_px)
        self._spectra: dict[tuple[int, int], tuple[torch.Tensor, np.ndarray, np.ndarray]] = {}

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.field.shape[0]), int(self.field.shape[1])

    def _prepared(self, h: int, w: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
        """For templates of (h, w): the map's spectrum at the FFT size, the field's energy and the
        valid share of every (h, w) window (computed once per template size)."""
        if (h, w) not in self._spectra:
            rows, cols = self.shape
            size = (cv2.getOptimalDFTSize(rows + h), cv2.getOptimalDFTSize(cols + w))
            spectrum = torch.fft.fft2(torch.from_numpy(np.ascontiguousarray(self.field, np.complex64)), s=size)
            energy = window_sums(np.abs(self.field).astype(np.float64) ** 2, h, w)
            share = window_sums(self.valid.astype(np.float64), h, w) / (h * w)
            self._spectra[(h, w)] = (spectrum, np.sqrt(np.maximum(energy, 1e-9)), share)
        return self._spectra[(h, w)]

    def scores(self, template: np.ndarray) -> np.ndarray:
        """Normalised correlation (rows - h + 1, cols - w + 1) float32 of ``template`` (h, w) with
        the map at every offset (cell) where it lies inside; -inf where the window is not valid."""
        h, w = template.shape
        rows, cols = self.shape
        if h > rows or w > cols:
            return np.full((max(0, rows - h + 1), max(0, cols - w + 1)), -np.inf, np.float32)
        spectrum, norm, share = self._prepared(h, w)
        t = torch.from_numpy(np.ascontiguousarray(np.conj(template[::-1, ::-1]), np.complex64))
        c = torch.fft.ifft2(spectrum * torch.fft.fft2(t, s=spectrum.shape)).real[h - 1:rows, w - 1:cols].numpy()
        s = c / (norm * max(float(np.sqrt((np.abs(template) ** 2).sum())), 1e-9))
        return np.where(share >= MIN_VALID, s, -np.inf).astype(np.float32)

    def peaks(self, scores: np.ndarray, count: int, exclusion_px: float) -> list[Peak]:
        """The ``count`` highest peaks of ``scores``, none within ``exclusion_px`` map px of a
        higher one, as window upper-left map px (the template's :data:`BORDER` undone)."""
        s = scores.copy()
        k = max(1, int(round(exclusion_px / self.cell_px)))
        out = []
        while len(out) < count:
            i, j = np.unravel_index(int(np.argmax(s)), s.shape)
            if not np.isfinite(s[i, j]):
                break
            out.append(Peak((j - BORDER) * self.cell_px, (i - BORDER) * self.cell_px, float(s[i, j])))
            s[max(0, i - k):i + k + 1, max(0, j - k):j + k + 1] = -np.inf
        return out

    def at(self, scores: np.ndarray, col: float, row: float) -> float:
        """The score of the window at upper-left (col, row) map px (nearest offset); -inf off the map."""
        i, j = int(round(row / self.cell_px)) + BORDER, int(round(col / self.cell_px)) + BORDER
        if not (0 <= i < scores.shape[0] and 0 <= j < scores.shape[1]):
            return float("-inf")
        return float(scores[i, j])


def structure_cell_px(window_px: int) -> float:
    """Map px per field cell for stores of ``window_px`` px windows."""
    return window_px / CELLS_PER_WINDOW


def describe_map(m: DistrictMap, window_px: int) -> StructureMap:
    """The orientation field of a whole district map for windows of ``window_px`` map px, read
    band by band at field resolution with :data:`HALO_CELLS` of context either side (so the
    bands join exactly); cells past the map are invalid."""
    cell = structure_cell_px(window_px)
    rows, cols = int(np.ceil(m.height / cell)), int(np.ceil(m.width / cell))
    field = np.zeros((rows, cols), np.complex64)
    for i0 in range(0, rows, BAND_CELLS):
        i1 = min(rows, i0 + BAND_CELLS)
        a, b = max(0, i0 - HALO_CELLS), min(rows, i1 + HALO_CELLS)
        rgb, _ = m.read(Window(0, a * cell, cols * cell, (b - a) * cell), (b - a, cols))
        field[i0:i1] = orientation_field(np.ascontiguousarray(rgb.transpose(1, 2, 0)))[i0 - a:i1 - a]
    return StructureMap(field, m.valid_share(cell, rows, cols), cell)
