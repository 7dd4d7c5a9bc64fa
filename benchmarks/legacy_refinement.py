"""The refinement this project shipped before stored refinement cells (kept only to be measured
against, side by side, in ``benchmarks/retrieval.py``; not used by the library).

North-up queries: retrieval's top 5 windows; around each, the reference map is read and run
through VGG16 to block3_conv3 (stride 4) within max(1.5 strides, 0.1 window) and the query's
block3 map correlated over it (mean cosine, parabolic sub-cell peak; a peak on the edge is
still taken); the best-correlated candidate is then registered again at twice the scale, two
coarse cells around it, with the central 60% of the query.
"""

from __future__ import annotations

import numpy as np
import torch
from rasterio.windows import Window
from torch.nn import functional as F

from geotiles.maps import DistrictMap
from localize.backbones import Backbone
from localize.featurestore import FeatureStore
from localize.views import to_network

TAP, STRIDE, FINE, FINE_CENTRE = "block3_conv3", 4, 2, 0.6


def _normalised(f: torch.Tensor) -> torch.Tensor:
    return f / f.norm(dim=0, keepdim=True).clamp_min(1e-6)


def _parabola(a: float, b: float, c: float) -> float:
    den = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0


@torch.no_grad()
def _register(backbone: Backbone, ref: DistrictMap, qmap: torch.Tensor, col: float, row: float, scale: float,
              margin_px: float) -> tuple[float, float, float]:
    cell = STRIDE / scale
    m = int(np.ceil(margin_px / cell))
    h, w = qmap.shape[1:]
    r0, c0 = row - m * cell, col - m * cell
    size = (h + 2 * m) * STRIDE, (w + 2 * m) * STRIDE
    rgb, valid = ref.read(Window(c0, r0, size[1] / scale, size[0] / scale), size)
    rmap = _normalised(backbone.features(torch.from_numpy(rgb)[None], TAP)[0])
    s = (F.conv2d(rmap[None], qmap[None])[0, 0] / (h * w)).numpy()
    i, j = np.unravel_index(int(s.argmax()), s.shape)
    di = _parabola(s[i - 1, j], s[i, j], s[i + 1, j]) if 0 < i < s.shape[0] - 1 else 0.0
    dj = _parabola(s[i, j - 1], s[i, j], s[i, j + 1]) if 0 < j < s.shape[1] - 1 else 0.0
    return c0 + (j + dj) * cell, r0 + (i + di) * cell, float(s[i, j])


def _query_map(backbone: Backbone, x: np.ndarray) -> torch.Tensor:
    t = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]
    return _normalised(backbone.features(t, TAP)[0])


def legacy_locate(store: FeatureStore, backbone: Backbone, ref: DistrictMap, image: np.ndarray,
                  gsd_m: float, top_k: int = 5) -> tuple[float, float]:
    """(lon, lat) of a north-up query by the previous method."""
    g = store.grid
    x = to_network(image, gsd_m, store, 0.0)
    f = backbone.features(torch.from_numpy(x.transpose(2, 0, 1).copy())[None], store.meta.tap).numpy()
    idx, _ = store.search(store.encode(f), top_k)
    margin = max(1.5 * store.meta.stride_px, 0.1 * g.window_px)
    coarse = _query_map(backbone, x)
    found = []
    for i in idx[0]:
        (col, row), = store.upper_left_px(int(i))
        found.append(_register(backbone, ref, coarse, col, row, g.scale, margin))
    col, row, _ = max(found, key=lambda t: t[2])
    size = FINE * g.input_px
    inner = int(FINE_CENTRE * size) // STRIDE * STRIDE
    off = (size - inner) // 2
    fine = _query_map(backbone, to_network(image, gsd_m, store, 0.0, size=size)[off:off + inner, off:off + inner])
    d = off / (FINE * g.scale)
    col, row, _ = _register(backbone, ref, fine, col + d, row + d, FINE * g.scale, 2 * STRIDE / g.scale)
    lon, lat = store.georef.lonlat(col - d + g.window_px / 2, row - d + g.window_px / 2)
    return float(lon), float(lat)
