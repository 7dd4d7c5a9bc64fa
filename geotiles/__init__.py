"""geotiles: provider tiles to georeferenced GeoTIFF district maps, and windowed patch datasets.

Public API: :func:`fetch` (tiles to GeoTIFF), :func:`resolve_provider`, :class:`DistrictMap`
(the one reader of district maps), the window samplers, :func:`write_patches` and
:class:`PatchDataset` (imported lazily: it needs PyTorch only when it makes tensors).
"""

from __future__ import annotations

__version__ = "0.1.0"

from .errors import (  # noqa: E402
    DusError,
    GeotilesError,
    InvalidBBox,
    InvalidGeometry,
    InvalidParameter,
    InvalidZoom,
    OutputError,
    PatchFileError,
    ProviderError,
    ProviderUnreachable,
    RasterError,
    TooManyTiles,
)
from .providers import PRESETS, Provider, resolve_provider  # noqa: E402

_LAZY = {
    "fetch": "ingest", "FetchSummary": "ingest", "resample_map": "ingest",
    "write_patches": "patches", "PatchSummary": "patches",
    "PatchDataset": "dataset",
    "DistrictMap": "maps",
    "GridSampler": "samplers", "JitteredSampler": "samplers", "BalancedSampler": "samplers",
    "RandomSampler": "samplers",
}


def __getattr__(name: str):
    # Heavy parts are imported on first use, so `import geotiles` stays cheap.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(name)


__all__ = [
    "PRESETS",
    "DusError",
    "GeotilesError",
    "InvalidBBox",
    "InvalidGeometry",
    "InvalidParameter",
    "InvalidZoom",
    "OutputError",
    "PatchFileError",
    "Provider",
    "ProviderError",
    "ProviderUnreachable",
    "RasterError",
    "TooManyTiles",
    "__version__",
    "resolve_provider",
    *_LAZY,
]
