"""Flights over a catalog: its query maps to render frames from, and its stores and classifier
to track them with (:mod:`localize.flight`, :mod:`localize.track`)."""

from __future__ import annotations

from pathlib import Path

from geotiles.maps import DistrictMap

from .build import INDEX_PARAMS
from .errors import CatalogError
from .store import DistrictCatalog

#: The catalog artefact holding each district's feature store.
STORE_KEY = f"store-{INDEX_PARAMS['tap']}"


class MissingArtefact(CatalogError, FileNotFoundError):
    """A catalog lacks what a command needs (the message says which build stage makes it)."""


def query_maps(cat: DistrictCatalog) -> dict[str, DistrictMap]:
    """Every district's query map, opened (the caller closes them)."""
    maps = {}
    for d in cat.districts():
        art = d.artefacts.get("query-map")
        if art is not None and art.path.is_file():
            maps[d.slug] = DistrictMap(art.path)
    if not maps:
        raise MissingArtefact(f"{cat.root} holds no query maps: run dus build -c {cat.root} --stage fetch")
    return maps


def store_paths(cat: DistrictCatalog) -> dict[str, Path]:
    """Every district's feature store (index stage)."""
    out = {d.slug: d.artefacts[STORE_KEY].path for d in cat.districts()
           if STORE_KEY in d.artefacts and d.artefacts[STORE_KEY].path.is_file()}
    if not out:
        raise MissingArtefact(f"{cat.root} holds no feature stores: run dus build -c {cat.root} --stage index")
    return out


def reference_maps(cat: DistrictCatalog) -> dict[str, Path]:
    """Every district's reference map file; one recorded but gone is a :class:`MissingArtefact`."""
    out = {}
    for d in cat.districts():
        art = d.artefacts.get("reference-map")
        if art is None:
            continue
        if not art.path.is_file():
            raise MissingArtefact(f"{d.slug}'s reference map {art.path} is gone: rebuild it (dus build -c {cat.root} "
                                  "--stage fetch) or add the district again")
        out[d.slug] = art.path
    return out


def classifier_path(cat: DistrictCatalog) -> Path | None:
    """The catalog's district classifier, if built."""
    art = cat.city_artefacts().get("classifier")
    return art.path if art is not None and art.path.is_file() else None
