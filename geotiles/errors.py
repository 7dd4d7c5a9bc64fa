"""Typed errors: the project's root :class:`DusError`, and those of the tile and raster stages.

Every error the project raises on purpose inherits :class:`DusError` and, where one
fits, a builtin (``ValueError``, ``OSError``), as rasterio's errors do, so callers may
catch either. :mod:`localize` and :mod:`catalog` root their own errors here too
(``LocalizeError``, ``CatalogError``); the ``dus`` command line turns any ``DusError``
into one line on stderr and exit code 2.
"""

from __future__ import annotations


class DusError(Exception):
    """Base class of every error raised on purpose by this project (any package)."""


class GeotilesError(DusError):
    """Base class of :mod:`geotiles`' errors."""


class InvalidBBox(GeotilesError, ValueError):
    """A bounding box that is inverted, empty or beyond Web Mercator's latitudes."""


class InvalidZoom(GeotilesError, ValueError):
    """A zoom level outside 0-23, or a resolution no zoom can give."""


class InvalidGeometry(GeotilesError, ValueError):
    """A GeoJSON area that is not a valid RFC 7946 (Multi)Polygon."""


class ProviderError(GeotilesError, ValueError):
    """An unknown provider preset or a URL template that cannot address tiles."""


class ProviderUnreachable(GeotilesError, OSError):
    """The tile server could not be reached at all (connection refused, DNS, time-out)."""


class TooManyTiles(GeotilesError, ValueError):
    """A request for more tiles than ``max_tiles`` allows."""


class OutputError(GeotilesError, OSError):
    """An output path that cannot be written (missing folder, existing file)."""


class RasterError(GeotilesError, ValueError):
    """A raster that is unreadable, corrupt, or lacks georeferencing."""


class PatchFileError(GeotilesError, OSError):
    """A patch file (HDF5) that is missing, corrupt, or not a patch file."""


class InvalidParameter(GeotilesError, ValueError):
    """A parameter out of range or of an unknown kind (window, stride, split, compression...)."""
