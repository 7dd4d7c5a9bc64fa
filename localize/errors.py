"""Typed errors of the localization stages (one line and exit code 2 on the CLI).

:class:`LocalizeError` roots them under the project's :class:`geotiles.errors.DusError`.
"""

from __future__ import annotations

from geotiles.errors import DusError


class LocalizeError(DusError):
    """Base class of :mod:`localize`'s errors."""


class UnknownBackbone(LocalizeError, ValueError):
    """A backbone, tap or layer name that no backbone knows."""


class WeightsNotFound(LocalizeError, FileNotFoundError):
    """No usable pretrained weights; the message says how to get them."""


class PreprocessingMismatch(LocalizeError, ValueError):
    """Features or a model made with another backbone, weights or preprocessing."""


class ModelError(LocalizeError, ValueError):
    """A model file that is missing, corrupt, or not a district classifier."""


class StoreError(LocalizeError, OSError):
    """A feature store that is missing, corrupt, truncated, or not a feature store."""


class QueryError(LocalizeError, ValueError):
    """A query image that cannot be localized as given (unreadable, too small, no scale)."""


class FlightError(LocalizeError, ValueError):
    """A flight that cannot be flown or tracked as given (bad path, camera, or flight folder)."""


class MissingRole(UnknownBackbone):
    """A backbone without a role a stage needs (the refinement's maps); the message names the role."""


class IncompleteBatch(QueryError):
    """Some images of a batch could not be localized; the others were, and each failure's reason is recorded."""


class EmptyEvaluation(QueryError):
    """An evaluation in which no query could be evaluated (every window refused); the message says why."""


class FootageError(FlightError):
    """Footage that cannot be read as given: a video that is corrupt or not a video, telemetry
    whose times do not match its frames, a live source that cannot be opened."""


class OffNadir(QueryError):
    """A frame whose camera looks too far off nadir to be warped to a nadir view (the message
    gives the angle and the limit)."""


class RuntimeUnavailable(LocalizeError, ValueError):
    """A backbone runtime or precision that is unknown, not installed, or not for this device."""


class LinkError(LocalizeError, OSError):
    """A MAVLink or NMEA link that cannot be opened, or that failed while sending."""
