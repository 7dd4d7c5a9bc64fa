"""Feature stores: descriptors of every window of a district map, with their true coordinates.

HDF5 layout (one store per district map)::

    /descriptors   (N, D) float16 (compact) or float32 (flat)
    /cells         (N, 2) int32   upper-left feature cell (row, col) of each window
    /x, /y         (N,)  float64  window centre, map CRS
    /lon, /lat     (N,)  float64  window centre, degrees (WGS84)
    /codec/...     the compact descriptor's learnt projections
    /faiss         (B,)  uint8    a serialised FAISS index (optional)
    attrs: format, version, district, backbone (JSON: name, weights, preprocessing), tap,
           window_px, input_px, cell, stride_cells, stride_px, mode, descriptor, crs (WKT),
           transform (GDAL order), width, height, ground_m_per_px, map, seconds

Window ``k`` covers map pixels from ``cells[k] * cell_map_px`` for ``window_px``;
``stride_px`` is the requested stride rounded to whole feature cells.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from affine import Affine
from pyproj import Transformer

from .backbones import Backbone, check_compatible
from .descriptors import DESCRIPTORS, CompactCodec, box_pool, flat, pool_grid
from .errors import PreprocessingMismatch, StoreError
from .features import TAP_STRIDE, Grid, cell_validity, dense_features, patch_features, window_positions

FORMAT = "dus-feature-store"
VERSION = 1
MODES = ("dense", "patch")
FAISS_KINDS = ("flat", "ivf", "ivfpq")


@dataclass
class StoreSummary:
    """What :func:`build_store` wrote."""

    path: Path
    patches: int
    dims: int
    bytes_per_patch: int
    seconds: float
    stride_px: float

    def line(self) -> str:
        return (f"{self.path}: {self.patches} windows, {self.dims} values ({self.bytes_per_patch} B) each, "
                f"stride {self.stride_px:.1f} px, {self.seconds:.1f} s")


def _grid(backbone: Backbone, tap: str, window: int, input_px: int) -> Grid:
    if tap not in backbone.taps or tap not in TAP_STRIDE:
        usable = sorted(t for t in backbone.taps if t in TAP_STRIDE)
        raise StoreError(f"unknown layer {tap!r} for {backbone.name}: use one of {', '.join(usable)}")
    g = Grid(window, input_px, TAP_STRIDE[tap])
    if input_px % g.cell:
        raise StoreError(f"input size {input_px} is not a multiple of the layer's stride {g.cell}")
    return g


def build_store(map_path: str | Path, output: str | Path, backbone: Backbone, *, tap: str = "block4_pool",
                window: int = 500, stride: int = 50, mode: str = "dense", descriptor: str = "compact",
                input_px: int = 224, dims: int = 256, cell_dims: int = 32, grid: int = 7, max_masked: float = 0.05,
                faiss_index: str | None = None, district: str | None = None, overwrite: bool = False,
                progress: Callable[[str, int, int], None] | None = None) -> StoreSummary:
    """Describe every ``window`` px window of a district map at ``stride`` px and write a store."""
    from geotiles.errors import InvalidParameter
    from geotiles.files import check_output_path, temp_path
    from geotiles.patches import ground_m_per_px, open_map

    t0 = time.perf_counter()
    if mode not in MODES:
        raise InvalidParameter(f"unknown mode {mode!r}: use {' or '.join(MODES)}")
    if descriptor not in DESCRIPTORS:
        raise InvalidParameter(f"unknown descriptor {descriptor!r}: use {' or '.join(DESCRIPTORS)}")
    if faiss_index is not None and faiss_index not in FAISS_KINDS:
        raise InvalidParameter(f"unknown FAISS index {faiss_index!r}: use {', '.join(FAISS_KINDS)}")
    if window < 32 or stride < 1:
        raise InvalidParameter(f"window must be >= 32 px and stride >= 1 px, got {window} and {stride}")
    out = check_output_path(output, overwrite)
    g = _grid(backbone, tap, window, input_px)
    stride_cells = max(1, round(stride / g.cell_map_px))
    with open_map(map_path) as ds:
        valid = cell_validity(ds, g)
        cells = window_positions(valid, g, stride_cells, max_masked)
        if not len(cells):
            raise StoreError(f"{map_path} holds no {window} px window with at most {max_masked:.0%} masked")
        say = (lambda label: (lambda d, t: progress(label, d, t))) if progress else (lambda label: None)
        n = g.window_cells
        if mode == "dense":
            fmap = dense_features(backbone, ds, g, tap, progress=say("dense pass (blocks)"))

            def window_maps(idx: np.ndarray) -> np.ndarray:
                return np.stack([fmap[:, r:r + n, c:c + n] for r, c in cells[idx]])

            if descriptor == "compact":
                if n % grid:
                    raise StoreError(f"a window of {n} cells does not pool to a {grid} x {grid} grid")
                k = n // grid
                boxed = box_pool(fmap, k)
                steps = k * np.arange(grid)

                def window_pooled(idx: np.ndarray) -> np.ndarray:
                    r = cells[idx, 0][:, None, None] + steps[None, :, None]
                    c = cells[idx, 1][:, None, None] + steps[None, None, :]
                    return boxed[:, r, c].transpose(1, 0, 2, 3)  # (N, C, grid, grid)
        else:
            def window_maps(idx: np.ndarray) -> np.ndarray:
                return patch_features(backbone, ds, g, tap, cells[idx])

        if mode != "dense" or descriptor != "compact":
            def window_pooled(idx: np.ndarray) -> np.ndarray:
                return pool_grid(window_maps(idx), grid)

        codec, fitted = None, {}
        batch = 256 if mode == "dense" else 32
        rng = np.random.default_rng(0)
        if descriptor == "compact":
            sample = np.sort(rng.choice(len(cells), min(len(cells), 2000), replace=False))
            # pooled batch by batch: 2,000 whole block4 windows would be 800 MB
            pooled = np.concatenate([window_pooled(sample[i:i + batch]) for i in range(0, len(sample), batch)])
            codec = CompactCodec.fit(pooled, cell_dims=cell_dims, dims=dims)
            # the sample's codes now, so a per-patch build never runs the network twice on a window
            fitted = dict(zip(sample.tolist(), codec.encode_pooled(pooled)))
            del pooled
        ul = cells.astype(np.float64) * g.cell_map_px
        cx, cy = ds.transform @ (ul[:, 1] + window / 2, ul[:, 0] + window / 2)
        lon, lat = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True).transform(cx, cy)
        meta = {"format": FORMAT, "version": VERSION, "district": district or Path(map_path).stem,
                "backbone": json.dumps(backbone.describe(), sort_keys=True), "tap": tap, "window_px": window,
                "input_px": input_px, "cell": g.cell, "stride_cells": stride_cells,
                "stride_px": stride_cells * g.cell_map_px, "mode": mode, "descriptor": descriptor,
                "crs": ds.crs.to_wkt(), "transform": list(ds.transform.to_gdal()), "width": ds.width,
                "height": ds.height, "ground_m_per_px": ground_m_per_px(ds), "map": str(Path(map_path).resolve())}
        tmp = temp_path(out, ".h5")
        try:
            with h5py.File(tmp, "w") as h5:
                dims_out = codec.dims if codec else int(np.prod(window_maps(np.arange(1)).shape[1:]))
                dt = np.float16 if codec else np.float32
                dset = h5.create_dataset("descriptors", (len(cells), dims_out), dt,
                                         chunks=(min(len(cells), max(1, 2 ** 20 // dims_out)), dims_out))
                for i in range(0, len(cells), batch):
                    idx = np.arange(i, min(i + batch, len(cells)))
                    if codec is None:
                        dset[idx[0]:idx[-1] + 1] = flat(window_maps(idx))
                    else:
                        todo = np.array([j for j in idx if j not in fitted], np.int64)
                        codes = dict(zip(todo.tolist(), codec.encode_pooled(window_pooled(todo)))) if len(todo) else {}
                        dset[idx[0]:idx[-1] + 1] = np.stack([fitted[j] if j in fitted else codes[j] for j in idx.tolist()])
                    if progress:
                        progress("descriptors", idx[-1] + 1, len(cells))
                h5["cells"] = cells.astype(np.int32)
                h5["x"], h5["y"], h5["lon"], h5["lat"] = cx, cy, np.asarray(lon), np.asarray(lat)
                if codec:
                    grp = h5.create_group("codec")
                    for k, v in codec.to_arrays().items():
                        grp[k] = v
                if faiss_index:
                    h5["faiss"] = _faiss_bytes(dset[:].astype(np.float32), faiss_index, codec is not None)
                    meta["faiss"] = faiss_index
                meta["seconds"] = time.perf_counter() - t0
                h5.attrs.update(meta)
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)
    return StoreSummary(out, len(cells), dims_out, dims_out * np.dtype(dt).itemsize, time.perf_counter() - t0,
                        stride_cells * g.cell_map_px)


def _faiss_bytes(x: np.ndarray, kind: str, inner_product: bool) -> np.ndarray:
    import faiss

    d = x.shape[1]
    metric = faiss.METRIC_INNER_PRODUCT if inner_product else faiss.METRIC_L2
    if kind == "flat" or len(x) < 1000:
        index = faiss.IndexFlatIP(d) if inner_product else faiss.IndexFlatL2(d)
    else:
        nlist = int(min(4 * np.sqrt(len(x)), len(x) // 39))
        quant = faiss.IndexFlatIP(d) if inner_product else faiss.IndexFlatL2(d)
        if kind == "ivf":
            index = faiss.IndexIVFFlat(quant, d, nlist, metric)
        else:
            m = max(m for m in (64, 32, 16, 8, 4, 2, 1) if d % m == 0 and m <= d)
            index = faiss.IndexIVFPQ(quant, d, nlist, m, 8, metric)
        index.train(x)
    index.add(x)
    return faiss.serialize_index(index)


class FeatureStore:
    """A feature store opened for search (a context manager).

    Descriptors are loaded into memory once (float32 for search); everything else is read
    from the file's attributes.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise StoreError(f"no feature store at {self.path} (build one: dus index MAP.tif -o {self.path.name})")
        try:
            with h5py.File(self.path, "r") as h5:
                if h5.attrs.get("format") != FORMAT:
                    raise StoreError(f"{self.path} is not a feature store (no '{FORMAT}' format attribute)")
                self.meta = {k: (v.item() if hasattr(v, "item") and np.ndim(v) == 0 else v) for k, v in h5.attrs.items()}
                self.descriptors = h5["descriptors"][:].astype(np.float32)
                self.cells = h5["cells"][:]
                self.x, self.y = h5["x"][:], h5["y"][:]
                self.lon, self.lat = h5["lon"][:], h5["lat"][:]
                self.codec = CompactCodec.from_arrays({k: v[()] for k, v in h5["codec"].items()}) if "codec" in h5 else None
                raw = h5["faiss"][:] if "faiss" in h5 else None
        except StoreError:
            raise
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise StoreError(f"{self.path} is corrupt or truncated: {str(exc).splitlines()[0]}") from exc
        if len({len(self.descriptors), len(self.cells), len(self.x)}) != 1:
            raise StoreError(f"{self.path} is inconsistent: datasets of different lengths")
        self.backbone = json.loads(self.meta["backbone"])
        self.transform = Affine.from_gdal(*self.meta["transform"])
        self._faiss = None
        self._sq: np.ndarray | None = None  # squared norms, for flat L2 search
        if raw is not None:
            import faiss

            self._faiss = faiss.deserialize_index(raw)
            if hasattr(self._faiss, "nprobe"):
                self._faiss.nprobe = 16

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.descriptors = np.zeros((0, 0), np.float32)
        self._faiss = None

    def __len__(self) -> int:
        return len(self.descriptors)

    @property
    def district(self) -> str:
        return str(self.meta["district"])

    @property
    def grid(self) -> Grid:
        return Grid(int(self.meta["window_px"]), int(self.meta["input_px"]), int(self.meta["cell"]))

    @property
    def bytes_per_patch(self) -> int:
        return int(self.descriptors.shape[1]) * (2 if self.codec else 4)

    def check_backbone(self, backbone: Backbone) -> None:
        """Refuse a query made with another backbone or preprocessing than the store's."""
        try:
            check_compatible(self.backbone, backbone)
        except PreprocessingMismatch as exc:
            raise PreprocessingMismatch(f"{self.path.name}: {exc}") from None

    def upper_left_px(self, k: np.ndarray | int) -> np.ndarray:
        """Upper-left map pixel (col, row) of window ``k``."""
        c = np.atleast_2d(self.cells[k]).astype(np.float64) * self.grid.cell_map_px
        return np.stack([c[:, 1], c[:, 0]], 1)

    def encode(self, maps: np.ndarray) -> np.ndarray:
        """Query descriptors (R, D) float32 from window feature maps (R, C, n, n)."""
        d = self.codec.encode(maps.astype(np.float32)) if self.codec else flat(maps)
        if d.shape[1] != self.descriptors.shape[1]:
            raise StoreError(f"query descriptors have {d.shape[1]} values, the store's {self.descriptors.shape[1]}")
        return d.astype(np.float32)

    def search(self, q: np.ndarray, k: int = 5, use_faiss: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` best windows of each query descriptor: (R, k) indices and scores (higher is better:
        cosine for compact stores, minus the L2 distance for flat ones)."""
        q = np.atleast_2d(np.asarray(q, np.float32))
        k = min(k, len(self))
        if (use_faiss is None and self._faiss is not None) or use_faiss:
            if self._faiss is None:
                raise StoreError(f"{self.path.name} has no FAISS index: rebuild with --faiss ivf")
            s, i = self._faiss.search(q, k)
            return i, (s if self.codec else -np.sqrt(np.maximum(s, 0)))
        if self.codec:
            s = q @ self.descriptors.T
            i = np.argpartition(-s, k - 1, axis=1)[:, :k]
        else:
            # ranking by |d|^2 - 2 d.q loses precision on 100,352-value maps; it only shortlists,
            # the shortlist is then measured exactly
            if self._sq is None:
                self._sq = np.einsum("ij,ij->i", self.descriptors, self.descriptors)
            m = min(len(self), 4 * k)
            short = np.argpartition(self._sq[None] - 2 * q @ self.descriptors.T, m - 1, axis=1)[:, :m]
            s = np.full((len(q), len(self)), -np.inf, np.float32)
            for r in range(len(q)):
                s[r, short[r]] = -np.linalg.norm(self.descriptors[short[r]] - q[r], axis=1)
            i = np.argpartition(-s, k - 1, axis=1)[:, :k]
        order = np.argsort(-np.take_along_axis(s, i, 1), axis=1)
        i = np.take_along_axis(i, order, 1)
        return i, np.take_along_axis(s, i, 1)
