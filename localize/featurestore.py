"""Feature stores: descriptors of every window of a district map, with their true coordinates.

HDF5 layout (one store per district map)::

    /descriptors   (N, D) float16 (compact) or float32 (flat)
    /cells         (N, 2) int32   upper-left feature cell (row, col) of each window
    /x, /y         (N,)  float64  window centre, map CRS
    /lon, /lat     (N,)  float64  window centre, degrees (WGS84)
    /codec/...     the compact descriptor's learnt projections
    /refine/cells  (D, R, C) float16  the map's encoded refinement cells (the backbone's ``refine`` role)
    /refine/valid  (R, C) uint8   each cell's share of valid map pixels (255: all)
    /refine/mean, /refine/proj        their whitened PCA (see :mod:`localize.refine`)
    /structure/re, /structure/im  (R, C) float16  the map's orientation field (see :mod:`localize.structure`)
    /structure/valid  (R, C) uint8  each field cell's share of valid map pixels (255: all)
    /faiss         (B,)  uint8    a serialised FAISS index (optional)
    attrs: the fields of :class:`localize.storemeta.StoreMeta` (format, version, district,
           backbone as JSON, tap, window_px, ..., gsd_m, map, refine_tap, refine_cell_px, ...)

Window ``k`` covers map pixels from ``cells[k] * cell_map_px`` for ``window_px``;
``stride_px`` is the requested stride rounded to whole feature cells.

:func:`build_store` takes window features from one of two sources behind one interface
(:class:`WindowFeatures`): :class:`DenseWindowFeatures` (one pass over the whole map) or
:class:`PatchWindowFeatures` (one pass per window, the paper's way).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import h5py
import numpy as np
from affine import Affine

from geotiles.errors import InvalidParameter, first_line
from geotiles.files import atomic_output, check_output_path
from geotiles.hdf5 import checked_dataset, hdf5_writer
from geotiles.maps import DistrictMap, Georef
from geotiles.samplers import MIN_WINDOW_PX
from geotiles.text import check_label

from .backbones import Backbone, check_compatible
from .descriptors import CompactCodec, box_pool, flat, pool_grid
from .errors import PreprocessingMismatch, StoreError, UnknownBackbone
from .features import (
    Block,
    Grid,
    block_feature_maps,
    dense_blocks,
    dense_feature_maps,
    patch_features,
    place,
    window_cells,
)
from .refine import ReferenceMap, RefineCodec
from .registry import (
    DEFAULT_TAP,
    DESCRIPTORS,
    FAISS_KINDS,
    REFINE_ROLE,
    STORE_MODES,
    TAP_STRIDE,
)
from .storemeta import FORMAT, StoreMeta
from .structure import StructureMap, describe_map

#: Cells sampled to learn the refinement codec.
REFINE_SAMPLE = 50_000
#: Windows whose codes train the compact descriptor's projections.
CODEC_SAMPLE = 2000

Progress = Callable[[str, int, int], None]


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


@dataclass(frozen=True)
class StoreOptions:
    """How a store describes a map (see :func:`build_store`): windows of ``window_px`` map px every
    ``stride_px`` (rounded to whole feature cells), each resized to ``input_px`` for the network,
    described at ``tap``; ``dims``, ``cell_dims`` and ``grid``: the compact descriptor's sizes
    (:mod:`localize.descriptors`); windows with more than ``max_masked`` invalid are left out."""

    tap: str = DEFAULT_TAP
    window_px: int = 500
    stride_px: int = 50
    mode: str = "dense"
    descriptor: str = "compact"
    input_px: int = 224
    dims: int = 256
    cell_dims: int = 32
    grid: int = 7
    max_masked: float = 0.05
    faiss_index: str | None = None

    def check(self) -> None:
        if self.mode not in STORE_MODES:
            raise InvalidParameter(f"unknown mode {self.mode!r}: use {' or '.join(STORE_MODES)}")
        if self.descriptor not in DESCRIPTORS:
            raise InvalidParameter(f"unknown descriptor {self.descriptor!r}: use {' or '.join(DESCRIPTORS)}")
        if self.faiss_index is not None and self.faiss_index not in FAISS_KINDS:
            raise InvalidParameter(f"unknown FAISS index {self.faiss_index!r}: use {', '.join(FAISS_KINDS)}")
        if self.window_px < MIN_WINDOW_PX or self.stride_px < 1:
            raise InvalidParameter(f"window must be >= {MIN_WINDOW_PX} px and stride >= 1 px, "
                                   f"got {self.window_px} and {self.stride_px}")

    @property
    def window_grid(self) -> Grid:
        """How windows relate to feature cells of ``tap`` (any backbone with it)."""
        if self.tap not in TAP_STRIDE:
            raise UnknownBackbone(f"unknown layer {self.tap!r}: use one of {', '.join(TAP_STRIDE)}")
        g = Grid(self.window_px, self.input_px, TAP_STRIDE[self.tap])
        if self.input_px % g.cell:
            raise StoreError(f"input size {self.input_px} is not a multiple of the layer's stride {g.cell}")
        return g

    def grid_for(self, backbone: Backbone) -> Grid:
        """:attr:`window_grid`, once ``backbone`` is known to have ``tap``."""
        if self.tap not in backbone.taps:
            usable = sorted(t for t in backbone.taps if TAP_STRIDE[t] >= 4)
            raise UnknownBackbone(f"unknown layer {self.tap!r} for {backbone.name}: use one of {', '.join(usable)}")
        return self.window_grid


class WindowFeatures(Protocol):
    """Where a store's window features come from (and the map's block3 cells for refinement)."""

    batch: int  # windows per step
    refine_fmap: np.ndarray | None

    def maps(self, idx: np.ndarray) -> np.ndarray:
        """Whole feature maps (N, C, n, n) of windows ``idx``."""

    def pooled(self, idx: np.ndarray) -> np.ndarray:
        """Feature maps of windows ``idx`` average-pooled to the descriptor grid (N, C, g, g)."""


class DenseWindowFeatures:
    """Windows cut from one feature map of the whole district map (``dense`` mode)."""

    batch = 256

    def __init__(self, backbone: Backbone, m: DistrictMap, grid: Grid, tap: str, cells: np.ndarray, pool: int,
                 progress: Progress | None = None, maps: dict[str, np.ndarray] | None = None) -> None:
        self.cells, self.n, self.pool = cells, grid.window_cells, pool
        if maps is None:
            maps = dense_feature_maps(backbone, m, grid, store_taps(backbone, tap),
                                      progress=(lambda d, t: progress("dense pass (blocks)", d, t)) if progress
                                      else None)
        self.fmap = maps[tap]
        #: the map's refinement cells, from the same pass, or None for backbones without the role
        self.refine_fmap = maps.get(refine_tap(backbone) or "")
        self._boxed: np.ndarray | None = None

    def maps(self, idx: np.ndarray) -> np.ndarray:
        n = self.n
        return np.stack([self.fmap[:, r:r + n, c:c + n] for r, c in self.cells[idx]])

    def pooled(self, idx: np.ndarray) -> np.ndarray:
        if self.n % self.pool:
            raise StoreError(f"a window of {self.n} cells does not pool to a {self.pool} x {self.pool} grid")
        k = self.n // self.pool
        if self._boxed is None:  # one box filter at cell level: no window is ever stacked
            self._boxed = box_pool(self.fmap, k)
        steps = k * np.arange(self.pool)
        r = self.cells[idx, 0][:, None, None] + steps[None, :, None]
        c = self.cells[idx, 1][:, None, None] + steps[None, None, :]
        return self._boxed[:, r, c].transpose(1, 0, 2, 3)  # (N, C, pool, pool)


class PatchWindowFeatures:
    """One forward pass per window (``patch`` mode, the paper's way)."""

    batch = 32

    def __init__(self, backbone: Backbone, m: DistrictMap, grid: Grid, tap: str, cells: np.ndarray,
                 pool: int) -> None:
        self.backbone, self.m, self.grid, self.tap, self.cells, self.pool = backbone, m, grid, tap, cells, pool
        rt = refine_tap(backbone)
        self.refine_fmap = dense_feature_maps(backbone, m, grid, (rt,))[rt] if rt else None

    def maps(self, idx: np.ndarray) -> np.ndarray:
        return patch_features(self.backbone, self.m, self.grid, self.tap, self.cells[idx])

    def pooled(self, idx: np.ndarray) -> np.ndarray:
        return pool_grid(self.maps(idx), self.pool)


def build_store(map_path: str | Path, output: str | Path, backbone: Backbone, options: StoreOptions | None = None,
                *, district: str | None = None, overwrite: bool = False, progress: Progress | None = None,
                features: dict[str, np.ndarray] | None = None) -> StoreSummary:
    """Describe every window of a district map (see :class:`StoreOptions`) and write a store.

    ``district`` names it (default :attr:`geotiles.maps.DistrictMap.district_name`). ``features``
    (dense mode): the map's feature maps already computed, block by block on a cluster's workers
    (:func:`store_blocks`, :func:`write_store_block`, :func:`read_store_blocks`).
    """
    t0 = time.perf_counter()
    o = options or StoreOptions()
    o.check()
    if district is not None:
        check_label(district, "district name")
    out = check_output_path(output, overwrite)
    g = o.grid_for(backbone)
    stride_cells = max(1, round(o.stride_px / g.cell_map_px))
    window = o.window_px
    with DistrictMap(map_path) as m:
        own = m.district_window  # read first: a malformed tag fails before the dense pass, not after
        cells = window_cells(m, g, stride_cells, o.max_masked)
        if not len(cells):
            raise StoreError(f"{map_path} holds no {window} px window with at most {o.max_masked:.0%} masked")
        source: WindowFeatures
        if o.mode == "dense":
            source = DenseWindowFeatures(backbone, m, g, o.tap, cells, o.grid, progress, features)
        else:
            source = PatchWindowFeatures(backbone, m, g, o.tap, cells, o.grid)
        codec, fitted = _fit_codec(source, len(cells), o) if o.descriptor == "compact" else (None, {})
        ul = cells.astype(np.float64) * g.cell_map_px  # upper-left map px (row, col)
        cx, cy = m.window_centre(ul[:, 1], ul[:, 0], window)
        lon, lat = m.lonlat(ul[:, 1] + window / 2, ul[:, 0] + window / 2)
        rt = refine_tap(backbone)
        refine = _encode_refinement(source.refine_fmap, g, m, rt) if source.refine_fmap is not None else None
        structure = describe_map(m, window)
        meta = StoreMeta(district=district or m.district_name, backbone=backbone.describe(), tap=o.tap,
                         window_px=window, input_px=o.input_px, cell=g.cell, stride_cells=stride_cells,
                         stride_px=stride_cells * g.cell_map_px, mode=o.mode, descriptor=o.descriptor,
                         crs=m.crs.to_wkt(), transform=tuple(m.transform.to_gdal()), width=m.width, height=m.height,
                         gsd_m=m.gsd_m, map=str(m.path.resolve()),
                         refine_tap=rt if refine is not None else None,
                         refine_cell_px=refine[2] if refine is not None else None,
                         structure_cell_px=structure.cell_px, faiss=o.faiss_index,
                         district_window=own)
        # values per window: the compact code's, or a whole flattened feature map
        dims = codec.dims if codec else int(np.prod(source.maps(np.arange(1)).shape[1:]))
        content = StoreContent(source, cells, codec, fitted, o, meta, np.stack([cx, cy, lon, lat]), dims, refine,
                               structure)
        with atomic_output(out, needed_bytes=_store_bytes(content)) as tmp:
            dims_out, itemsize = _write_store(tmp, content, t0, progress)
    return StoreSummary(out, len(cells), dims_out, dims_out * itemsize, time.perf_counter() - t0,
                        stride_cells * g.cell_map_px)


def refine_tap(backbone: Backbone) -> str | None:
    """The tap whose map a store keeps for refinement (the backbone's ``refine`` role), or None."""
    return backbone.role(REFINE_ROLE)[0] if backbone.has_role(REFINE_ROLE) else None


def store_taps(backbone: Backbone, tap: str) -> tuple[str, ...]:
    """The taps a dense store pass computes: ``tap``, and the refinement's when the backbone has it."""
    rt = refine_tap(backbone)
    return (tap, rt) if rt and tap != rt else (tap,)


# -- the dense pass in blocks, for a cluster: each block on a worker, one writer builds the store --

def store_blocks(map_path: str | Path, options: StoreOptions | None = None) -> list[Block]:
    """The blocks (row0, row1, col0, col1, in feature cells) of the dense pass a store of
    ``map_path`` makes, in :func:`build_store`'s order."""
    with DistrictMap(map_path) as m:
        return dense_blocks(m, (options or StoreOptions()).window_grid)


def write_store_block(map_path: str | Path, part: str | Path, backbone: Backbone, block: Block,
                      options: StoreOptions | None = None, only_tap: bool = False) -> None:
    """One block's features (every tap the store needs, or the store's tap alone) to ``part``
    (``.npz``, written atomically)."""
    o = options or StoreOptions()
    taps = (o.tap,) if only_tap else store_taps(backbone, o.tap)
    with DistrictMap(map_path) as m:
        feats = block_feature_maps(backbone, m, o.grid_for(backbone), taps, block)
    with atomic_output(part, ".npz") as tmp:
        np.savez(tmp, block=np.array(block), **feats)


def read_store_blocks(map_path: str | Path, parts: list[Path],
                      options: StoreOptions | None = None) -> dict[str, np.ndarray]:
    """The whole feature maps from the block files of :func:`write_store_block` (every block once)."""
    with DistrictMap(map_path) as m:
        g = (options or StoreOptions()).window_grid
        cells, want = g.cells_of(m), set(dense_blocks(m, g))
    maps: dict[str, np.ndarray] = {}
    got = set()
    for part in parts:
        with np.load(part) as z:
            block = tuple(int(v) for v in z["block"])
            place(maps, block, {k: z[k] for k in z.files if k != "block"}, cells)  # type: ignore[arg-type]
            got.add(block)
    if got != want:
        raise StoreError(f"the block files of {map_path} hold {len(got)} of its {len(want)} blocks")
    return maps


@dataclass
class StoreContent:
    """What goes into a store: its windows' features, cells and centres (x, y, lon, lat rows),
    the compact codec and the codes already made while fitting it, and the attributes."""

    source: WindowFeatures
    cells: np.ndarray
    codec: CompactCodec | None
    fitted: dict[int, np.ndarray]
    options: StoreOptions
    meta: StoreMeta
    centres: np.ndarray
    dims: int  # values per window descriptor
    refine: tuple[RefineCodec, np.ndarray, float, np.ndarray] | None = None
    structure: StructureMap | None = None


def _store_bytes(c: StoreContent) -> int:
    """About how many bytes the store of ``c`` takes, chunks rounded up (checked against the free
    space before writing)."""
    def padded(n: int, chunk: int) -> int:
        return -(-n // chunk) * chunk

    n = len(c.cells)
    size = n * (c.dims * (2 if c.codec is not None else 4) + 48) + (1 << 20)
    if c.codec is not None:
        size += sum(v.nbytes for v in c.codec.to_arrays().values())
    if c.refine is not None:
        d, rows, cols = c.refine[1].shape
        size += d * padded(rows, 32) * padded(cols, 32) * 2 + c.refine[3].nbytes
        size += sum(v.nbytes for v in c.refine[0].to_arrays().values())
    if c.structure is not None:
        rows, cols = c.structure.field.shape
        size += padded(rows, 256) * padded(cols, 256) * 4 + rows * cols
    return int(size * 1.05)


def _encode_refinement(fmap: np.ndarray, g: Grid, m: DistrictMap, tap: str,
                       band: int = 64) -> tuple[RefineCodec, np.ndarray, float, np.ndarray]:
    """The refinement codec learnt on a seeded sample of the map's ``tap`` cells, the map encoded
    with it (float16, band by band), map px per cell, and each cell's share of valid pixels (uint8,
    255 for all)."""
    c, rows, cols = fmap.shape
    cell_px = g.cell_map_px * TAP_STRIDE[tap] / g.cell
    valid = np.round(m.valid_share(cell_px, rows, cols) * 255).astype(np.uint8)
    rng = np.random.default_rng(0)
    pick = rng.choice(rows * cols, min(rows * cols, REFINE_SAMPLE), replace=False)
    codec = RefineCodec.fit(fmap.reshape(c, -1)[:, np.sort(pick)].T)
    out = np.zeros((codec.dims, rows, cols), np.float16)
    for r in range(0, rows, band):
        out[:, r:r + band] = codec.encode(fmap[:, r:r + band]).numpy()
    return codec, out, cell_px, valid


def _fit_codec(source: WindowFeatures, n: int, o: StoreOptions) -> tuple[CompactCodec, dict[int, np.ndarray]]:
    """Learn the compact codec on a seeded sample of windows; returns it and the sample's codes
    (so a per-window build never runs the network twice on a window)."""
    rng = np.random.default_rng(0)
    sample = np.sort(rng.choice(n, min(n, CODEC_SAMPLE), replace=False))
    b = source.batch
    # pooled batch by batch: 2,000 whole block4 windows would be 800 MB
    pooled = np.concatenate([source.pooled(sample[i:i + b]) for i in range(0, len(sample), b)])
    codec = CompactCodec.fit(pooled, cell_dims=o.cell_dims, dims=o.dims)
    return codec, dict(zip(sample.tolist(), codec.encode_pooled(pooled)))


def _write_store(path: Path, c: StoreContent, t0: float, progress: Progress | None) -> tuple[int, int]:
    """Write every window's descriptor and record to a new HDF5 store; returns (dims, bytes per value)."""
    source, codec, fitted, meta = c.source, c.codec, c.fitted, c.meta
    n, b = len(c.cells), source.batch
    with hdf5_writer(path) as h5:
        dims = c.dims
        dt = np.float16 if codec else np.float32
        dset = checked_dataset(h5, "descriptors", shape=(n, dims), dtype=dt,
                               chunks=(min(n, max(1, 2 ** 20 // dims)), dims))
        for i in range(0, n, b):
            idx = np.arange(i, min(i + b, n))
            if codec is None:
                dset[i:idx[-1] + 1] = flat(source.maps(idx))
            else:
                todo = np.array([j for j in idx if j not in fitted], np.int64)
                codes = dict(zip(todo.tolist(), codec.encode_pooled(source.pooled(todo)))) if len(todo) else {}
                dset[i:idx[-1] + 1] = np.stack([fitted[j] if j in fitted else codes[j] for j in idx.tolist()])
            if progress:
                progress("descriptors", idx[-1] + 1, n)
        checked_dataset(h5, "cells", c.cells.astype(np.int32))
        for name, values in zip(("x", "y", "lon", "lat"), c.centres):
            checked_dataset(h5, name, values)
        if codec:
            grp = h5.create_group("codec")
            for k, v in codec.to_arrays().items():
                checked_dataset(grp, k, v)
        if c.refine is not None:
            grp = h5.create_group("refine")
            cells = c.refine[1]
            checked_dataset(grp, "cells", cells, chunks=(cells.shape[0], min(32, cells.shape[1]), min(32, cells.shape[2])))
            checked_dataset(grp, "valid", c.refine[3])
            for k, v in c.refine[0].to_arrays().items():
                checked_dataset(grp, k, v)
        if c.structure is not None:
            grp = h5.create_group("structure")
            f = c.structure.field
            chunks = (min(256, f.shape[0]), min(256, f.shape[1]))
            checked_dataset(grp, "re", f.real.astype(np.float16), chunks=chunks)
            checked_dataset(grp, "im", f.imag.astype(np.float16), chunks=chunks)
            checked_dataset(grp, "valid", np.round(c.structure.valid * 255).astype(np.uint8))
        if c.options.faiss_index:
            checked_dataset(h5, "faiss", faiss_index_bytes(dset[:].astype(np.float32), c.options.faiss_index,
                                                             codec is not None))
        h5.attrs.update(replace(meta, seconds=time.perf_counter() - t0).to_attrs())
    return dims, np.dtype(dt).itemsize


def faiss_index_bytes(x: np.ndarray, kind: str, inner_product: bool) -> np.ndarray:
    """A FAISS index (``flat``, ``ivf`` or ``ivfpq``; flat below 1,000 vectors) of ``x``, serialised."""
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


@contextmanager
def read_hdf5(path: Path, fmt: str, kind: str, how: str) -> Iterator[tuple[h5py.File, dict]]:
    """An HDF5 file of format ``fmt`` (a ``kind`` of file that ``how`` builds) opened for reading,
    with its attributes as plain values; a missing, foreign, corrupt or truncated file (also one
    whose datasets the block fails to read) is a :class:`StoreError`."""
    if not path.is_file():
        raise StoreError(f"no {kind} at {path} (build one: {how})")
    try:
        with h5py.File(path, "r") as h5:
            if h5.attrs.get("format") != fmt:
                raise StoreError(f"{path} is not a {kind} (no '{fmt}' format attribute)")
            yield h5, {k: (v.item() if hasattr(v, "item") and np.ndim(v) == 0 else v) for k, v in h5.attrs.items()}
    except StoreError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise StoreError(f"{path} is corrupt or truncated: {first_line(exc)}") from exc


def check_file_backbone(path: Path, described: dict, backbone: Backbone) -> None:
    """Refuse ``backbone`` for a file made with another (``described``: its recorded description)."""
    try:
        check_compatible(described, backbone)
    except PreprocessingMismatch as exc:
        raise PreprocessingMismatch(f"{path.name}: {exc}") from None


class FeatureStore:
    """A feature store opened for search (a context manager).

    Descriptors are loaded into memory once (float32 for search); everything else is read
    from the file's attributes.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        with read_hdf5(self.path, FORMAT, "feature store", f"dus index MAP.tif -o {self.path.name}") as (h5, attrs):
            #: the store's attributes, parsed and checked
            self.meta = meta = StoreMeta.from_attrs(attrs, self.path.name)
            self.descriptors = h5["descriptors"][:].astype(np.float32)
            self.cells = h5["cells"][:]
            self.x, self.y = h5["x"][:], h5["y"][:]
            self.lon, self.lat = h5["lon"][:], h5["lat"][:]
            self.codec = CompactCodec.from_arrays({k: v[()] for k, v in h5["codec"].items()}) if "codec" in h5 else None
            raw = h5["faiss"][:] if "faiss" in h5 else None
            self.refine_codec = (RefineCodec.from_arrays({k: h5["refine"][k][()] for k in ("mean", "proj")})
                                 if "refine" in h5 else None)
            #: the map's encoded block3 cells (refinement), None in stores without them
            self.reference = (ReferenceMap(h5["refine"]["cells"][:], _needed(meta.refine_cell_px, "refine_cell_px"),
                                           h5["refine"]["valid"][:].astype(np.float32) / 255)
                              if "refine" in h5 else None)
            #: the map's orientation field (structure search), None in stores before version 3
            self.structure = (StructureMap((h5["structure"]["re"][:] + 1j * h5["structure"]["im"][:]).astype(np.complex64),
                                           h5["structure"]["valid"][:].astype(np.float32) / 255,
                                           _needed(meta.structure_cell_px, "structure_cell_px"))
                              if "structure" in h5 else None)
        if len({len(self.descriptors), len(self.cells), len(self.x)}) != 1:
            raise StoreError(f"{self.path} is inconsistent: datasets of different lengths")
        self.backbone = meta.backbone
        self.transform = Affine.from_gdal(*meta.transform)
        self.georef = Georef(meta.crs, self.transform)  # of the store's district map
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
        self.reference = None
        self.structure = None
        self._faiss = None

    def __len__(self) -> int:
        return len(self.descriptors)

    @property
    def district(self) -> str:
        return self.meta.district

    @property
    def gsd_m(self) -> float:
        """Ground metres per pixel of the store's district map."""
        return self.meta.gsd_m

    @property
    def grid(self) -> Grid:
        return Grid(self.meta.window_px, self.meta.input_px, self.meta.cell)

    @property
    def bytes_per_patch(self) -> int:
        return int(self.descriptors.shape[1]) * (2 if self.codec else 4)

    def owns(self, lon: float, lat: float) -> bool:
        """Whether (lon, lat) lies in the store's own district: its map, less any halo of the
        neighbours' pixels around it (:attr:`StoreMeta.district_window`); on a map without one,
        where the map holds valid pixels (its refinement cells', in stores that have them)."""
        col, row = self.georef.px(lon, lat)
        if self.meta.district_window is not None:
            c0, r0, w, h = self.meta.district_window
            return c0 <= col < c0 + w and r0 <= row < r0 + h
        ref = self.reference
        if ref is None:
            return 0 <= col < self.meta.width and 0 <= row < self.meta.height
        i, j = int(row // ref.cell_px), int(col // ref.cell_px)
        return 0 <= i < ref.shape[0] and 0 <= j < ref.shape[1] and bool(ref.valid[i, j] > 0.5)

    def check_backbone(self, backbone: Backbone) -> None:
        """Refuse a query made with another backbone or preprocessing than the store's."""
        check_file_backbone(self.path, self.backbone, backbone)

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


def _needed(value: float | None, name: str) -> float:
    """An attribute a dataset in the store needs (refinement cells, the field)."""
    if value is None:
        raise StoreError(f"the store lacks attribute {name!r} for one of its datasets (damaged)")
    return value
