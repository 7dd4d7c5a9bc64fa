"""Metre-level refinement: correlate the query's block3 feature map against the reference map.

Around a retrieval candidate, the reference map (window plus a margin) and the
north-up query go through VGG16 to block3_conv3 (stride 4 at network scale); each
cell's channel vector is L2-normalised and the query map is slid over the
reference map (mean cosine per offset, one convolution). The peak, refined to a
sub-cell offset by fitting a parabola through it and its neighbours on each axis,
gives the query's position; its height is the candidate's support.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from rasterio.windows import Window
from torch.nn import functional as F

from geotiles.maps import DistrictMap

from .backbones import Backbone

REFINE_TAP = "block3_conv3"
REFINE_STRIDE = 4


@dataclass
class Refinement:
    """A refined position: window upper-left in map pixels (col, row) and its support."""

    col: float
    row: float
    score: float


def _normalised(f: torch.Tensor) -> torch.Tensor:
    return f / f.norm(dim=0, keepdim=True).clamp_min(1e-6)


def _parabola(a: float, b: float, c: float) -> float:
    """Offset in [-0.5, 0.5] of the peak of a parabola through (-1, a), (0, b), (1, c)."""
    den = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0


def query_map(backbone: Backbone, query: np.ndarray) -> torch.Tensor:
    """The normalised block3 map (C, h, w) of a north-up query already at network scale (H, W, 3)."""
    x = torch.from_numpy(np.ascontiguousarray(query.transpose(2, 0, 1)))[None]
    return _normalised(backbone.features(x, REFINE_TAP)[0])


@torch.no_grad()
def refine(backbone: Backbone, ref: DistrictMap, qmap: torch.Tensor, col: float, row: float,
           scale: float, margin_px: float) -> Refinement:
    """Register the query map ``qmap`` around the window at upper-left (``col``, ``row``) map px.

    ``scale`` is network input px per map px at which ``qmap`` was computed; ``margin_px``
    map px are searched on every side of the candidate.
    """
    cell = REFINE_STRIDE / scale  # map px per block3 cell
    m = int(np.ceil(margin_px / cell))
    h, w = qmap.shape[1:]
    r0, c0 = row - m * cell, col - m * cell
    size = (h + 2 * m) * REFINE_STRIDE, (w + 2 * m) * REFINE_STRIDE
    rgb, valid = ref.read(Window(c0, r0, size[1] / scale, size[0] / scale), size)
    rmap = _normalised(backbone.features(torch.from_numpy(rgb)[None], REFINE_TAP)[0])
    score = F.conv2d(rmap[None], qmap[None])[0, 0] / (h * w)  # (2m + 1, 2m + 1) mean cosine
    # offsets whose window reaches masked (outside) pixels cannot be the answer
    ok = torch.from_numpy(valid.astype(np.float32))[None, None]
    cover = F.avg_pool2d(ok, REFINE_STRIDE)[0, 0]
    cover = F.avg_pool2d(cover[None, None], (h, w), stride=1)[0, 0]
    score = torch.where(cover[: score.shape[0], : score.shape[1]] > 0.95, score, torch.full_like(score, -1.0))
    k = int(score.argmax())
    i, j = divmod(k, score.shape[1])
    s = score.numpy()
    di = _parabola(s[i - 1, j], s[i, j], s[i + 1, j]) if 0 < i < s.shape[0] - 1 else 0.0
    dj = _parabola(s[i, j - 1], s[i, j], s[i, j + 1]) if 0 < j < s.shape[1] - 1 else 0.0
    return Refinement(col=c0 + (j + dj) * cell, row=r0 + (i + di) * cell, score=float(s[i, j]))
