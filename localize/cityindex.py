"""One FAISS index over every district's windows: a drone that does not know its district
searches the whole city at once.

A district's own store codes its windows with a codec learnt on that district alone, so
codes of two stores are not comparable. The city index learns one compact codec on a
sample of windows drawn from every district in proportion to its size, codes every
window of every district with it, and indexes them with FAISS (an inverted file, IVF,
or IVF-PQ for large cities), trained on a sample. Its recall against exact search is
measured when it is built and kept in the file.

HDF5 layout (``city-index-LAYER.h5``)::

    /descriptors (N, D) float16   every window's code (exact search, and recall checks)
    /district    (N,)  int16      index into attrs["districts"]
    /cells       (N, 2) int32     upper-left feature cell of the window in its district map
    /lon, /lat   (N,)  float64    window centre, degrees (WGS84)
    /codec/...                    the city's compact codec
    /faiss       (B,)  uint8      the serialised FAISS index
    attrs: format, version, districts, maps, backbone (JSON), tap, input_px, cell,
           window_px (per district), stride_cells (per district), window_m, kind, nlist,
           nprobe, train_windows, recall_at_1, recall_at_10 (IVF vs exact, sampled windows), seconds
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geotiles.errors import InvalidParameter
from geotiles.files import atomic_output, check_output_path
from geotiles.hdf5 import checked_dataset, hdf5_writer
from geotiles.maps import DistrictMap

from .backbones import Backbone
from .descriptors import CompactCodec
from .errors import StoreError
from .features import Grid, dense_feature_maps, image_features, window_cells
from .featurestore import (
    CODEC_SAMPLE,
    DenseWindowFeatures,
    StoreOptions,
    check_file_backbone,
    read_hdf5,
)
from .registry import DEFAULT_TAP
from .views import to_network

FORMAT = "dus-city-index"
VERSION = 1
CITY_KINDS = ("auto", "ivf", "ivfpq")
#: ``auto``: IVF (1 KB of float32 per window in memory) up to this many windows, IVF-PQ (64 B) above.
PQ_ABOVE = 1_000_000
#: Windows whose codes train the FAISS quantiser (at most), and windows the recall is measured on.
FAISS_TRAIN = 100_000
RECALL_SAMPLE = 500


@dataclass(frozen=True)
class CityMap:
    """One district's reference map and its window and stride (map px: each district's are sized
    on the ground, so windows of every district cover the same metres)."""

    district: str
    path: Path
    window: int = 500
    stride: int = 50


@dataclass
class CityIndexSummary:
    path: Path
    windows: int
    districts: int
    kind: str
    nlist: int
    recall_at_1: float
    recall_at_10: float
    seconds: float

    def line(self) -> str:
        return (f"{self.path}: {self.windows} windows of {self.districts} districts, FAISS {self.kind} "
                f"({self.nlist} lists), recall vs exact {self.recall_at_1:.1%} at 1, {self.recall_at_10:.1%} "
                f"at 10; {self.seconds:.1f} s")


def faiss_city_index(x: np.ndarray, kind: str, train: np.ndarray, nlist: int):
    """An inner-product IVF (or IVF-PQ) index of ``x`` with ``nlist`` lists trained on ``train``."""
    import faiss

    d = x.shape[1]
    quant = faiss.IndexFlatIP(d)
    if kind == "ivf":
        index = faiss.IndexIVFFlat(quant, d, nlist, faiss.METRIC_INNER_PRODUCT)
    else:
        m = max(m for m in (64, 32, 16, 8, 4, 2, 1) if d % m == 0)
        # 2**bits centroids per sub-quantiser, each wanting 39 training points: fewer bits for small cities
        bits = int(max(1, min(8, math.floor(math.log2(max(2, len(train) / 39))))))
        index = faiss.IndexIVFPQ(quant, d, nlist, m, bits, faiss.METRIC_INNER_PRODUCT)
    index.train(np.ascontiguousarray(train, np.float32))
    index.add(np.ascontiguousarray(x, np.float32))
    return index


def recall_vs_exact(index, x: np.ndarray, queries: np.ndarray, k: int = 10) -> tuple[float, float]:
    """Share of the exact top-1 found as FAISS's top-1, and of the exact top-``k`` found in its top-``k``."""
    k = min(k, len(x))
    s = queries @ x.T
    exact = np.argsort(-s, axis=1)[:, :k]
    _, got = index.search(np.ascontiguousarray(queries, np.float32), k)
    at1 = float(np.mean(got[:, 0] == exact[:, 0]))
    atk = float(np.mean([len(set(a) & set(b)) / k for a, b in zip(exact, got)]))
    return at1, atk


def build_city_index(maps: Sequence[CityMap], output: str | Path, backbone: Backbone, *, tap: str = DEFAULT_TAP,
                     kind: str = "auto", nlist: int | None = None, nprobe: int = 16, max_masked: float = 0.05,
                     features: dict[str, np.ndarray] | None = None, overwrite: bool = False,
                     seed: int = 0) -> CityIndexSummary:
    """Code every window of every district map with one codec and index them with FAISS.

    ``features`` ({district: (C, rows, cols) feature map at ``tap``}) are the dense passes
    already made (on a cluster's workers); otherwise each map's is computed here. ``kind``:
    ``ivf``, ``ivfpq``, or ``auto`` (IVF-PQ above :data:`PQ_ABOVE` windows). ``nlist``
    defaults to about 4 sqrt(N), at most N / 39 (FAISS's 39 training points per list).
    """
    t0 = time.perf_counter()
    if kind not in CITY_KINDS:
        raise InvalidParameter(f"unknown city index {kind!r}: use {' or '.join(CITY_KINDS)}")
    if len({m.district for m in maps}) != len(maps) or len(maps) < 1:
        raise InvalidParameter("give each district's map once")
    out = check_output_path(output, overwrite)
    o = StoreOptions(tap=tap)
    sources, cells, window_m, grids, centres = [], [], [], [], []
    for cm in maps:
        g = Grid(cm.window, o.input_px, o.grid_for(backbone).cell)
        with DistrictMap(cm.path) as m:
            sc = max(1, round(cm.stride / g.cell_map_px))
            c = window_cells(m, g, sc, max_masked)
            if not len(c):
                raise StoreError(f"{cm.path} holds no {cm.window} px window with at most {max_masked:.0%} masked")
            fmap = (features or {}).get(cm.district)
            if fmap is None:
                fmap = dense_feature_maps(backbone, m, g, (tap,))[tap]
            sources.append(DenseWindowFeatures(backbone, m, g, tap, c, o.grid, maps={tap: fmap}))
            cells.append(c)
            grids.append((g, sc))
            window_m.append(cm.window * m.gsd_m)
            ul = c.astype(np.float64) * g.cell_map_px
            centres.append(m.lonlat(ul[:, 1] + cm.window / 2, ul[:, 0] + cm.window / 2))
    counts = np.array([len(c) for c in cells])
    n = int(counts.sum())
    rng = np.random.default_rng(seed)
    # the codec's sample: every district in proportion to its windows, at least a few of each
    share = np.maximum(np.minimum(counts, 8), np.round(counts / n * min(n, 2 * CODEC_SAMPLE)).astype(int))
    pooled = []
    for src, c, k in zip(sources, counts, share):
        pick = np.sort(rng.choice(c, min(c, k), replace=False))
        pooled.append(np.concatenate([src.pooled(pick[i:i + src.batch]) for i in range(0, len(pick), src.batch)]))
    codec = CompactCodec.fit(np.concatenate(pooled), cell_dims=o.cell_dims, dims=o.dims)
    codes = np.concatenate([
        np.concatenate([codec.encode_pooled(src.pooled(np.arange(i, min(i + src.batch, len(c)))))
                        for i in range(0, len(c), src.batch)]) for src, c in zip(sources, cells)])
    x = codes.astype(np.float32)
    kind = ("ivfpq" if n > PQ_ABOVE else "ivf") if kind == "auto" else kind
    nlist = nlist or max(1, min(int(round(4 * math.sqrt(n))), n // 39))
    if not 1 <= nlist <= n:
        raise InvalidParameter(f"nlist must lie in [1, {n}] (the windows), got {nlist}")
    train = x[np.sort(rng.choice(n, min(n, FAISS_TRAIN), replace=False))]
    index = faiss_city_index(x, kind, train, nlist)
    index.nprobe = min(nprobe, nlist)
    probe = x[np.sort(rng.choice(n, min(n, RECALL_SAMPLE), replace=False))]
    at1, at10 = recall_vs_exact(index, x, probe)
    lon, lat = (np.concatenate(v) for v in zip(*centres))
    import faiss

    with atomic_output(out) as tmp, hdf5_writer(tmp) as h5:
        checked_dataset(h5, "descriptors", codes)
        checked_dataset(h5, "district", np.repeat(np.arange(len(maps), dtype=np.int16), counts))
        checked_dataset(h5, "cells", np.concatenate(cells).astype(np.int32))
        checked_dataset(h5, "lon", lon)
        checked_dataset(h5, "lat", lat)
        grp = h5.create_group("codec")
        for k, v in codec.to_arrays().items():
            checked_dataset(grp, k, v)
        checked_dataset(h5, "faiss", faiss.serialize_index(index))
        h5.attrs.update({
            "format": FORMAT, "version": VERSION, "districts": [m.district for m in maps],
            "maps": [str(Path(m.path).resolve()) for m in maps],
            "backbone": json.dumps(backbone.describe(), sort_keys=True), "tap": tap, "input_px": o.input_px,
            "cell": grids[0][0].cell, "window_px": [m.window for m in maps],
            "stride_cells": [sc for _, sc in grids], "window_m": float(np.mean(window_m)), "kind": kind,
            "nlist": nlist, "nprobe": index.nprobe, "train_windows": len(train), "recall_at_1": at1,
            "recall_at_10": at10, "seconds": time.perf_counter() - t0})
    return CityIndexSummary(out, n, len(maps), kind, nlist, at1, at10, time.perf_counter() - t0)


@dataclass
class CityMatch:
    """One window the city index returns: its district, centre (lon/lat) and cosine."""

    district: str
    lon: float
    lat: float
    score: float
    window: int


class CityIndex:
    """A city index opened for search (a context manager); FAISS by default, exact on request."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        with read_hdf5(self.path, FORMAT, "city index", "dus build -c CATALOG --stage city-index") as (h5, meta):
            self.meta = meta
            self.descriptors = h5["descriptors"][:].astype(np.float32)
            self.district_of = h5["district"][:]
            self.lon, self.lat = h5["lon"][:], h5["lat"][:]
            self.codec = CompactCodec.from_arrays({k: v[()] for k, v in h5["codec"].items()})
            raw = h5["faiss"][:]
        import faiss

        self.districts = [str(d) for d in self.meta["districts"]]
        self.backbone = json.loads(self.meta["backbone"])
        self._faiss = faiss.deserialize_index(raw)
        self._faiss.nprobe = int(self.meta["nprobe"])
        # what :func:`localize.views.to_network` asks of a store: the window's network grid and ground size
        window_px = int(np.asarray(self.meta["window_px"]).ravel()[0])
        self.grid = Grid(window_px, int(self.meta["input_px"]), int(self.meta["cell"]))
        #: ground metres per pixel of the windows (their mean ground size over their px)
        self.gsd_m = float(self.meta["window_m"]) / window_px

    def __enter__(self) -> CityIndex:
        return self

    def __exit__(self, *exc) -> None:
        self.descriptors = np.zeros((0, 0), np.float32)
        self._faiss = None

    def __len__(self) -> int:
        return len(self.descriptors)

    def check_backbone(self, backbone: Backbone) -> None:
        check_file_backbone(self.path, self.backbone, backbone)

    def search(self, q: np.ndarray, k: int = 10, exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` best windows of each query code (R, D): (R, k) indices and cosines, best first."""
        q = np.ascontiguousarray(np.atleast_2d(q), np.float32)
        k = min(k, len(self))
        if not exact:
            s, i = self._faiss.search(q, k)
            return i, s
        s = q @ self.descriptors.T
        i = np.argsort(-s, axis=1)[:, :k]
        return i, np.take_along_axis(s, i, 1)

    def encode(self, image: np.ndarray, gsd_m: float, backbone: Backbone, heading_deg: float | None = 0.0) -> np.ndarray:
        """The city code (1, D) float32 of a query image (H, W, 3) uint8 of ``gsd_m`` ground metres
        per pixel, its top pointing to ``heading_deg`` (clockwise from north): one forward pass."""
        self.check_backbone(backbone)
        view = to_network(image, gsd_m, self, heading_deg)
        return self.codec.encode(image_features(backbone, view[None], str(self.meta["tap"]))).astype(np.float32)

    def matches(self, code: np.ndarray, k: int = 10, exact: bool = False) -> list[CityMatch]:
        """The ``k`` best windows of the whole city for one code of :meth:`encode`."""
        idx, score = self.search(code, k, exact)
        return [CityMatch(self.districts[int(self.district_of[i])], float(self.lon[i]), float(self.lat[i]),
                          float(s), int(i)) for i, s in zip(idx[0], score[0]) if i >= 0]

    def locate(self, image: np.ndarray, gsd_m: float, backbone: Backbone, heading_deg: float | None = 0.0, *,
               k: int = 10, exact: bool = False) -> list[CityMatch]:
        """The ``k`` best windows of the whole city for a query image (see :meth:`encode`)."""
        return self.matches(self.encode(image, gsd_m, backbone, heading_deg), k, exact)

    def recall_vs_exact(self, codes: np.ndarray, k: int = 10) -> tuple[float, float]:
        """:func:`recall_vs_exact` of this index for query ``codes`` (R, D)."""
        return recall_vs_exact(self._faiss, self.descriptors, codes, k)
