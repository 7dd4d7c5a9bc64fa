"""Backbone feature maps over a whole district map, block by block (dense), or per patch.

A store's patches are windows of ``window`` map pixels, each resized to ``input_px``
(224) as the paper did; the map is therefore scaled by ``s = input_px / window``. At
a tap of output stride ``cell`` (16 for block4_pool, 32 for block5_pool), one feature
cell covers ``cell / s`` map pixels and a window covers ``input_px / cell`` cells.

``dense``: the scaled map goes through the network in blocks of cells with a halo of
context around each block (so block edges barely differ from one pass over the whole
map), and every window's features are cut from the one feature map. Cost grows with
the map's area, not with patches x patch area. ``patch``: one forward pass per window.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import rasterio
import torch
from rasterio.enums import Resampling
from rasterio.windows import Window

from .backbones import Backbone

#: Output stride (input pixels per feature cell) of each VGG16 tap.
TAP_STRIDE = {"block3_conv3": 4, "block3_pool": 8, "block4_conv3": 8, "block4_pool": 16, "layer14": 16,
              "block5_conv3": 16, "block5_pool": 32, "layer18": 32, "head": 32}


@dataclass(frozen=True)
class Grid:
    """How windows of a map relate to feature cells."""

    window_px: int  # window edge, map pixels
    input_px: int  # the window's edge once resized for the network
    cell: int  # network input pixels per feature cell

    @property
    def scale(self) -> float:
        """Network input pixels per map pixel."""
        return self.input_px / self.window_px

    @property
    def cell_map_px(self) -> float:
        """Map pixels per feature cell."""
        return self.cell / self.scale

    @property
    def window_cells(self) -> int:
        return self.input_px // self.cell


def read_scaled(ds: rasterio.io.DatasetReader, row: float, col: float, height: float, width: float,
                out_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """RGB (3, h, w) uint8 and validity (h, w) bool of a map window (map pixels, may extend
    past the edges: outside is invalid), resampled to ``out_shape`` by area averaging."""
    w = Window(col, row, width, height)
    # boundless reads go through a VRT: much slower, so only where the window leaves the map
    outside = col < 0 or row < 0 or col + width > ds.width or row + height > ds.height
    rgb = ds.read((1, 2, 3), window=w, out_shape=(3, *out_shape), boundless=outside, fill_value=0,
                  resampling=Resampling.average)
    valid = ds.read_masks(1, window=w, out_shape=out_shape, boundless=outside, resampling=Resampling.nearest) > 0
    return rgb, valid


def cell_validity(ds: rasterio.io.DatasetReader, grid: Grid) -> np.ndarray:
    """Share of valid (unmasked) map pixels in every feature cell (rows, cols)."""
    rows = int(ds.height * grid.scale) // grid.cell
    cols = int(ds.width * grid.scale) // grid.cell
    c = grid.cell_map_px
    m = ds.read_masks(1, window=Window(0, 0, cols * c, rows * c), out_shape=(rows, cols), boundless=True,
                      resampling=Resampling.average)
    return m.astype(np.float32) / 255.0


def dense_features(backbone: Backbone, ds: rasterio.io.DatasetReader, grid: Grid, tap: str, *,
                   block_cells: int = 40, halo_cells: int = 2,
                   progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """The feature map (C, rows, cols) float16 of a whole district map.

    Cell (i, j) covers map pixels from ``(i, j) * grid.cell_map_px``. Computed in blocks of
    ``block_cells`` with ``halo_cells`` of context on every side, so memory stays bounded.
    """
    rows = int(ds.height * grid.scale) // grid.cell
    cols = int(ds.width * grid.scale) // grid.cell
    out: np.ndarray | None = None
    c = grid.cell_map_px
    # equal blocks: a ragged last block would pay a whole halo for a sliver of map
    bh = -(-rows // -(-rows // block_cells))
    bw = -(-cols // -(-cols // block_cells))
    blocks = [(r0, c0) for r0 in range(0, rows, bh) for c0 in range(0, cols, bw)]
    for k, (r0, c0) in enumerate(blocks):
        r1, c1 = min(rows, r0 + bh), min(cols, c0 + bw)
        h, w = r1 - r0 + 2 * halo_cells, c1 - c0 + 2 * halo_cells
        rgb, _ = read_scaled(ds, (r0 - halo_cells) * c, (c0 - halo_cells) * c, h * c, w * c,
                             (h * grid.cell, w * grid.cell))
        f = backbone.features(torch.from_numpy(rgb)[None], tap)[0].numpy()
        if out is None:
            out = np.zeros((f.shape[0], rows, cols), np.float16)
        out[:, r0:r1, c0:c1] = f[:, halo_cells:halo_cells + r1 - r0, halo_cells:halo_cells + c1 - c0]
        if progress:
            progress(k + 1, len(blocks))
    if out is None:
        raise ValueError("the map is smaller than one feature cell")
    return out


def window_positions(valid: np.ndarray, grid: Grid, stride_cells: int, max_masked: float) -> np.ndarray:
    """Upper-left cells (N, 2) of every window on the cell grid with at most ``max_masked`` invalid."""
    n = grid.window_cells
    rows, cols = valid.shape
    if rows < n or cols < n:
        return np.zeros((0, 2), np.int64)
    # window means of validity through a summed-area table
    sat = np.pad(valid, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    ii, jj = np.meshgrid(np.arange(0, rows - n + 1, stride_cells), np.arange(0, cols - n + 1, stride_cells),
                         indexing="ij")
    share = (sat[ii + n, jj + n] - sat[ii, jj + n] - sat[ii + n, jj] + sat[ii, jj]) / (n * n)
    keep = share >= 1 - max_masked - 1e-6
    return np.stack([ii[keep], jj[keep]], 1).astype(np.int64)


def patch_features(backbone: Backbone, ds: rasterio.io.DatasetReader, grid: Grid, tap: str, cells: np.ndarray,
                   batch: int = 8, progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Feature maps (N, C, n, n) float16 of windows at upper-left ``cells``, one forward pass each (the paper's way)."""
    c, n = grid.cell_map_px, grid.window_cells
    out = []
    for i in range(0, len(cells), batch):
        imgs = [read_scaled(ds, r * c, q * c, n * c, n * c, (grid.input_px, grid.input_px))[0]
                for r, q in cells[i:i + batch]]
        out.append(backbone.features(torch.from_numpy(np.stack(imgs)), tap).numpy().astype(np.float16))
        if progress:
            progress(min(i + batch, len(cells)), len(cells))
    return np.concatenate(out) if out else np.zeros((0, 0, n, n), np.float16)


def image_features(backbone: Backbone, images: np.ndarray, tap: str) -> np.ndarray:
    """Feature maps (N, C, h, w) float32 of uint8 RGB images (N, H, W, 3) already at network size."""
    return backbone.features(torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))), tap).numpy()
