"""How the project writes GeoTIFF district maps: tiled RGB, an internal mask, a compression choice."""

from __future__ import annotations

from typing import Any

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
#: one mask block's offset moved), and a map must be the same byte for byte however often it is
#: rebuilt (the kill tests compare them).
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
