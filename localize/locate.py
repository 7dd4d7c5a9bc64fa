"""Localizing a downward image: district, then neighbourhood, then (optionally) metres.

1. The district classifier (optional) picks the district, or the two best when unsure.
2. The query is resampled from its ground sampling distance to the map's, cut to the
   store's window, turned north-up (``heading``) or tried at four headings, and its
   descriptor is searched in the district's feature store.
3. ``refine``: each of the top-k candidates is registered against the reference map
   (:mod:`localize.refine`); the best-supported one wins.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from geotiles.geodesy import geodesic_m, point_feature
from geotiles.maps import DistrictMap

from .backbones import Backbone
from .errors import QueryError, StoreError
from .featurestore import FeatureStore
from .queries import QueryImage
from .refine import REFINE_STRIDE, REFINE_TAP, query_map, refine

#: The fine registration runs at this multiple of the store's network scale, on this central
#: share of the query.
FINE = 2
FINE_CENTRE = 0.6


@dataclass
class Candidate:
    """One predicted position of a query."""

    district: str
    x: float  # window centre, map CRS
    y: float
    lon: float
    lat: float
    col: float  # window upper-left, map pixels
    row: float
    heading_deg: float
    score: float
    rank: int
    refined: bool
    refine_score: float | None = None
    district_probability: float | None = None
    retrieved_lon: float | None = None  # the retrieval's own answer, before refinement
    retrieved_lat: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def to_network(image: np.ndarray, gsd_m: float, store: FeatureStore, heading_deg: float | None,
               size: int | None = None) -> np.ndarray:
    """The query (H, W, 3) uint8 as the store's network input: resampled to the map's ground
    resolution, north-up if the heading is known, centre window of ``window_px`` map px,
    resized to ``size`` px (default: the store's input size)."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise QueryError(f"query images must be RGB (H, W, 3), got shape {image.shape}")
    if not gsd_m > 0:
        raise QueryError(f"ground sampling distance must be > 0 m, got {gsd_m}")
    g = store.grid
    map_gsd_m = float(store.meta["ground_m_per_px"])
    h, w = image.shape[:2]
    if heading_deg:
        # the image's up points to heading_deg: turn it clockwise by that angle to put north up
        m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), -heading_deg, 1.0)  # cv2: + is anticlockwise
        image = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        # only the inscribed square is real imagery at any angle
        a = math.radians(heading_deg % 90)
        keep = int(min(h, w) / (math.cos(a) + math.sin(a)))
        image = image[(h - keep) // 2:(h - keep) // 2 + keep, (w - keep) // 2:(w - keep) // 2 + keep]
        h, w = image.shape[:2]
    side_m = min(h, w) * gsd_m
    need_m = g.window_px * map_gsd_m
    if side_m < 0.97 * need_m:
        raise QueryError(f"the query covers {side_m:.0f} m, the store's windows {need_m:.0f} m: "
                         "use a store built with a smaller --window, or a wider image")
    crop = int(round(need_m / gsd_m))
    r0, c0 = (h - min(crop, h)) // 2, (w - min(crop, w)) // 2
    image = image[r0:r0 + crop, c0:c0 + crop]
    size = size or g.input_px
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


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
    """

    def __init__(self, stores: list[FeatureStore], backbone: Backbone, classifier=None, *, top_k: int = 5,
                 refine: bool = False, unsure: float = 0.6, margin_px: float | None = None) -> None:
        if not stores:
            raise StoreError("no feature store given")
        if refine and REFINE_TAP not in backbone.taps:
            raise QueryError(f"refinement correlates VGG16 {REFINE_TAP} maps: use --backbone vgg16 stores")
        for s in stores:
            s.check_backbone(backbone)
        self.stores = {s.district: s for s in stores}
        self.backbone, self.classifier = backbone, classifier
        self.top_k, self.refine, self.unsure, self.margin_px = top_k, refine, unsure, margin_px
        self._maps: dict[str, DistrictMap] = {}
        self._cls_backbone = classifier.backbone() if classifier is not None else None

    def close(self) -> None:
        for ds in self._maps.values():
            ds.close()
        self._maps = {}

    def __enter__(self) -> Locator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def districts_for(self, image: np.ndarray) -> list[tuple[str, float | None]]:
        """The districts to search: the classifier's best (two when its best is under ``unsure``)."""
        if self.classifier is None:
            return [(d, None) for d in self.stores]
        p = self.classifier.predict_image(image, self._cls_backbone)
        order = [int(k) for k in np.argsort(-p) if self.classifier.classes[int(k)] in self.stores]
        if not order:
            raise StoreError(f"no store for any district the model knows ({self.classifier.classes})")
        keep = order[:1] if p[order[0]] >= self.unsure else order[:2]
        return [(self.classifier.classes[k], float(p[k])) for k in keep]

    def _map(self, store: FeatureStore) -> DistrictMap:
        if store.district not in self._maps:
            path = Path(store.meta["map"])
            if not path.is_file():
                raise StoreError(f"refinement needs the store's reference map {path}, which is gone")
            self._maps[store.district] = DistrictMap(path)
        return self._maps[store.district]

    def locate(self, image: np.ndarray, gsd_m: float, heading_deg: float | None = None) -> list[Candidate]:
        """Candidates for one query image (H, W, 3) uint8, best first."""
        found: list[Candidate] = []
        tap = None
        for district, prob in self.districts_for(image):
            store = self.stores[district]
            tap = store.meta["tap"]
            x = to_network(image, gsd_m, store, heading_deg)
            turns = [0] if heading_deg is not None else [0, 1, 2, 3]
            views = np.stack([np.rot90(x, -k) for k in turns])  # k quarter turns clockwise
            maps = self.backbone.features(_tensor(views), tap).numpy()
            idx, score = store.search(store.encode(maps), self.top_k)
            ul = {}
            for t, k in enumerate(turns):
                for i, s in zip(idx[t], score[t]):
                    if i not in ul or s > ul[i][0]:
                        ul[int(i)] = (float(s), (heading_deg or 0.0) + 90.0 * k, views[t])
            best = sorted(ul.items(), key=lambda kv: -kv[1][0])[: self.top_k]
            cands = []
            for i, (s, hd, view) in best:
                (col, row), = store.upper_left_px(i)
                cands.append(Candidate(district, float(store.x[i]), float(store.y[i]), float(store.lon[i]),
                                       float(store.lat[i]), float(col), float(row), hd % 360, s, 0, False,
                                       district_probability=prob, retrieved_lon=float(store.lon[i]),
                                       retrieved_lat=float(store.lat[i])))
            if self.refine:
                self._refine(store, cands, image, gsd_m, heading_deg)
            found += cands
        key = (lambda c: -c.refine_score) if self.refine else (lambda c: -c.score)
        found.sort(key=key)
        for r, c in enumerate(found):
            c.rank = r + 1
        return found

    def _refine(self, store: FeatureStore, cands: list[Candidate], image: np.ndarray, gsd_m: float,
                heading_deg: float | None) -> None:
        """Coarse registration of every candidate at the store's scale (its support ranks them),
        then a fine one of the best at ``FINE`` times that scale, two coarse cells around it,
        with the central ``FINE_CENTRE`` of the query (a quarter of the cost of all of it)."""
        g = store.grid
        margin = self.margin_px if self.margin_px is not None else max(1.5 * float(store.meta["stride_px"]),
                                                                       0.1 * g.window_px)
        ref = self._map(store)
        qmaps: dict[tuple[float, bool], torch.Tensor] = {}
        size = FINE * g.input_px
        inner = int(FINE_CENTRE * size) // REFINE_STRIDE * REFINE_STRIDE
        off = (size - inner) // 2  # network px of the fine query's crop inside the window

        def qmap(hd: float, fine: bool) -> torch.Tensor:
            if (hd, fine) not in qmaps:
                x = to_network(image, gsd_m, store, heading_deg, size=size if fine else None)
                x = np.rot90(x, -int(round(((hd - (heading_deg or 0.0)) % 360) / 90)))
                if fine:
                    x = x[off:off + inner, off:off + inner]
                qmaps[(hd, fine)] = query_map(self.backbone, np.ascontiguousarray(x))
            return qmaps[(hd, fine)]

        for c in cands:
            r = refine(self.backbone, ref, qmap(c.heading_deg, False), c.col, c.row, g.scale, margin)
            self._move(store, c, r.col, r.row)
            c.refine_score, c.refined = r.score, True
        best = max(cands, key=lambda c: c.refine_score)
        d = off / (FINE * g.scale)  # the same offset in map px
        r = refine(self.backbone, ref, qmap(best.heading_deg, True), best.col + d, best.row + d, FINE * g.scale,
                   2 * REFINE_STRIDE / g.scale)
        self._move(store, best, r.col - d, r.row - d)

    @staticmethod
    def _move(store: FeatureStore, c: Candidate, col: float, row: float) -> None:
        g = store.grid
        c.col, c.row = col, row
        x, y = store.georef.window_centre(col, row, g.window_px)
        lon, lat = store.georef.lonlat(col + g.window_px / 2, row + g.window_px / 2)
        c.x, c.y, c.lon, c.lat = float(x), float(y), float(lon), float(lat)

    def footprint(self, c: Candidate) -> dict:
        """The candidate's ground polygon (lon/lat)."""
        s = self.stores[c.district]
        return s.georef.footprint(c.col, c.row, s.grid.window_px, c.heading_deg)

    def upper_left_error_m(self, c: Candidate, query: QueryImage) -> float:
        """The paper's error: metres between the true and the predicted upper-left corner of the
        store's window (the centred part of a north-up georeferenced query that the window covers)."""
        s = self.stores[c.district]
        tlon, tlat = query.centred_upper_left_lonlat(s.grid.window_px * float(s.meta["ground_m_per_px"]))
        plon, plat = s.georef.lonlat(c.col, c.row)
        return float(geodesic_m(tlon, tlat, plon, plat))

    def position(self, c: Candidate, query: QueryImage, **extra) -> dict:
        """A GeoJSON Point feature of the candidate, with the query's truth and errors in metres
        (geodesic) when it is georeferenced, and ``extra`` properties."""
        props = {**c.to_dict(), "gsd_m": query.gsd_m, **extra}
        if query.georeferenced:
            tlon, tlat = query.centre_lonlat()
            props.update(true_lon=tlon, true_lat=tlat, error_m=float(geodesic_m(tlon, tlat, c.lon, c.lat)),
                         upper_left_error_m=self.upper_left_error_m(c, query))
        return point_feature(c.lon, c.lat, props)


def _tensor(views: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(views.transpose(0, 3, 1, 2)))
