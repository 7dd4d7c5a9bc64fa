"""Window samplers: where square windows go on a map, apart from what reads them.

As torchgeo keeps ``GridGeoSampler`` apart from its datasets, a sampler only
chooses upper-left positions (row, col) of square windows on a validity grid; the
patch writer, the feature stores, the evaluation and the demo each read what they
need there. The grid is whatever the caller's pixels are: map pixels for patches
and query windows, feature cells for a store.

Every sampler keeps only windows with at most ``max_masked`` of their area invalid,
measured on ``valid`` (a bool mask, or a share of valid pixels per grid cell).

- :class:`GridSampler`: a regular grid, ``stride`` apart;
- :class:`JitteredSampler`: that grid with every window moved by a seeded uniform
  integer in [-jitter, jitter] per axis (the paper's test windows);
- :class:`BalancedSampler`: the grid whose stride gives about ``target`` windows
  (the paper's balancing of districts of different sizes);
- :class:`RandomSampler`: ``count`` windows at seeded random places.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InvalidParameter

#: The smallest window (px) any stage accepts.
MIN_WINDOW_PX = 32


@dataclass(frozen=True)
class Windows:
    """Sampled windows: upper-left ``positions`` (N, 2) as (row, col), how many candidates were
    ``skipped`` as too masked, and the grid ``stride`` used (None for random windows)."""

    positions: np.ndarray
    skipped: int
    stride: int | None

    def __len__(self) -> int:
        return len(self.positions)


def grid_positions(height: int, width: int, window: int, stride: int) -> np.ndarray:
    """Upper-left (row, col) (N, 2) int64 of every window on a regular grid, row by row."""
    rows = np.arange(0, height - window + 1, stride)
    cols = np.arange(0, width - window + 1, stride)
    r, c = np.meshgrid(rows, cols, indexing="ij")
    return np.column_stack([r.ravel(), c.ravel()]).astype(np.int64)


def valid_share(valid: np.ndarray, positions: np.ndarray, window: int) -> np.ndarray:
    """Mean of ``valid`` (bool or float shares) over each window, through a summed-area table."""
    sat = np.zeros((valid.shape[0] + 1, valid.shape[1] + 1), np.float64)
    sat[1:, 1:] = np.cumsum(np.cumsum(valid, 0, dtype=np.float64), 1)
    r, c = positions[:, 0], positions[:, 1]
    s = sat[r + window, c + window] - sat[r, c + window] - sat[r + window, c] + sat[r, c]
    return s / float(window * window)


@dataclass(frozen=True, kw_only=True)
class _Sampler:
    window: int
    max_masked: float = 0.05

    def __post_init__(self) -> None:
        if self.window < 1:
            raise InvalidParameter(f"window must be >= 1, got {self.window}")
        if not 0 <= self.max_masked <= 1:
            raise InvalidParameter(f"max_masked must lie in [0, 1], got {self.max_masked}")

    def _keep(self, valid: np.ndarray, pos: np.ndarray, stride: int | None) -> Windows:
        if not len(pos):
            return Windows(pos.reshape(0, 2).astype(np.int64), 0, stride)
        ok = valid_share(valid, pos, self.window) >= 1 - self.max_masked - 1e-6
        return Windows(pos[ok], int((~ok).sum()), stride)

    def sample(self, valid: np.ndarray) -> Windows:  # pragma: no cover - every sampler overrides it
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True)
class GridSampler(_Sampler):
    """Windows on a regular grid ``stride`` apart."""

    stride: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.stride < 1:
            raise InvalidParameter(f"stride must be > 0, got {self.stride}")

    def sample(self, valid: np.ndarray) -> Windows:
        h, w = valid.shape
        return self._keep(valid, grid_positions(h, w, self.window, self.stride), self.stride)


@dataclass(frozen=True, kw_only=True)
class JitteredSampler(GridSampler):
    """The grid of :class:`GridSampler`, each window moved by a seeded uniform integer in
    [-jitter, jitter] per axis and kept inside the grid."""

    jitter: int = 0
    seed: int | tuple[int, ...] = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.jitter < 0:
            raise InvalidParameter(f"jitter must be >= 0, got {self.jitter}")

    def sample(self, valid: np.ndarray) -> Windows:
        h, w = valid.shape
        pos = grid_positions(h, w, self.window, self.stride)
        if self.jitter and len(pos):
            rng = np.random.default_rng(self.seed)
            pos = pos + rng.integers(-self.jitter, self.jitter + 1, size=pos.shape)
            pos[:, 0] = np.clip(pos[:, 0], 0, h - self.window)
            pos[:, 1] = np.clip(pos[:, 1], 0, w - self.window)
        return self._keep(valid, pos, self.stride)


@dataclass(frozen=True, kw_only=True)
class BalancedSampler(_Sampler):
    """The regular grid whose stride yields the number of usable windows closest to ``target``."""

    target: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.target < 1:
            raise InvalidParameter(f"balance must be >= 1, got {self.target}")

    def stride_for(self, valid: np.ndarray) -> int:
        h, w = valid.shape
        counts: dict[int, int] = {}

        def count(s: int) -> int:
            if s not in counts:
                counts[s] = len(GridSampler(window=self.window, max_masked=self.max_masked, stride=s).sample(valid))
            return counts[s]

        lo, hi = 1, max(w, h)
        while lo < hi:  # the count falls as the stride grows
            mid = (lo + hi) // 2
            if count(mid) > self.target:
                lo = mid + 1
            else:
                hi = mid
        return min((s for s in (lo - 1, lo, lo + 1) if s >= 1), key=lambda s: (abs(count(s) - self.target), s))

    def sample(self, valid: np.ndarray) -> Windows:
        return GridSampler(window=self.window, max_masked=self.max_masked, stride=self.stride_for(valid)).sample(valid)


@dataclass(frozen=True, kw_only=True)
class RandomSampler(_Sampler):
    """``count`` windows at seeded uniform random places (tried up to 50 times each)."""

    count: int = 1
    seed: int | tuple[int, ...] = 0

    def sample(self, valid: np.ndarray) -> Windows:
        h, w = valid.shape
        if h < self.window or w < self.window:
            return Windows(np.zeros((0, 2), np.int64), 0, None)
        rng = np.random.default_rng(self.seed)
        out: list[tuple[int, int]] = []
        skipped = 0
        for _ in range(50 * self.count):
            if len(out) == self.count:
                break
            # column first, then row: the order earlier releases drew them in
            c, r = int(rng.integers(0, w - self.window + 1)), int(rng.integers(0, h - self.window + 1))
            share = valid[r:r + self.window, c:c + self.window].mean()
            if share >= 1 - self.max_masked - 1e-6:
                out.append((r, c))
            else:
                skipped += 1
        return Windows(np.array(out, np.int64).reshape(-1, 2), skipped, None)
