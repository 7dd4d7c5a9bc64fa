"""Backbone feature maps over a whole district map, block by block (dense), or per window.

A store's windows are ``window`` map pixels square, each resized to ``input_px``
(224) as the paper did; the map is therefore scaled by ``s = input_px / window``. At
a tap of output stride ``cell`` (16 for block4_pool, 32 for block5_pool), one feature
cell covers ``cell / s`` map pixels and a window covers ``input_px / cell`` cells.

``dense``: the scaled map goes through the network in blocks of cells with a halo of
context around each block (so block edges barely differ from one pass over the whole
map), and every window's features are cut from the one feature map. Cost grows with
the map's area, not with windows x window area. ``patch``: one forward pass per window.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from rasterio.windows import Window

from geotiles.maps import DistrictMap
from geotiles.samplers import GridSampler

from .backbones import Backbone
from .errors import StoreError
from .registry import TAP_STRIDE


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

    def cells_of(self, m: DistrictMap) -> tuple[int, int]:
        """(rows, cols) of whole feature cells the map holds."""
        return int(m.height * self.scale) // self.cell, int(m.width * self.scale) // self.cell

    def read(self, m: DistrictMap, row_cell: float, col_cell: float, rows: int, cols: int) -> np.ndarray:
        """RGB (3, rows * cell, cols * cell) uint8 at network scale of a block of cells whose
        upper-left cell is (row_cell, col_cell); it may reach past the map (black there)."""
        c = self.cell_map_px
        rgb, _ = m.read(Window(col_cell * c, row_cell * c, cols * c, rows * c), (rows * self.cell, cols * self.cell))
        return rgb


def cell_validity(m: DistrictMap, grid: Grid) -> np.ndarray:
    """Share of valid map pixels in every feature cell (rows, cols) float32."""
    return m.valid_share(grid.cell_map_px, *grid.cells_of(m))


def window_cells(m: DistrictMap, grid: Grid, stride_cells: int, max_masked: float) -> np.ndarray:
    """Upper-left cells (N, 2) of every window on the cell grid with at most ``max_masked`` invalid."""
    valid = cell_validity(m, grid)
    if min(valid.shape) < grid.window_cells:
        return np.zeros((0, 2), np.int64)
    return GridSampler(window=grid.window_cells, stride=stride_cells, max_masked=max_masked).sample(valid).positions


def dense_features(backbone: Backbone, m: DistrictMap, grid: Grid, tap: str, *,
                   block_cells: int = 40, halo_cells: int = 2,
                   progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """The feature map (C, rows, cols) float16 of a whole district map at ``tap`` (see
    :func:`dense_feature_maps`)."""
    return dense_feature_maps(backbone, m, grid, (tap,), block_cells=block_cells, halo_cells=halo_cells,
                              progress=progress)[tap]


def dense_feature_maps(backbone: Backbone, m: DistrictMap, grid: Grid, taps: tuple[str, ...], *,
                       block_cells: int = 40, halo_cells: int = 2,
                       progress: Callable[[int, int], None] | None = None) -> dict[str, np.ndarray]:
    """Feature maps of a whole district map at several taps, from one pass: {tap: (C, r, c) float16}.

    ``grid.cell`` is the coarsest tap's stride; a tap of stride ``grid.cell / f`` gets a map
    ``f`` times finer (cell (i, j) covers map pixels from ``(i, j) * grid.cell_map_px / f``).
    Computed in blocks of ``block_cells`` (coarse cells) with ``halo_cells`` of context on every
    side (:func:`dense_blocks`, :func:`block_feature_maps`), so memory stays bounded.
    """
    blocks = dense_blocks(m, grid, block_cells)
    out: dict[str, np.ndarray] = {}
    for k, block in enumerate(blocks):
        place(out, block, block_feature_maps(backbone, m, grid, taps, block, halo_cells), grid.cells_of(m))
        if progress:
            progress(k + 1, len(blocks))
    return out


Block = tuple[int, int, int, int]


def dense_blocks(m: DistrictMap, grid: Grid, block_cells: int = 40) -> list[Block]:
    """The blocks of the dense pass over ``m``: (row0, row1, col0, col1) in coarse cells, equal in
    size (a ragged last block would pay a whole halo for a sliver of map), row by row."""
    rows, cols = grid.cells_of(m)
    if rows < 1 or cols < 1:
        raise StoreError(f"{m.path} is smaller than one feature cell ({grid.cell_map_px:.1f} px)")
    bh = -(-rows // -(-rows // block_cells))
    bw = -(-cols // -(-cols // block_cells))
    return [(r0, min(rows, r0 + bh), c0, min(cols, c0 + bw)) for r0 in range(0, rows, bh) for c0 in range(0, cols, bw)]


def block_feature_maps(backbone: Backbone, m: DistrictMap, grid: Grid, taps: tuple[str, ...], block: Block,
                       halo_cells: int = 2) -> dict[str, np.ndarray]:
    """The features of one block of :func:`dense_blocks`, its halo cut off: {tap: (C, h, w) float16}
    (``h, w`` the block's cells times the tap's refinement of the grid)."""
    finer = _finer(grid, taps)
    r0, r1, c0, c1 = block
    rgb = grid.read(m, r0 - halo_cells, c0 - halo_cells, r1 - r0 + 2 * halo_cells, c1 - c0 + 2 * halo_cells)
    out = {}
    for t, f in backbone.multi_features(torch.from_numpy(rgb)[None], taps).items():
        n, h0 = finer[t], halo_cells * finer[t]
        out[t] = f[0].numpy()[:, h0:h0 + (r1 - r0) * n, h0:h0 + (c1 - c0) * n].astype(np.float16)
    return out


def place(maps: dict[str, np.ndarray], block: Block, feats: dict[str, np.ndarray], cells: tuple[int, int]) -> None:
    """Put one block's features (:func:`block_feature_maps`) into the whole maps ``maps`` (created
    on first use, ``cells`` = (rows, cols) of the whole map)."""
    r0, r1, c0, c1 = block
    for t, f in feats.items():
        n = f.shape[1] // (r1 - r0)
        if t not in maps:
            maps[t] = np.zeros((f.shape[0], cells[0] * n, cells[1] * n), np.float16)
        maps[t][:, r0 * n:r1 * n, c0 * n:c1 * n] = f


def _finer(grid: Grid, taps: tuple[str, ...]) -> dict[str, int]:
    finer = {}
    for t in taps:
        if t not in TAP_STRIDE or grid.cell % TAP_STRIDE[t]:
            raise StoreError(f"tap {t} does not divide the store's cell of {grid.cell} network px")
        finer[t] = grid.cell // TAP_STRIDE[t]
    return finer


def patch_features(backbone: Backbone, m: DistrictMap, grid: Grid, tap: str, cells: np.ndarray,
                   batch: int = 8, progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Feature maps (N, C, n, n) float16 of windows at upper-left ``cells``, one forward pass each
    (the paper's way)."""
    n = grid.window_cells
    out = []
    for i in range(0, len(cells), batch):
        imgs = [grid.read(m, r, q, n, n) for r, q in cells[i:i + batch]]
        out.append(backbone.features(torch.from_numpy(np.stack(imgs)), tap).numpy().astype(np.float16))
        if progress:
            progress(min(i + batch, len(cells)), len(cells))
    return np.concatenate(out) if out else np.zeros((0, 0, n, n), np.float16)


def image_features(backbone: Backbone, images: np.ndarray, tap: str) -> np.ndarray:
    """Feature maps (N, C, h, w) float32 of uint8 RGB images (N, H, W, 3) already at network size."""
    return backbone.features(torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))), tap).numpy()
