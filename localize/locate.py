"""Localizing a downward image: district, then neighbourhood, then (optionally) metres.

1. The district classifier (optional) picks the district, or the two best when unsure.
2. The query is resampled from its ground sampling distance to the map's, turned north-up
   and cut to the store's window at every *pose* to try (:func:`localize.views.search_poses`:
   the given heading, headings within a tolerance, or the whole circle; and scales within a
   GSD tolerance).
3. Each chosen district's store is searched (:class:`localize.search.DistrictSearch`:
   retrieval, structure candidates, refinement, residuals, the fine stage) and the candidates
   of every district are ranked together: by support when refined, else by retrieval score.

:class:`Locator` holds the stores, the backbone, the classifier and one frozen
:class:`~localize.search.SearchOptions`; it adds the positions' GeoJSON and errors in metres.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from geotiles.geodesy import geodesic_m, point_feature
from geotiles.maps import DistrictMap

from .backbones import Backbone
from .errors import StoreError
from .featurestore import FeatureStore
from .queries import QueryImage
from .search import (
    INLAND_CELLS,
    Candidate,
    DistrictSearch,
    SearchOptions,
    check_searchable,
    distinct_places,
    upper_left,
    window_inland,
    window_inside,
)
from .views import Pose, search_poses


class Locator:
    """Localizes query images against district feature stores.

    Parameters
    ----------
    stores:
        One opened :class:`FeatureStore` per district.
    backbone:
        The stores' backbone (checked against each store).
    classifier:
        A :class:`~localize.classifier.DistrictClassifier` choosing the district; without it,
        every store is searched.
    options:
        How each district is searched (:class:`~localize.search.SearchOptions`); keywords
        (``top_k=``, ``refine=``, ``fine_scale=`` ...) override its fields.
    """

    def __init__(self, stores: list[FeatureStore], backbone: Backbone, classifier=None, *,
                 options: SearchOptions | None = None, **overrides) -> None:
        self.options = dataclasses.replace(options or SearchOptions(), **overrides)
        if not stores:
            raise StoreError("no feature store given")
        for s in stores:
            check_searchable(s, backbone, self.options)
        self.stores = {s.district: s for s in stores}
        self.backbone, self.classifier = backbone, classifier
        #: the classifier's own backbone (None without a classifier)
        self.classifier_backbone = classifier.backbone() if classifier is not None else None
        self._maps: dict[str, DistrictMap | None] = {}

    @property
    def refine(self) -> bool:
        return self.options.refine

    def reference_map(self, store: FeatureStore) -> DistrictMap | None:
        """The store's district map, opened once, for the fine stage: at the absolute path the store
        recorded, else (the map and store moved together) the file of that name beside the store;
        None if neither is there (the fine stage is then skipped)."""
        if store.district not in self._maps:
            recorded = Path(store.meta.map)
            found = next((p for p in (recorded, store.path.parent / recorded.name) if p.is_file()), None)
            self._maps[store.district] = DistrictMap(found) if found else None
        return self._maps[store.district]

    def search(self, store: FeatureStore, image: np.ndarray, gsd_m: float, poses: list[Pose],
               probability: float | None = None, options: SearchOptions | None = None,
               shared: dict | None = None) -> DistrictSearch:
        """The search of one query in one district's store, with this locator's maps and options
        (or ``options`` for this search); ``shared``: see :class:`~localize.search.DistrictSearch`."""
        o = options or self.options
        return DistrictSearch(store, self.backbone, image, gsd_m, poses, o, probability=probability,
                              reference_map=self.reference_map(store) if o.fine else None, shared=shared)

    def close(self) -> None:
        for m in self._maps.values():
            if m is not None:
                m.close()
        self._maps = {}

    def __enter__(self) -> Locator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def districts_for(self, image: np.ndarray, gsd_m: float,
                      heading_deg: float | None = None) -> list[tuple[str, float | None]]:
        """The districts to search: the classifier's best for the image's north-up view
        (:meth:`~localize.classifier.DistrictClassifier.predict_view`; two when its best is under
        ``unsure``)."""
        if self.classifier is None:
            return [(d, None) for d in self.stores]
        p = self.classifier.predict_view(image, gsd_m, heading_deg, self.classifier_backbone)
        order = [int(k) for k in np.argsort(-p) if self.classifier.classes[int(k)] in self.stores]
        if not order:
            raise StoreError(f"no store for any district the model knows ({self.classifier.classes})")
        keep = order[:1] if p[order[0]] >= self.options.unsure else order[:2]
        return [(self.classifier.classes[k], float(p[k])) for k in keep]

    def locate(self, image: np.ndarray, gsd_m: float, heading_deg: float | None = None, *,
               heading_tolerance_deg: float = 0.0, scale_tolerance: float = 0.0,
               districts: list[str] | None = None, fine_scale: float | None = None,
               shared: dict | None = None) -> list[Candidate]:
        """Candidates for one query image (H, W, 3) uint8, best first.

        ``heading_deg`` is where the image's top points (None: unknown, the whole circle is
        searched), known within ``heading_tolerance_deg``; ``gsd_m`` is known within the
        fraction ``scale_tolerance``. ``districts`` are searched when given, else those
        :meth:`districts_for` picks. ``fine_scale``: the fine stage's scale for this query
        (:class:`~localize.search.SearchOptions`) [default: the locator's]. The districts share the
        query's network maps (one pass for all whose windows span the same ground); ``shared``
        keeps them across calls for the same image (a dict, new for each image).
        """
        poses = search_poses(heading_deg, heading_tolerance_deg, scale_tolerance)
        opts = self.options if fine_scale is None else dataclasses.replace(self.options, fine_scale=fine_scale)
        found: list[Candidate] = []
        shared = {} if shared is None else shared
        chosen = ([(d, None) for d in districts] if districts is not None
                  else self.districts_for(image, gsd_m, heading_deg))
        for district, prob in chosen:
            found += self.search(self.stores[district], image, gsd_m, poses, prob, opts, shared).run()
        if self.options.refine:
            found.sort(key=lambda c: (c.refined, c.support if c.support is not None else -np.inf), reverse=True)
            found = self.one_per_place(found)
        else:
            found.sort(key=lambda c: -c.score)
        for r, c in enumerate(found):
            c.rank = r + 1
        return found

    def covering(self, lon: float, lat: float) -> str | None:
        """The district whose reference cells hold a whole window about (lon, lat), if any
        (a window straddling two maps without halos lies in neither store); of two, the one
        (lon, lat) lies in (:meth:`~localize.featurestore.FeatureStore.owns`)."""
        found = [name for name, st in self.stores.items()
                 if st.reference is not None and window_inside(st, *upper_left(st, lon, lat))]
        return next((n for n in found if self.stores[n].owns(lon, lat)), found[0] if found else None)

    def district_of(self, lon: float, lat: float) -> str | None:
        """The district (lon, lat) lies in (:meth:`~localize.featurestore.FeatureStore.owns`: its
        own map, not a halo of its neighbours' pixels), None outside every one. A candidate's
        ``district`` names the store that found it, which on a halo map may be a neighbour's."""
        return next((name for name, st in self.stores.items() if st.owns(lon, lat)), None)

    def apart_m(self, district: str) -> float:
        """Ground metres below which two answers in ``district``'s store are one place (the
        search's ``nms_px``, three store strides by default)."""
        st = self.stores[district]
        return (self.options.nms_px if self.options.nms_px is not None else 3 * st.meta.stride_px) * st.gsd_m

    def one_per_place(self, cands: list[Candidate]) -> list[Candidate]:
        """:func:`~localize.search.distinct_places` across stores: a refined candidate within
        :meth:`apart_m` of a better-supported one of another district is dropped (stores on halo
        maps, :mod:`geotiles.halo`, both hold the places by their common border; one store's own
        are thinned by its search). Order kept."""
        return distinct_places(cands, lambda c, k: c.district != k.district and geodesic_m(
            c.lon, c.lat, k.lon, k.lat) < max(self.apart_m(c.district), self.apart_m(k.district)))

    def district_for(self, c: Candidate) -> str:
        """The district a candidate lies in (:meth:`district_of`), else its store's."""
        return self.district_of(c.lon, c.lat) or c.district

    def inland(self, c: Candidate, cells: int = INLAND_CELLS) -> bool:
        """Whether the candidate's window could move ``cells`` refinement cells any way and still
        lie on its map: an answer on the edge of where windows fit may be the best of what the
        map holds for a place beyond it."""
        return window_inland(self.stores[c.district], c.col, c.row, cells)

    def near(self, image: np.ndarray, gsd_m: float, heading_deg: float, district: str, lon: float, lat: float,
             radius_m: float) -> Candidate | None:
        """A tracked query: :meth:`localize.search.DistrictSearch.near` in ``district`` at one pose
        (``heading_deg``, ``gsd_m``) within ``radius_m`` of (lon, lat)."""
        return self.search(self.stores[district], image, gsd_m, [Pose(float(heading_deg) % 360.0)]).near(
            lon, lat, radius_m)

    def footprint(self, c: Candidate) -> dict:
        """The candidate's ground polygon (lon/lat)."""
        s = self.stores[c.district]
        return s.georef.footprint(c.col, c.row, s.grid.window_px, c.heading_deg)

    def upper_left_error_m(self, c: Candidate, query: QueryImage) -> float:
        """The paper's error: metres between the true and the predicted upper-left corner of the
        store's window (the centred part of a north-up georeferenced query that the window covers)."""
        s = self.stores[c.district]
        tlon, tlat = query.centred_upper_left_lonlat(s.grid.window_px * s.gsd_m)
        plon, plat = s.georef.lonlat(c.col, c.row)
        return float(geodesic_m(tlon, tlat, plon, plat))

    def position(self, c: Candidate, query: QueryImage, **extra) -> dict:
        """A GeoJSON Point feature of the candidate, with the query's truth and errors in metres
        (geodesic) when it is georeferenced, and ``extra`` properties. Its ``district`` is the
        one it lies in (:meth:`district_of`), ``store`` the district whose store found it."""
        props = {**c.to_dict(), "district": self.district_for(c), "store": c.district,
                 "gsd_m": query.gsd_m, "gsd_estimate_m": query.gsd_m * c.scale, **extra}
        if query.georeferenced:
            tlon, tlat = query.centre_lonlat()
            props.update(true_lon=tlon, true_lat=tlat, error_m=float(geodesic_m(tlon, tlat, c.lon, c.lat)))
            t = query.georef.transform
            if abs(t.b) < 1e-9 * abs(t.a) and abs(t.d) < 1e-9 * abs(t.e):  # a north-up image: the paper's error
                props["upper_left_error_m"] = self.upper_left_error_m(c, query)
        return point_feature(c.lon, c.lat, props)
