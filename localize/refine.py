"""Metre-level refinement: the query's stride-4 features correlated over the reference's, around a candidate.

At index time the store keeps the district map's features at the backbone's ``refine`` role
(:mod:`localize.registry`; VGG16: block3_conv3, "block3" below) at its own network scale
(one cell every 4 network px: 1.8 map px for 500 px windows), each cell
projected by a whitened PCA learnt on the map (:class:`RefineCodec`, 64 values) and stored
as float16 (:class:`ReferenceMap`). At query time the north-up query's block3 map, encoded
the same way, is slid over the reference cells within a search margin around a retrieval
candidate (mean cosine per offset, one convolution). The highest peak, refined to a
sub-cell offset by a parabola through it and its neighbours on each axis
(:func:`find_peak`, the one peak finder of the search), gives the position. A peak on the edge of the search means the place lies beyond it: that
candidate is "not found here". The candidate's *margin* (its peak minus the best peak
more than :data:`PEAK_EXCLUSION` cells away) measures how distinctive the match is:
look-alike fields give flat surfaces with several near-equal peaks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .descriptors import whitened_pca
from .errors import QueryError
from .registry import BACKBONE_SPECS, DEFAULT_BACKBONE, FINE_ROLE, TAP_STRIDE

#: The fine stage reads the reference map around the best candidate at ``fine_scale`` times the
#: store's network scale and correlates the deepest of the backbone's ``fine`` taps whose cells
#: are there at most :data:`FINE_CELL` network px of the store's scale (VGG16: block2_conv2 at
#: scale 1, block3_conv3 from scale 2: deeper features on cells as fine).
FINE_CELL = 2
#: The range of fine-stage scales allowed.
FINE_SCALES = (1.0, 4.0)
REFINE_DIMS = 64
#: Cells around a peak that belong to it (the rest of the surface holds its rivals).
PEAK_EXCLUSION = 3


@dataclass
class RefineCodec:
    """Block3 cell features to ``dims`` whitened PCA values, L2-normalised per cell."""

    mean: np.ndarray  # (C,)
    proj: np.ndarray  # (C, dims)

    @classmethod
    def fit(cls, cells: np.ndarray, dims: int = REFINE_DIMS, shrink: float = 0.2) -> RefineCodec:
        """Learn the projection from sample cells (N, C)."""
        mean, proj = whitened_pca(cells.astype(np.float32), min(dims, cells.shape[1]), shrink)
        return cls(mean, proj)

    @property
    def dims(self) -> int:
        return int(self.proj.shape[1])

    def encode(self, fmap: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Encoded cells (dims, h, w) float32, unit length, of a block3 map (C, h, w)."""
        f = torch.as_tensor(np.asarray(fmap, np.float32) if not isinstance(fmap, torch.Tensor) else fmap).float()
        c, h, w = f.shape
        z = torch.from_numpy(self.proj).T @ (f.reshape(c, -1) - torch.from_numpy(self.mean)[:, None])
        return unit_cells(z).reshape(-1, h, w)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "proj": self.proj}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> RefineCodec:
        return cls(np.asarray(a["mean"], np.float32), np.asarray(a["proj"], np.float32))


@dataclass
class Match:
    """Where a query fits around one candidate: window upper-left (col, row) in map px, the
    peak's mean cosine, its margin over the best rival peak, and whether it lies on the edge
    of the search (then the place is not here)."""

    col: float
    row: float
    peak: float
    margin: float
    border: bool


def correlate(region: torch.Tensor, query: torch.Tensor, kernels: dict | None = None) -> np.ndarray:
    """Sum over channels of the cross-correlation of ``query`` (C, h, w) at every offset where it
    lies inside ``region`` (C, H, W): (H - h + 1, W - w + 1), by FFT (a large kernel over a small
    search is many times faster so than as a convolution). ``kernels`` keeps the query's
    transform by FFT size, for a query searched in many regions."""
    (_, hh, ww), (_, h, w) = region.shape, query.shape
    size = (_fft_size(hh), _fft_size(ww))
    kernel = kernels.get(size) if kernels is not None else None
    if kernel is None:
        kernel = torch.fft.rfft2(torch.flip(query, (1, 2)), s=size)
        if kernels is not None:
            kernels[size] = kernel
    prod = (torch.fft.rfft2(region, s=size) * kernel).sum(0)
    return torch.fft.irfft2(prod, s=size)[h - 1:hh, w - 1:ww].numpy()


def _fft_size(n: int) -> int:
    """The smallest size >= n whose only prime factors are 2, 3 and 5 (fast FFTs)."""
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return n
        n += 1


def window_sums(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """Sums of ``a`` (H, W) over every (h, w) window, (H - h + 1, W - w + 1), by a summed-area table."""
    sat = np.pad(a, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    return sat[h:, w:] - sat[:-h, w:] - sat[h:, :-w] + sat[:-h, :-w]


def parabola_offset(a: float, b: float, c: float) -> float:
    """Where the peak of samples (-1, a), (0, b), (1, c) lies, in [-1, 1]: the vertex of the parabola
    through them, never past the outer samples. With ``b`` the largest the vertex lies within
    [-0.5, 0.5] by construction; a parabola that does not open downwards says only which side is
    higher (+-1 towards it, 0 for a tie); a sample that is not finite (a masked neighbour), 0."""
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        return 0.0
    den = a - 2 * b + c
    if den < 0:
        return float(np.clip(0.5 * (a - c) / den, -1.0, 1.0))
    return float(np.sign(c - a))


@dataclass(frozen=True)
class Peak:
    """The highest cell (i, j) of a score surface, its sub-cell position (``row``, ``col``, in
    surface cells), its value, and whether it lies on an *open* edge of the surface (one the
    search could have gone past: the answer may lie beyond it)."""

    i: int
    j: int
    row: float
    col: float
    value: float
    border: bool


def find_peak(s: np.ndarray, open_edges: tuple[bool, bool, bool, bool] = (True, True, True, True)) -> Peak:
    """The peak of a score surface (rows, cols) with at least one finite value: its argmax, refined
    on each axis by :func:`parabola_offset` through its neighbours, and the edge test against the
    ``open_edges`` (top, bottom, left, right)."""
    i, j = (int(v) for v in np.unravel_index(int(np.argmax(s)), s.shape))
    rows, cols = s.shape
    top, bottom, left, right = open_edges
    border = (i == 0 and top) or (i == rows - 1 and bottom) or (j == 0 and left) or (j == cols - 1 and right)
    di = parabola_offset(s[i - 1, j], s[i, j], s[i + 1, j]) if 0 < i < rows - 1 else 0.0
    dj = parabola_offset(s[i, j - 1], s[i, j], s[i, j + 1]) if 0 < j < cols - 1 else 0.0
    return Peak(i, j, i + di, j + dj, float(s[i, j]), bool(border))


#: An offset whose window has a smaller share of valid map pixels cannot be the answer.
MIN_VALID = 0.95


class ReferenceMap:
    """A district map's encoded block3 cells (dims, rows, cols) float16 and the share of valid
    map pixels in each (rows, cols); cell (i, j) covers map pixels from ``(i, j) * cell_px``."""

    def __init__(self, cells: np.ndarray, cell_px: float, valid: np.ndarray | None = None) -> None:
        self.cells = cells
        self.cell_px = float(cell_px)
        self.valid = valid if valid is not None else np.ones(cells.shape[1:], np.float32)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.cells.shape[1]), int(self.cells.shape[2])

    @torch.no_grad()
    def search(self, query: torch.Tensor, col: float, row: float, margin_px: float,
               kernels: dict | None = None, weight: torch.Tensor | None = None) -> Match | None:
        """Find the encoded query map (dims, h, w) within ``margin_px`` map px of the window at
        upper-left (``col``, ``row``) map px; None if no offset fits inside the map. ``kernels``:
        see :func:`correlate`; ``weight`` (h, w): each query cell's weight (0 for one off the
        frame, :func:`localize.views.shifted_view`), the cosine averaged over the rest."""
        h, w = query.shape[1:]
        query, count = _weighted(query, weight)
        m = max(1, int(np.ceil(margin_px / self.cell_px)))
        r0, c0 = int(round(row / self.cell_px)) - m, int(round(col / self.cell_px)) - m
        a0, b0 = max(r0, 0), max(c0, 0)
        a1, b1 = min(r0 + 2 * m + h, self.shape[0]), min(c0 + 2 * m + w, self.shape[1])
        if a1 - a0 < h or b1 - b0 < w:
            return None
        region = torch.from_numpy(self.cells[:, a0:a1, b0:b1].astype(np.float32))
        s = correlate(region, query, kernels) / count
        share = window_sums(self.valid[a0:a1, b0:b1].astype(np.float64), h, w) / (h * w)
        s = np.where(share >= MIN_VALID, s, -np.inf)
        if not np.isfinite(s).any():
            return None
        # the search's own edges (not the map's): the best offset may lie beyond them
        p = find_peak(s, (a0 > 0, a1 < self.shape[0], b0 > 0, b1 < self.shape[1]))
        rivals = s.copy()
        k = PEAK_EXCLUSION
        rivals[max(0, p.i - k):p.i + k + 1, max(0, p.j - k):p.j + k + 1] = -np.inf
        margin = float(p.value - rivals.max()) if np.isfinite(rivals.max()) else 0.0
        return Match(col=(b0 + p.col) * self.cell_px, row=(a0 + p.row) * self.cell_px, peak=p.value,
                     margin=margin, border=p.border)


def _weighted(query: torch.Tensor, weight: torch.Tensor | None) -> tuple[torch.Tensor, float]:
    """The query's cells times their weights, and the weights' sum (every cell's 1 without)."""
    if weight is None:
        return query, float(query.shape[1] * query.shape[2])
    return query * weight, max(float(weight.sum()), 1.0)


def check_fine_scale(fine_scale: float) -> float:
    """``fine_scale`` if it lies in :data:`FINE_SCALES`, else :class:`QueryError`."""
    lo, hi = FINE_SCALES
    if not lo <= fine_scale <= hi:
        raise QueryError(f"the fine stage's scale must lie in [{lo:g}, {hi:g}], got {fine_scale}")
    return fine_scale


def fine_tap(fine_scale: float, taps: tuple[str, ...] | None = None) -> str:
    """The fine stage's tap at ``fine_scale`` times the store's network scale: the first (deepest)
    of the backbone's ``fine`` taps (default: the default backbone's) whose cells are at most
    :data:`FINE_CELL` network px of the store's scale."""
    check_fine_scale(fine_scale)
    taps = taps or BACKBONE_SPECS[DEFAULT_BACKBONE].roles[FINE_ROLE]
    fit = [t for t in taps if TAP_STRIDE[t] / fine_scale <= FINE_CELL + 1e-9]
    if not fit:
        raise QueryError(f"no fine-stage tap of {', '.join(taps)} has cells of at most {FINE_CELL} px at "
                         f"scale {fine_scale:g}")
    return fit[0]


def unit_cells(f: torch.Tensor) -> torch.Tensor:
    """A map's cells (C, ...) scaled to unit length along C (a zero cell stays near zero)."""
    return f / f.norm(dim=0, keepdim=True).clamp_min(1e-6)


@torch.no_grad()
def fine_search(backbone, ref, query: torch.Tensor, col: float, row: float, scale: float,
                margin_px: float, tap: str, weight: torch.Tensor | None = None) -> Match | None:
    """The fine stage: the query's ``tap`` map (C, h, w), L2-normalised per cell, slid over the
    reference map's own ``tap`` features within ``margin_px`` of the window at upper-left (col,
    row) map px; ``ref`` is the :class:`geotiles.maps.DistrictMap`, read at ``scale`` network px
    per map px (as the query was); ``weight`` as :meth:`ReferenceMap.search` takes it. None when
    the search reaches past the map."""
    from rasterio.windows import Window

    stride = TAP_STRIDE[tap]
    cell = stride / scale  # map px per fine cell
    m = max(1, int(np.ceil(margin_px / cell)))
    h, w = query.shape[1:]
    r0, c0 = row - m * cell, col - m * cell
    size = ((h + 2 * m) * stride, (w + 2 * m) * stride)
    rgb, valid = ref.read(Window(c0, r0, size[1] / scale, size[0] / scale), size)
    if valid.mean() < MIN_VALID:
        return None
    f = backbone.features(torch.from_numpy(rgb)[None], tap)[0]
    f = unit_cells(f)
    query, count = _weighted(query, weight)
    p = find_peak(correlate(f, query) / count)
    return Match(col=c0 + p.col * cell, row=r0 + p.row * cell, peak=p.value, margin=0.0, border=p.border)
