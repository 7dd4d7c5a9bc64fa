"""Windowed patch datasets: district maps (GeoTIFF) to one HDF5 file of labelled patches.

HDF5 layout (N patches of H x W pixels)::

    /patches   uint8 (N, H, W, 3)   one patch per chunk, LZF-compressed
    /label     int16 (N,)           index into attrs["district_names"]
    /source    int16 (N,)           index into attrs["source_files"]
    /row, /col int32 (N,)           pixel row/col of the window's upper-left corner in its source map
    /x, /y     float64 (N,)         map coordinates (source CRS) of that corner
    /cx, /cy   float64 (N,)         map coordinates of the window centre
    /lon, /lat float64 (N,)         WGS84 degrees of the window centre
    /split     int8 (N,)            0 train, 1 validation, -1 no split

    attrs: crs (WKT), transforms (n_sources, 6: GDAL geotransforms), source_files, source_sha256,
           district_names, window_px, stride_px (per source), jitter_px, seed, resize_px,
           gsd_m (ground metres per pixel, per source; ground_m_per_px in files before it), max_masked,
           split_fraction, split_gap_px, tool_version

Patches keep the map's geometry even when ``resize`` stores them smaller:
row/col/x/y always describe the original window (resizing is an area average).

About splits: windows at stride 50 of 500 px overlap by 90%, so a *random*
train/validation split puts near-copies of every validation patch in the
training set and inflates validation accuracy. ``split`` instead keeps one
band of each map's rows for validation and drops every window that crosses
into the other band (or into the gap between them): no training window
overlaps a validation window.
"""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .errors import InvalidParameter, RasterError
from .files import atomic_output, check_output_path, sha256_file
from .hdf5 import checked_dataset, hdf5_writer
from .maps import DistrictMap
from .samplers import MIN_WINDOW_PX, BalancedSampler, JitteredSampler


@dataclass
class PatchSummary:
    """What :func:`write_patches` wrote."""

    path: str
    patches: int
    per_district: dict[str, int]
    skipped_masked: int
    dropped_by_split: int
    window_px: int
    stride_px: list[int]
    seconds: float

    def line(self) -> str:
        per = ", ".join(f"{k} {v}" for k, v in self.per_district.items())
        return (f"{self.path}: {self.patches} patches of {self.window_px} px ({per}); "
                f"{self.skipped_masked} skipped as masked, {self.dropped_by_split} dropped at split edges; "
                f"{self.seconds:.1f} s")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PatchOptions:
    """How maps are cut into patches (see :func:`write_patches`)."""

    window: int | None = None
    window_m: float | None = None
    stride: int | None = None
    stride_m: float | None = None
    balance: int | None = None
    jitter: int = 0
    seed: int = 0
    split: float | None = None
    split_gap: int = 0
    max_masked: float = 0.05
    resize: int | None = None

    def check(self) -> None:
        if (self.window is None) == (self.window_m is None):
            raise InvalidParameter("give exactly one of window and window_m")
        if sum(x is not None for x in (self.stride, self.stride_m, self.balance)) > 1:
            raise InvalidParameter("give at most one of stride, stride_m and balance")
        if not 0 <= self.max_masked <= 1:
            raise InvalidParameter(f"max_masked must lie in [0, 1], got {self.max_masked}")
        if self.jitter < 0:
            raise InvalidParameter(f"jitter must be >= 0, got {self.jitter}")
        if self.split is not None and not 0 < self.split < 1:
            raise InvalidParameter(f"split must lie in (0, 1), got {self.split}")
        if self.split_gap < 0:
            raise InvalidParameter(f"split_gap must be >= 0, got {self.split_gap}")
        if self.resize is not None and self.resize < 8:
            raise InvalidParameter(f"resize must be >= 8 px, got {self.resize}")
        if self.balance is not None and self.balance < 1:
            raise InvalidParameter(f"balance must be >= 1, got {self.balance}")


@dataclass(frozen=True)
class MapWindows:
    """The windows chosen on one map: upper-left (row, col) positions and their split side."""

    name: str
    map: DistrictMap
    positions: np.ndarray
    sides: np.ndarray
    stride: int
    skipped: int
    dropped: int


@dataclass(frozen=True)
class PatchPlan:
    """Every window of every map, and how patches are stored."""

    window: int
    size: int
    options: PatchOptions
    maps: list[MapWindows]

    @property
    def count(self) -> int:
        return sum(len(m.positions) for m in self.maps)

    @property
    def district_names(self) -> list[str]:
        return list(dict.fromkeys(m.name for m in self.maps))


def split_sides(pos: np.ndarray, window: int, height: int, fraction: float, gap: int,
                rng: np.random.Generator) -> np.ndarray:
    """0 (train), 1 (validation) or -1 (dropped) per window: a spatial split in two bands.

    A band of ``fraction`` of the map's rows (at the top or the bottom, by the seed) is the
    validation side; windows that reach into the ``gap`` rows between the bands, or cross
    them, are dropped, so no training window overlaps, or comes within ``gap`` px of, a
    validation window.
    """
    line = int(round((1.0 - fraction) * height))
    top, bottom = pos[:, 0], pos[:, 0] + window
    out = np.full(len(pos), -1, np.int8)
    val_at_bottom = bool(rng.integers(2))
    if val_at_bottom:
        out[bottom <= line - gap // 2] = 0
        out[top >= line + (gap - gap // 2)] = 1
    else:
        line = height - line
        out[top >= line + (gap - gap // 2)] = 0
        out[bottom <= line - gap // 2] = 1
    return out


def plan_patches(maps: Sequence[DistrictMap], names: Sequence[str], options: PatchOptions) -> PatchPlan:
    """Choose every map's windows: stride (pixels, metres or balanced), jitter, masked windows
    skipped, split sides."""
    o = options
    crs0 = maps[0].crs
    for m in maps:
        if m.crs != crs0:
            raise RasterError(f"maps are in different CRSs: {maps[0].path} is {crs0.to_string()}, "
                              f"{m.path} is {m.crs.to_string()}")
    win = int(o.window) if o.window is not None else int(round(o.window_m / maps[0].gsd_m))  # type: ignore[operator]
    if win < MIN_WINDOW_PX:
        raise InvalidParameter(f"window must be >= {MIN_WINDOW_PX} px, got {win}")
    chosen = []
    for i, (m, name) in enumerate(zip(maps, names)):
        if win > m.width or win > m.height:
            raise InvalidParameter(f"window of {win} px is larger than {m.path} ({m.width} x {m.height} px)")
        valid = m.valid_mask()
        if o.balance is not None:
            stride = BalancedSampler(window=win, max_masked=o.max_masked, target=o.balance).stride_for(valid)
        elif o.stride_m is not None:
            stride = int(round(o.stride_m / m.gsd_m))
        else:
            stride = int(o.stride) if o.stride is not None else win
        if stride <= 0:
            raise InvalidParameter(f"stride must be > 0, got {stride}")
        got = JitteredSampler(window=win, max_masked=o.max_masked, stride=stride, jitter=o.jitter,
                              seed=(o.seed, i)).sample(valid)
        pos, sides, dropped = got.positions, np.full(len(got), -1, np.int8), 0
        if o.split is not None:
            sides = split_sides(pos, win, m.height, o.split, o.split_gap, np.random.default_rng([o.seed, i]))
            dropped = int((sides < 0).sum())
            pos, sides = pos[sides >= 0], sides[sides >= 0]
        chosen.append(MapWindows(name, m, pos, sides, stride, got.skipped, dropped))
    plan = PatchPlan(win, o.resize or win, o, chosen)
    if plan.count == 0:
        raise InvalidParameter("no window qualifies (all masked, or the maps are too small)")
    return plan


def write_patches(
    maps: Sequence[str | Path],
    output: str | Path,
    *,
    window: int | None = None,
    window_m: float | None = None,
    stride: int | None = None,
    stride_m: float | None = None,
    balance: int | None = None,
    jitter: int = 0,
    seed: int = 0,
    split: float | None = None,
    split_gap: int | None = None,
    max_masked: float = 0.05,
    resize: int | None = None,
    names: Sequence[str] | None = None,
    overwrite: bool = False,
    parts: Sequence[str | Path] | None = None,
) -> PatchSummary:
    """Cut district maps into labelled windows and write them to one HDF5 file.

    Window and stride are pixels, or ground metres (``window_m``, ``stride_m``) converted
    with each map's ground metres per pixel. ``balance`` picks each map's stride so each
    yields about that many patches. ``jitter`` moves every window by a seeded uniform
    integer. ``split`` is the share of each map's rows kept for validation, as one band,
    with a ``split_gap`` (px, default 0) between the bands. Windows with more than
    ``max_masked`` of masked pixels are skipped. ``names`` label the maps (default:
    :func:`geotiles.maps.default_district_name`).

    ``parts``: band files of :func:`write_patch_band` holding every patch of this request in
    order (a cluster's workers cut them): their pixels are copied instead of cut again, and the
    file is the same as without them.
    """
    t0 = time.perf_counter()
    out = check_output_path(output, overwrite)
    options = PatchOptions(window, window_m, stride, stride_m, balance, jitter, seed, split, split_gap or 0,
                           max_masked, resize)
    with planned(maps, names, options) as plan:
        # every patch uncompressed and its record: an upper bound (LZF only shrinks them)
        needed = plan.count * (plan.size * plan.size * 3 + 64) + (1 << 20)
        with atomic_output(out, needed_bytes=needed) as tmp:
            _write_hdf5(plan, tmp, None if parts is None else _read_parts(parts, plan.count))
    per: dict[str, int] = {}
    for m in plan.maps:
        per[m.name] = per.get(m.name, 0) + len(m.positions)
    return PatchSummary(str(out), plan.count, per, sum(m.skipped for m in plan.maps),
                        sum(m.dropped for m in plan.maps), plan.window, [m.stride for m in plan.maps],
                        time.perf_counter() - t0)


@contextmanager
def planned(maps: Sequence[str | Path], names: Sequence[str] | None, options: PatchOptions) -> Iterator[PatchPlan]:
    """The maps opened and their windows chosen (:func:`plan_patches`), closed after the block."""
    options.check()
    if not maps:
        raise InvalidParameter("no maps given")
    with ExitStack() as stack:
        opened = [stack.enter_context(DistrictMap(m)) for m in maps]
        names = list(names) if names else [m.district_name for m in opened]
        if len(names) != len(maps):
            raise InvalidParameter(f"{len(names)} names for {len(maps)} maps")
        yield plan_patches(opened, names, options)


# -- in bands, for a cluster: workers cut consecutive windows (row bands of the grid), one writer merges --

def patch_bands(count: int, per_band: int = 256) -> list[tuple[int, int]]:
    """Patches 0..count cut into bands of ``per_band`` consecutive ones: (first, last + 1) of each.
    Windows are chosen row by row, so a band is a band of rows of the map."""
    if per_band < 1:
        raise InvalidParameter(f"per_band must be >= 1, got {per_band}")
    return [(k, min(k + per_band, count)) for k in range(0, count, per_band)]


def _plan_windows(plan: PatchPlan) -> Iterator[np.ndarray]:
    for mw in plan.maps:
        if len(mw.positions):
            for _, _, img, _ in mw.map.windows(mw.positions, plan.window, plan.size):
                yield img


def write_patch_band(maps: Sequence[str | Path], part: str | Path, band: tuple[int, int], options: PatchOptions,
                     names: Sequence[str] | None = None) -> int:
    """Cut patches ``band`` (first, last + 1, in the order :func:`write_patches` stores them) of the
    request (``maps``, ``options``, ``names``) into the HDF5 file ``part`` (``/patches`` only,
    written atomically); returns how many."""
    k0, k1 = band
    with planned(maps, names, options) as plan:
        if not 0 <= k0 <= k1 <= plan.count:
            raise InvalidParameter(f"patches {band} are outside the request's 0-{plan.count}")
        with atomic_output(part) as tmp, hdf5_writer(tmp) as h5:
            size = plan.size
            pd = checked_dataset(h5, "patches", shape=(k1 - k0, size, size, 3), dtype=np.uint8,
                                 chunks=(1, size, size, 3), compression="lzf")
            k = 0
            for mw in plan.maps:  # only the maps and windows that the band covers are read
                n = len(mw.positions)
                lo, hi = max(k0, k) - k, min(k1, k + n) - k
                if lo < hi:
                    for j, (_, _, img, _) in enumerate(mw.map.windows(mw.positions[lo:hi], plan.window, size)):
                        pd[k + lo - k0 + j] = img
                k += n
    return k1 - k0


def _read_parts(parts: Sequence[str | Path], count: int) -> Iterator[np.ndarray]:
    sizes = []
    for part in parts:
        with h5py.File(part, "r") as h5:
            sizes.append(len(h5["patches"]))
    if sum(sizes) != count:
        raise InvalidParameter(f"the band files hold {sum(sizes)} patches, the request {count}")
    for part in parts:
        with h5py.File(part, "r") as h5:
            d = h5["patches"]
            for i in range(len(d)):
                yield d[i]


_COLUMNS = (("label", np.int16), ("source", np.int16), ("row", np.int32), ("col", np.int32), ("x", np.float64),
            ("y", np.float64), ("cx", np.float64), ("cy", np.float64), ("lon", np.float64), ("lat", np.float64),
            ("split", np.int8))


def _write_hdf5(plan: PatchPlan, path: Path, images: Iterator[np.ndarray] | None = None) -> None:
    """Write the plan's patches (cut from the maps, or ``images`` in order) and their records to a
    new HDF5 file at ``path``."""
    n, size, win, o = plan.count, plan.size, plan.window, plan.options
    names = plan.district_names
    with hdf5_writer(path) as h5:
        pd = checked_dataset(h5, "patches", shape=(n, size, size, 3), dtype=np.uint8, chunks=(1, size, size, 3),
                             compression="lzf")
        cols = {k: checked_dataset(h5, k, shape=(n,), dtype=t) for k, t in _COLUMNS}
        k = 0
        for i, mw in enumerate(plan.maps):
            m, pos = mw.map, mw.positions
            if not len(pos):
                continue
            r, c = pos[:, 0], pos[:, 1]
            x, y = m.xy(c, r)
            cx, cy = m.window_centre(c, r, win)
            lon, lat = m.lonlat(c + win / 2, r + win / 2)
            sl = slice(k, k + len(pos))
            for key, val in (("label", names.index(mw.name)), ("source", i), ("row", r), ("col", c), ("x", x),
                             ("y", y), ("cx", cx), ("cy", cy), ("lon", lon), ("lat", lat), ("split", mw.sides)):
                cols[key][sl] = val
            k += len(pos)
        for j, img in enumerate(_plan_windows(plan) if images is None else images):
            pd[j] = img
        a = h5.attrs
        a["crs"] = plan.maps[0].map.crs.to_wkt()
        a["transforms"] = np.array([mw.map.transform.to_gdal() for mw in plan.maps])  # GDAL 6-tuples
        a["source_files"] = [str(mw.map.path.resolve()) for mw in plan.maps]
        a["source_sha256"] = [sha256_file(mw.map.path) for mw in plan.maps]
        a["district_names"] = names
        a["window_px"] = win
        a["stride_px"] = np.array([mw.stride for mw in plan.maps])
        a["jitter_px"] = o.jitter
        a["seed"] = o.seed
        a["resize_px"] = size
        a["gsd_m"] = np.array([mw.map.gsd_m for mw in plan.maps])
        a["max_masked"] = o.max_masked
        a["split_fraction"] = o.split if o.split is not None else -1.0
        a["split_gap_px"] = o.split_gap if o.split is not None else -1
        a["created"] = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
        a["tool_version"] = __version__
