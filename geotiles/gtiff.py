"""How the project writes GeoTIFF district maps: tiled RGB, an internal mask, a compression choice."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import InvalidParameter

#: GeoTIFF compression choices. DEFLATE level 1 with the horizontal predictor writes about six
#: times faster than level 6 for a quarter more bytes; JPEG (YCbCr) is the smallest, lossy.
COMPRESSIONS: dict[str, dict[str, Any]] = {
    "deflate": {"compress": "deflate", "predictor": 2, "zlevel": 1},
    "deflate9": {"compress": "deflate", "predictor": 2, "zlevel": 9},
    "zstd": {"compress": "zstd", "predictor": 2, "zstd_level": 3},
    "jpeg": {"compress": "jpeg", "photometric": "ycbcr", "jpeg_quality": 90},
    "none": {"compress": "none"},
}
#: Compression threads of every map written (a GTiff creation option, so GDAL_NUM_THREADS cannot
#: override it): with ALL_CPUS the internal mask's blocks were laid out in the file in an order
#: that changed from run to run (1 build in 12 of two 512 px districts: the same pixels and mask,
#: one mask block's offset moved). With one thread it still happens now and then under load (see
#: :class:`BlockRowWriter`): a rebuilt map is the same map, not always the same bytes.
WRITE_THREADS = "1"
#: GDAL settings for writing: masks go inside the GeoTIFF, not in a .msk side file.
WRITE_ENV = {"GDAL_TIFF_INTERNAL_MASK": True, "GDAL_CACHEMAX": 256}


def check_compression(compress: str) -> str:
    """Return ``compress`` if it names one of :data:`COMPRESSIONS`, else raise InvalidParameter."""
    if compress not in COMPRESSIONS:
        raise InvalidParameter(f"unknown compression {compress!r}: use one of {', '.join(COMPRESSIONS)}")
    return compress


def rgb_profile(width: int, height: int, crs: Any, transform: Any, compress: str = "deflate") -> dict[str, Any]:
    """The creation profile of a tiled, 3-band uint8 district map (compressed in
    :data:`WRITE_THREADS`)."""
    return {
        "driver": "GTiff",
        "width": width,
        "height": height,
        "count": 3,
        "dtype": "uint8",
        "crs": crs,
        "transform": transform,
        "tiled": True,
        "blockxsize": 256,
        "blockysize": 256,
        "photometric": "RGB",
        "BIGTIFF": "IF_SAFER",
        "NUM_THREADS": WRITE_THREADS,
        **COMPRESSIONS[check_compression(compress)],
    }


def cog_options(compress: str) -> dict[str, str]:
    """GDAL COG driver options matching a :data:`COMPRESSIONS` choice."""
    if compress == "jpeg":
        return {"COMPRESS": "JPEG", "QUALITY": "90"}
    return {"COMPRESS": "DEFLATE" if compress.startswith("deflate") else compress.upper(), "PREDICTOR": "2"}


class BlockRowWriter:
    """Writes a new tiled RGB GeoTIFF (``dst``, opened for writing) and its mask a row of blocks at a
    time, from pieces put in any order within a row: each row is written whole, once, top to bottom.

    GDAL writes a block to the file when it leaves its cache; a write that covers part of a block
    had it written, read back and written again at the file's end once the rest came: a mosaic of
    provider tiles offset from the blocks so left half a district map as dead space. (Where among
    the pixels' blocks GDAL puts the mask's still varies now and then from run to run: the same
    pixels and mask, other bytes.) Holds at most the rows that the pieces put so far reach: (3 + 1)
    bytes a pixel of the map's width, times the block height, a row.
    """

    def __init__(self, dst: Any) -> None:
        self.dst = dst
        self.block = int(dst.block_shapes[0][0])
        self.rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _row(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k not in self.rows:
            h = min(self.block, self.dst.height - k * self.block)
            self.rows[k] = (np.zeros((3, h, self.dst.width), np.uint8), np.zeros((h, self.dst.width), np.uint8))
        return self.rows[k]

    def put(self, rgb: np.ndarray, mask: np.ndarray, row: int, col: int) -> None:
        """Pixels (3, h, w) uint8 and their mask (h, w) uint8 (0 or 255) with their upper-left at
        (``row``, ``col``) of the map, written with their row of blocks."""
        h, w = mask.shape
        b = self.block
        for k in range(row // b, (row + h - 1) // b + 1):
            data, valid = self._row(k)
            a0, a1 = max(row, k * b), min(row + h, k * b + data.shape[1])
            data[:, a0 - k * b:a1 - k * b, col:col + w] = rgb[:, a0 - row:a1 - row]
            valid[a0 - k * b:a1 - k * b, col:col + w] = mask[a0 - row:a1 - row]

    def write_above(self, row: int) -> None:
        """Write every held row of blocks that lies wholly above map row ``row`` (nothing more will
        be put there)."""
        from rasterio.windows import Window

        for k in sorted(self.rows):
            data, valid = self.rows[k]
            if k * self.block + data.shape[1] > row:
                break
            window = Window(0, k * self.block, self.dst.width, data.shape[1])
            self.dst.write(data, window=window)
            self.dst.write_mask(valid, window=window)
            del self.rows[k]

    def close(self) -> None:
        """Write the rows still held."""
        self.write_above(self.dst.height)
