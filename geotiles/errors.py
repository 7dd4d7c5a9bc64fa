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


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message, or its type's name (for error texts)."""
    for line in str(exc).splitlines():
        if line.strip():
            return line.strip()
    return type(exc).__name__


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


class ServerError(GeotilesError, OSError):
    """A tile server that cannot listen where it was asked to (port in use, unknown host)."""


class TilesFailed(GeotilesError, OSError):
    """Tiles that kept failing after the retries (more than the caller accepts as gaps)."""


class TooManyTiles(GeotilesError, ValueError):
    """A request for more tiles than ``max_tiles`` allows."""


class OutputError(GeotilesError, OSError):
    """An output path that cannot be written (missing folder, existing file)."""


class NoSpace(OutputError):
    """The disk is (or would be) full: nothing was written; the message says where and how much."""


class RasterError(GeotilesError, ValueError):
    """A raster that is unreadable, corrupt, or lacks georeferencing."""


class PatchFileError(GeotilesError, OSError):
    """A patch file (HDF5) that is missing, corrupt, or not a patch file."""


class InvalidParameter(GeotilesError, ValueError):
    """A parameter out of range or of an unknown kind (window, stride, split, compression...)."""
