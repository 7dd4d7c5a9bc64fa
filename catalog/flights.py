"""Flights over a catalog: its query maps to render frames from, and its stores and classifier
to track them with (:mod:`localize.flight`, :mod:`localize.track`)."""

from __future__ import annotations

import math
from pathlib import Path

from geotiles.maps import DistrictMap

from .build import store_keys
from .errors import CatalogError
from .store import DistrictCatalog


class MissingArtefact(CatalogError, FileNotFoundError):
    """A catalog lacks what a command needs (the message says which build stage makes it)."""


class FootprintTooSmall(CatalogError, ValueError):
    """A flight's frames cover less ground than any of the catalog's store windows."""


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


def store_paths(cat: DistrictCatalog) -> dict[str, list[Path]]:
    """Every district's feature stores (index stage), largest window first."""
    out = {}
    for d in cat.districts():
        paths = [d.artefacts[k].path for k in store_keys(d) if k in d.artefacts and d.artefacts[k].path.is_file()]
        if paths:
            out[d.slug] = paths
    if not out:
        raise MissingArtefact(f"{cat.root} holds no feature stores: run dus build -c {cat.root} --stage index")
    return out


def store_windows(cat: DistrictCatalog) -> dict[str, list[tuple[float, Path]]]:
    """Every district's stores as (window's ground size in m, path), largest first."""
    from localize.featurestore import FeatureStore

    out = {}
    for slug, paths in store_paths(cat).items():
        sized = []
        for p in paths:
            with FeatureStore(p) as s:
                sized.append((float(s.grid.window_px * s.gsd_m), p))
        out[slug] = sorted(sized, key=lambda x: -x[0])
    return out


def choose_stores(windows: dict[str, list[tuple[float, Path]]], footprint_m: float) -> list[Path]:
    """Each district's store for frames covering ``footprint_m`` ground metres across: the largest
    window that fits inside a frame at any heading, else the largest that fits north-up (frames
    at headings it does not fit are not searched). :class:`FootprintTooSmall` where no district
    has one."""
    chosen = []
    for sized in windows.values():
        fits = [p for w, p in sized if w * math.sqrt(2) <= footprint_m] or [p for w, p in sized if w <= footprint_m]
        if fits:
            chosen.append(fits[0])
    if not chosen:
        smallest = min(w for sized in windows.values() for w, _ in sized)
        raise FootprintTooSmall(
            f"the frames cover {footprint_m:.0f} m across, the catalog's smallest store window {smallest:.0f} m: add "
            f"the district with --window-m {0.95 * footprint_m / math.sqrt(2):.0f} (a window inside the frame at any "
            "heading) and build it again")
    return chosen


class FlightLocators:
    """A :class:`~localize.locate.Locator` for each frame's footprint (``locators(footprint_m)``):
    each district's store as :func:`choose_stores` picks it from ``windows``
    (:func:`store_windows`), one locator per distinct choice, all with ``backbone``,
    ``classifier`` and the locator ``options``. A footprint no store fits is a
    :class:`~localize.errors.QueryError` saying why (the tracker skips that frame's search)."""

    def __init__(self, windows: dict[str, list[tuple[float, Path]]], backbone, classifier=None, **options) -> None:
        self.windows = windows
        self.backbone, self.classifier, self.options = backbone, classifier, options
        self._locators: dict[tuple[Path, ...], object] = {}

    def __call__(self, footprint_m: float):
        from localize.errors import QueryError
        from localize.featurestore import FeatureStore
        from localize.locate import Locator

        try:
            paths = tuple(choose_stores(self.windows, footprint_m))
        except FootprintTooSmall as exc:
            raise QueryError(str(exc)) from None
        if paths not in self._locators:
            self._locators[paths] = Locator([FeatureStore(p) for p in paths], self.backbone, self.classifier,
                                            **self.options)
        return self._locators[paths]

    def close(self) -> None:
        for loc in self._locators.values():
            loc.close()
        self._locators = {}

    def __enter__(self) -> FlightLocators:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
