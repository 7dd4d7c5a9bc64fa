"""Typed errors of the catalog and pipeline stages (one line and exit code 2 on the CLI).

:class:`CatalogError` roots them under the project's :class:`geotiles.errors.DusError`.
"""

from __future__ import annotations

from geotiles.errors import DusError


class CatalogError(DusError):
    """Base class of the catalog's errors."""


class CatalogNotFound(CatalogError, FileNotFoundError):
    """No catalog at the given folder (``dus catalog init DIR --preset ...`` makes one)."""


class CatalogExists(CatalogError, FileExistsError):
    """A catalog already exists where a new one was asked for."""


class UnknownPreset(CatalogError, ValueError):
    """A preset name that is not known."""


class UnknownStage(CatalogError, ValueError):
    """A build stage name that is not known."""


class NothingToBuild(CatalogError, FileNotFoundError):
    """A stage asked for whose inputs are not built yet; the message says what to build first."""


class InvalidSlug(CatalogError, ValueError):
    """A district slug that is not lowercase letters, digits and dashes."""


class DistrictNotFound(CatalogError, KeyError):
    """No district with that slug in the catalog."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class CorruptCatalog(CatalogError, ValueError):
    """A catalog file that is not valid JSON or not a STAC document."""


class ClusterError(CatalogError, ConnectionError):
    """No Dask cluster at the given address, or dask.distributed not installed."""


class ViewError(CatalogError, ValueError):
    """A result ``dus view`` cannot show: not a file the project writes, nothing in it, or
    positions off the catalog's districts."""


class AddressInUse(CatalogError, OSError):
    """The live map's port is taken (or the address cannot be bound)."""
