"""What a build is made of: the artefacts to make (:class:`Task`), a task cut into blocks for a
cluster (:class:`Blocks`), the context every stage maker is given (:class:`BuildContext`), and
the provider of a fetch with its mirror (:func:`mirrored`).

Shared by :mod:`catalog.build` (which makes and runs tasks) and :mod:`catalog.cluster` (which
runs them on Dask), so neither imports the other's internals: the arrows run
``tasks <- cluster <- build``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .store import DistrictCatalog


@dataclass(frozen=True)
class Blocks:
    """A task cut into ``count`` blocks: ``run(i, part)`` writes block ``i`` to the file ``part``
    (named ``NNNNN{suffix}``) and returns a small picklable result; ``merge(parts, results, out)``
    writes the artefact ``out`` from every part, in block order, and returns its projection (or None)."""

    count: int
    run: Callable[[int, Path], Any]
    merge: Callable[[list[Path], list[Any], Path], dict[str, Any] | None]
    suffix: str


@dataclass
class Task:
    """One artefact to make: ``run(path)`` writes it and returns its projection (or None)."""

    slug: str | None  # None: an artefact of the whole catalog
    key: str
    path: Path
    params: dict[str, Any]
    roles: list[str]
    run: Callable[[Path], dict[str, Any] | None]
    #: on a cluster: the task cut into blocks, planned when called
    blocks: Callable[[], Blocks] | None = None


@dataclass(frozen=True)
class BuildContext:
    """What every stage maker is given, beside the districts it builds: the opened catalog,
    whether to hash every recorded file (``verify``), the classifier's backbone when overridden,
    mirrors of provider specs (see :func:`mirrored`), and whether the stages stay quiet."""

    catalog: DistrictCatalog
    verify: bool = False
    backbone: str | None = None
    mirrors: dict[str, str] = field(default_factory=dict)
    quiet: bool = True


def mirrored(spec: str, mirror: str | None):
    """The provider of ``spec``, or its ``mirror`` (a URL template) recorded and cached as ``spec``."""
    from dataclasses import replace

    from geotiles.providers import resolve_provider

    return replace(resolve_provider(mirror), cache_name=spec) if mirror else resolve_provider(spec)
