"""Patch descriptors from window feature maps: the paper's ``flat`` maps, or ``compact`` codes.

``flat``
    the window's feature map flattened (C x n x n float32: 100,352 values for a
    block4_pool window, 25,088 for block5_pool), compared by exact L2 distance.
``compact``
    spatial layout kept, bytes cut: the map is average-pooled to ``grid`` x ``grid``
    cells; each cell's channels are projected by a PCA learnt on the store's own cells
    (whitened, ``cell_dims`` kept); the concatenation is signed-square-rooted,
    L2-normalised, projected again by a whitened PCA to ``dims`` and L2-normalised,
    stored as float16 and compared by inner product (cosine).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import StoreError
from .registry import DESCRIPTORS

__all__ = ["DESCRIPTORS", "CompactCodec", "box_pool", "flat", "pool_grid", "whitened_pca"]


def pool_grid(maps: np.ndarray, grid: int) -> np.ndarray:
    """Average-pool window maps (N, C, n, n) to (N, C, grid, grid); n must be a multiple of grid."""
    n = maps.shape[-1]
    if n % grid:
        raise StoreError(f"a window of {n} cells does not pool to a {grid} x {grid} grid")
    k = n // grid
    return maps.reshape(*maps.shape[:2], grid, k, grid, k).mean(axis=(3, 5), dtype=np.float32)


def box_pool(fmap: np.ndarray, k: int) -> np.ndarray:
    """Mean over every k x k block of cells of a map (C, H, W), at every cell (C, H - k + 1, W - k + 1), float32:
    a window's grid-pooled map is then a strided slice of it, with no per-window pooling."""
    h, w = fmap.shape[1] - k + 1, fmap.shape[2] - k + 1
    out = np.zeros((fmap.shape[0], h, w), np.float32)
    for a in range(k):
        for b in range(k):
            out += fmap[:, a:a + h, b:b + w]
    return out / (k * k)


def _l2(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def whitened_pca(x: np.ndarray, dims: int, shrink: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean and whitening projection (D, dims); eigenvalues are shrunk towards their mean
    by ``shrink`` so small, noisy directions are not blown up."""
    mean = x.mean(0, dtype=np.float64).astype(np.float32)
    xc = x.astype(np.float32) - mean
    cov = (xc.T @ xc).astype(np.float64) / max(1, len(x) - 1)
    vals, vecs = np.linalg.eigh(cov)
    order = np.argsort(vals)[::-1][:dims]
    vals, vecs = np.maximum(vals[order], 0), vecs[:, order]
    vals = (1 - shrink) * vals + shrink * vals.mean()
    return mean.astype(np.float32), (vecs / np.sqrt(vals + 1e-12)).astype(np.float32)


@dataclass
class CompactCodec:
    """The learnt projections of the ``compact`` descriptor."""

    grid: int
    cell_mean: np.ndarray  # (C,)
    cell_proj: np.ndarray  # (C, cell_dims)
    mean: np.ndarray  # (grid * grid * cell_dims,)
    proj: np.ndarray  # (grid * grid * cell_dims, dims)

    @property
    def dims(self) -> int:
        return int(self.proj.shape[1])

    @classmethod
    def fit(cls, pooled: np.ndarray, cell_dims: int = 32, dims: int = 256, shrink: float = 0.2,
            seed: int = 0) -> CompactCodec:
        """Learn the projections from sample window maps already pooled by :func:`pool_grid` (N, C, g, g)."""
        grid = pooled.shape[-1]
        cells = pooled.transpose(0, 2, 3, 1).reshape(-1, pooled.shape[1])
        rng = np.random.default_rng(seed)
        if len(cells) > 50_000:
            cells = cells[rng.choice(len(cells), 50_000, replace=False)]
        cell_dims = min(cell_dims, cells.shape[1])
        cm, cp = whitened_pca(cells, cell_dims, shrink)
        codec = cls(grid, cm, cp, np.zeros(0, np.float32), np.zeros((0, 0), np.float32))
        z = codec._stage1(pooled)
        dims = min(dims, z.shape[1], max(1, len(z) - 1))
        codec.mean, codec.proj = whitened_pca(z, dims, shrink)
        return codec

    def _stage1(self, pooled: np.ndarray) -> np.ndarray:
        cells = pooled.transpose(0, 2, 3, 1)  # (N, g, g, C)
        z = ((cells - self.cell_mean) @ self.cell_proj).reshape(len(pooled), -1)
        return _l2(np.sign(z) * np.sqrt(np.abs(z)))

    def encode(self, maps: np.ndarray) -> np.ndarray:
        """Descriptors (N, dims) float16 of window maps (N, C, n, n)."""
        return self.encode_pooled(pool_grid(maps, self.grid))

    def encode_pooled(self, pooled: np.ndarray) -> np.ndarray:
        """Descriptors (N, dims) float16 of window maps already pooled to the grid (N, C, g, g)."""
        z = self._stage1(pooled.astype(np.float32, copy=False))
        return _l2((z - self.mean) @ self.proj).astype(np.float16)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"cell_mean": self.cell_mean, "cell_proj": self.cell_proj, "mean": self.mean, "proj": self.proj,
                "grid": np.array(self.grid)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> CompactCodec:
        return cls(int(a["grid"]), a["cell_mean"], a["cell_proj"], a["mean"], a["proj"])


def flat(maps: np.ndarray) -> np.ndarray:
    """The paper's descriptor: each window map flattened, float32."""
    return maps.reshape(len(maps), -1).astype(np.float32)
