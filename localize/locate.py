"""Localizing a downward image: district, then neighbourhood, then (optionally) metres.

1. The district classifier (optional) picks the district, or the two best when unsure.
2. The query is resampled from its ground sampling distance to the map's, turned north-up
   and cut to the store's window at every *pose* to try (:func:`search_poses`: the given
   heading, headings within a tolerance, or the whole circle; and scales within a GSD
   tolerance); one forward pass per pose gives both the retrieval descriptor and the
   refinement cells. The poses' best windows are pooled and thinned to distinct places
   (non-maximum suppression), ``top_k`` of them kept as candidates. With ``refine``, stores
   with an orientation field add up to ``top_k`` more: the highest peaks of the query's
   field correlated over the whole map at every pose (:mod:`localize.structure`).
3. ``refine``: each candidate's query cells are searched over the store's reference
   cells within a margin of two strides around it (:mod:`localize.refine`); a peak on the
   edge of that search is "not found here". Candidates are ranked by their *support*, the
   peak's margin over its rivals plus a little of the retrieval score and of the structure
   correlation where the candidate ends; the best one's
   heading and scale residuals are then estimated on finer poses around it, its position is
   finished by the *fine stage* (the query's maps against the reference map's, read around it:
   block2 at the store's scale, or block3 at twice it when a wide search was made), and its
   *confidence* (from the margin, in [0, 1)) is reported.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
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
from .refine import REFINE_TAP, fine_search, fine_tap
from .structure import CELLS_PER_WINDOW, query_template

#: Headings tried when none is given (the refinement's block3 match fades beyond about 5 degrees
#: off: 10 degree steps leave at most 5), and the widest step inside a heading tolerance (degrees).
ROTATION_STEP_DEG = 10.0
TOLERANCE_STEP_DEG = 7.5
#: Scales tried inside a GSD tolerance, this far apart.
SCALE_STEP = 0.05
#: Weights of the retrieval cosine and of the structure correlation in a candidate's support
#: (beside its peak margin).
SCORE_WEIGHT = 0.1
STRUCTURE_WEIGHT = 0.5
#: Margin at which confidence reaches 1 - 1/e.
MARGIN_SCALE = 0.02
#: Map px each quadrant is searched around (a 5 degree turn moves a quadrant 11 px in a 500 px window).
QUADRANT_SEARCH_PX = 24.0
#: The most a quadrant fit may miss its quadrants by (map px, RMS) for its turn to count.
TURN_FIT_PX = 3.0
#: Forward passes at once (bounds memory when many poses are tried).
BATCH = 8
#: The fine stage's scale (times the store's network scale) when several poses are searched: a
#: turned view has lost detail to its interpolation, and deeper maps at twice the scale match what
#: is left best. It costs two passes of about 450 px to block3 (a north-up query takes 3x as long
#: with it), small beside a wide search's passes; one pose keeps 1.
WIDE_FINE_SCALE = 2.0


@dataclass(frozen=True)
class Pose:
    """How a query view is made: the heading its top points to (degrees clockwise from north)
    and the factor its ground sampling distance is multiplied by."""

    heading_deg: float
    scale: float = 1.0


def search_poses(heading_deg: float | None, heading_tolerance_deg: float = 0.0,
                 scale_tolerance: float = 0.0) -> list[Pose]:
    """The poses to try: headings (the given one, every :data:`TOLERANCE_STEP_DEG` or finer within
    the tolerance, or every :data:`ROTATION_STEP_DEG` of the circle when unknown) times scales
    (1, and every :data:`SCALE_STEP` within the GSD tolerance)."""
    if heading_deg is not None and not math.isfinite(heading_deg):
        raise QueryError(f"heading must be a finite number of degrees, got {heading_deg}")
    if not 0 <= heading_tolerance_deg <= 180:
        raise QueryError(f"heading tolerance must lie in [0, 180] degrees, got {heading_tolerance_deg}")
    if not 0 <= scale_tolerance < 0.5:
        raise QueryError(f"scale tolerance must lie in [0, 0.5), got {scale_tolerance}")
    if heading_deg is None:
        headings = list(np.arange(0.0, 360.0, ROTATION_STEP_DEG))
    elif heading_tolerance_deg > 0:
        n = max(1, math.ceil(heading_tolerance_deg / TOLERANCE_STEP_DEG))
        headings = [heading_deg + heading_tolerance_deg * k / n for k in range(-n, n + 1)]
    else:
        headings = [heading_deg]
    n = math.ceil(scale_tolerance / SCALE_STEP - 1e-9)
    scales = [1.0 + scale_tolerance * k / n for k in range(-n, n + 1)] if n else [1.0]
    return [Pose(float(h) % 360.0, float(s)) for h in headings for s in scales]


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
    heading_deg: float  # where the image's top points (estimated when a tolerance was searched)
    score: float  # retrieval cosine (of the nearest store window, for a structure candidate)
    rank: int
    refined: bool
    scale: float = 1.0  # estimated GSD factor: the image's ground metres per pixel are gsd_m * scale
    source: str = "descriptor"  # what proposed it: "descriptor" or "structure"
    structure: float | None = None  # the orientation fields' correlation where it lies (structure stores)
    support: float | None = None
    confidence: float | None = None
    peak: float | None = None
    district_probability: float | None = None
    retrieved_lon: float | None = None  # the retrieval's own answer, before refinement
    retrieved_lat: float | None = None
    _view: int = field(default=0, repr=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("_view")
        return d


def covers(image: np.ndarray, gsd_m: float, store: FeatureStore, heading_deg: float | None) -> bool:
    """Whether the image holds the store's north-up window about its centre when turned from
    ``heading_deg`` (3% short is tolerated)."""
    a = math.radians(heading_deg or 0.0)
    need_m = store.grid.window_px * float(store.meta["ground_m_per_px"])
    return min(image.shape[:2]) * gsd_m / (abs(math.cos(a)) + abs(math.sin(a))) >= 0.97 * need_m


def to_network(image: np.ndarray, gsd_m: float, store: FeatureStore, heading_deg: float | None,
               size: int | None = None) -> np.ndarray:
    """The query (H, W, 3) uint8 as the store's network input (size, size, 3): the north-up window
    of the store's ground size about the image's centre, at the store's network scale.

    The image is area-averaged to the network scale first (as the store read its map), then
    turned so north is up (its top points to ``heading_deg``, clockwise from north) and cut
    about its exact centre (bilinear, sub-pixel); a north-up image whose centred window falls
    on whole pixels is cut and resized directly, with no interpolation beyond the area average.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise QueryError(f"query images must be RGB (H, W, 3), got shape {image.shape}")
    if not gsd_m > 0 or not math.isfinite(gsd_m):
        raise QueryError(f"ground sampling distance must be a positive number of metres, got {gsd_m}")
    g = store.grid
    size = size or g.input_px
    need_m = g.window_px * float(store.meta["ground_m_per_px"])
    h, w = image.shape[:2]
    a = math.radians(heading_deg or 0.0)
    if not covers(image, gsd_m, store, heading_deg):
        side_m = min(h, w) * gsd_m / (abs(math.cos(a)) + abs(math.sin(a)))
        raise QueryError(f"the query covers {side_m:.0f} m, the store's windows {need_m:.0f} m: "
                         "use a store built with a smaller --window, or a wider image")
    crop = need_m / gsd_m  # query px the window spans
    if not heading_deg:
        c = int(round(crop))
        if c <= min(h, w) and (h - c) % 2 == 0 and (w - c) % 2 == 0:
            r0, c0 = (h - c) // 2, (w - c) // 2
            return cv2.resize(image[r0:r0 + c, c0:c0 + c], (size, size), interpolation=cv2.INTER_AREA)
    f = size / crop  # network px per query px
    if f < 1:
        nw, nh = max(1, round(w * f)), max(1, round(h * f))
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        kx, ky = w / nw / crop * size, h / nh / crop * size  # small px per network px, per axis (about 1)
        kx, ky = 1 / kx, 1 / ky
        h, w = nh, nw
    else:
        kx = ky = 1 / f
    # network px (cv2 centres) -> image px: the image shows north-up ground turned anticlockwise by
    # the heading, so a north-up offset turns by the heading into the image
    cos, sin = math.cos(a), math.sin(a)
    m = np.array([[kx * cos, kx * sin, 0.0], [-ky * sin, ky * cos, 0.0]])
    cout = (size - 1) / 2
    m[:, 2] = [(w - 1) / 2 - (m[0, 0] + m[0, 1]) * cout, (h - 1) / 2 - (m[1, 0] + m[1, 1]) * cout]
    return cv2.warpAffine(image, m, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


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
    top_k:
        Distinct candidates kept per district (and refined, with ``refine``).
    refine:
        Register candidates against the store's reference cells (VGG16 stores of version 2).
    search_px, nms_px:
        Map px searched around each candidate, and the distance below which two candidates
        are the same place [defaults: two and three store strides].
    fine:
        With ``refine``, end with the fine stage (maps read from the reference map around the best).
    fine_scale:
        The fine stage's network scale, times the store's (1 to 4; see
        :func:`localize.refine.fine_tap`) [default: 1 for one pose, :data:`WIDE_FINE_SCALE` when
        a heading or GSD tolerance, or the whole circle, is searched].
    """

    def __init__(self, stores: list[FeatureStore], backbone: Backbone, classifier=None, *, top_k: int = 10,
                 refine: bool = False, unsure: float = 0.6, search_px: float | None = None,
                 nms_px: float | None = None, fine: bool = True, fine_scale: float | None = None) -> None:
        if fine_scale is not None:
            fine_tap(fine_scale)  # checks the range
        if not stores:
            raise StoreError("no feature store given")
        if refine and REFINE_TAP not in backbone.taps:
            raise QueryError(f"refinement correlates VGG16 {REFINE_TAP} maps: use --backbone vgg16 stores")
        for s in stores:
            s.check_backbone(backbone)
            if refine and s.reference is None:
                raise StoreError(f"{s.path.name} holds no refinement cells (made by an earlier version): "
                                 f"rebuild it with dus index")
        self.stores = {s.district: s for s in stores}
        self.backbone, self.classifier = backbone, classifier
        self.top_k, self.refine, self.unsure = top_k, refine, unsure
        self.search_px, self.nms_px, self.fine, self.fine_scale = search_px, nms_px, fine, fine_scale
        self._cls_backbone = classifier.backbone() if classifier is not None else None
        self._maps: dict[str, DistrictMap | None] = {}

    def reference_map(self, store: FeatureStore) -> DistrictMap | None:
        """The store's district map, opened once, for the fine stage; None if it is gone."""
        if store.district not in self._maps:
            path = Path(store.meta["map"])
            self._maps[store.district] = DistrictMap(path) if path.is_file() else None
        return self._maps[store.district]

    def close(self) -> None:
        for m in self._maps.values():
            if m is not None:
                m.close()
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

    def locate(self, image: np.ndarray, gsd_m: float, heading_deg: float | None = None, *,
               heading_tolerance_deg: float = 0.0, scale_tolerance: float = 0.0,
               districts: list[str] | None = None) -> list[Candidate]:
        """Candidates for one query image (H, W, 3) uint8, best first.

        ``heading_deg`` is where the image's top points (None: unknown, the whole circle is
        searched), known within ``heading_tolerance_deg``; ``gsd_m`` is known within the
        fraction ``scale_tolerance``. ``districts`` are searched when given, else those
        :meth:`districts_for` picks.
        """
        poses = search_poses(heading_deg, heading_tolerance_deg, scale_tolerance)
        found: list[Candidate] = []
        chosen = self.districts_for(image) if districts is None else [(d, None) for d in districts]
        for district, prob in chosen:
            found += _DistrictSearch(self, self.stores[district], image, gsd_m, poses, prob).run()
        if self.refine:
            found.sort(key=lambda c: (c.refined, c.support if c.support is not None else -np.inf), reverse=True)
        else:
            found.sort(key=lambda c: -c.score)
        for r, c in enumerate(found):
            c.rank = r + 1
        return found

    def covering(self, lon: float, lat: float) -> str | None:
        """The district whose reference cells hold a whole window about (lon, lat), if any
        (a window straddling two maps lies in neither store)."""
        for name, st in self.stores.items():
            if st.reference is not None and _window_inside(st, *_upper_left(st, lon, lat)):
                return name
        return None

    def inland(self, c: Candidate, cells: int = 3) -> bool:
        """Whether the candidate's window could move ``cells`` refinement cells any way and still
        lie on its map: an answer on the edge of where windows fit may be the best of what the
        map holds for a place beyond it."""
        st = self.stores[c.district]
        d = cells * st.reference.cell_px
        return all(_window_inside(st, c.col + a, c.row + b) for a, b in ((-d, 0), (d, 0), (0, -d), (0, d)))

    def near(self, image: np.ndarray, gsd_m: float, heading_deg: float, district: str, lon: float, lat: float,
             radius_m: float) -> Candidate | None:
        """A tracked query: the image at one pose (``heading_deg``, ``gsd_m``), its refinement
        cells searched within ``radius_m`` of a predicted position in ``district``, with no
        retrieval (one forward pass). The heading and scale left over are estimated from where
        the query's four quadrants fit (:meth:`_DistrictSearch.turn`). None when nothing is
        found inside the search."""
        if not self.refine:
            raise QueryError("tracking near a predicted position needs refinement (VGG16 stores)")
        st = self.stores[district]
        ds = _DistrictSearch(self, st, image, gsd_m, [Pose(float(heading_deg) % 360.0)], None)
        # never narrower than a retrieval candidate's search: the margin (and so the confidence)
        # needs rivals beyond the peak's own cells to mean what it means there
        ds.search_px = max(radius_m / float(st.meta["ground_m_per_px"]), 2 * float(st.meta["stride_px"]))
        feats = ds._features(ds._views(ds.poses), ds.taps[1:])
        col, row = _upper_left(st, lon, lat)
        x, y = st.georef.window_centre(col, row, st.grid.window_px)
        c = Candidate(district, float(x), float(y), float(lon), float(lat), col, row, ds.poses[0].heading_deg, 0.0, 1,
                      False, retrieved_lon=float(lon), retrieved_lat=float(lat))
        qcells = st.refine_codec.encode(feats[REFINE_TAP][0])
        ds._refine(c, [qcells])
        if not c.refined:
            return None
        pose = (c.heading_deg, c.scale)
        ds.turn(c, qcells)
        # a small residual leaves the fine stage's view as it is (no second forward pass)
        small = abs((c.heading_deg - pose[0] + 180) % 360 - 180) < 2 and abs(c.scale / pose[1] - 1) < 0.02
        ds._fine(c, feats, reuse=small)
        return c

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
        props = {**c.to_dict(), "gsd_m": query.gsd_m, "gsd_estimate_m": query.gsd_m * c.scale, **extra}
        if query.georeferenced:
            tlon, tlat = query.centre_lonlat()
            props.update(true_lon=tlon, true_lat=tlat, error_m=float(geodesic_m(tlon, tlat, c.lon, c.lat)))
            t = query.georef.transform
            if abs(t.b) < 1e-9 * abs(t.a) and abs(t.d) < 1e-9 * abs(t.e):  # a north-up image: the paper's error
                props["upper_left_error_m"] = self.upper_left_error_m(c, query)
        return point_feature(c.lon, c.lat, props)


def _upper_left(st: FeatureStore, lon: float, lat: float) -> tuple[float, float]:
    """Upper-left map px (col, row) of the store's window centred on (lon, lat)."""
    col, row = st.georef.px(lon, lat)
    half = st.grid.window_px / 2
    return col - half, row - half


def _window_inside(st: FeatureStore, col: float, row: float) -> bool:
    """Whether the window at upper-left (col, row) lies on the store's valid reference cells."""
    ref, n = st.reference, st.grid.window_px
    i0, j0 = int(np.floor(row / ref.cell_px)), int(np.floor(col / ref.cell_px))
    i1, j1 = int(np.ceil((row + n) / ref.cell_px)), int(np.ceil((col + n) / ref.cell_px))
    if i0 < 0 or j0 < 0 or i1 > ref.shape[0] or j1 > ref.shape[1]:
        return False
    return float(ref.valid[i0:i1, j0:j1].mean()) >= 0.95


def _tensor(views: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(views.transpose(0, 3, 1, 2)))


def confidence(margin: float) -> float:
    """Confidence in [0, 1) of a refined position from its peak margin."""
    return float(1.0 - math.exp(-max(margin, 0.0) / MARGIN_SCALE))


class _DistrictSearch:
    """One query against one district's store: poses, retrieval, refinement, residuals."""

    def __init__(self, loc: Locator, store: FeatureStore, image: np.ndarray, gsd_m: float, poses: list[Pose],
                 probability: float | None) -> None:
        self.loc, self.store, self.image, self.gsd_m = loc, store, image, gsd_m
        # poses the image is too small for (a window-sized image turned off the quarter turns) are
        # skipped; if none is left, the first one says why
        fitting = [p for p in poses if self._fits(p)]
        if not fitting:
            to_network(image, gsd_m * poses[0].scale, store, poses[0].heading_deg)
        self.poses, self.probability = fitting, probability
        self._structure: list[np.ndarray] = []  # structure correlation per pose, when the store has a field
        self._kernels: dict[int, dict] = {}  # per pose: its query cells' transforms (see refine.correlate)
        stride = float(store.meta["stride_px"])
        self.search_px = loc.search_px if loc.search_px is not None else 2 * stride
        self.nms_px = loc.nms_px if loc.nms_px is not None else 3 * stride
        self.fine_scale = loc.fine_scale or (WIDE_FINE_SCALE if len(poses) > 1 else 1.0)
        self.fine_tap = fine_tap(self.fine_scale)
        # at the store's scale the fine stage's maps come from the poses' own forward pass
        own = (self.fine_tap,) if self.fine_scale == 1 else ()
        self.taps = (store.meta["tap"], REFINE_TAP, *own) if loc.refine else (store.meta["tap"],)
        headings = sorted({p.heading_deg for p in self.poses})
        scales = sorted({p.scale for p in self.poses})
        self._heading_step = (min((b - a) % 360 for a, b in zip(headings, headings[1:] + headings[:1]))
                              if len(headings) > 1 else 0.0)
        self._scale_step = scales[1] - scales[0] if len(scales) > 1 else 0.0

    def _fits(self, p: Pose) -> bool:
        return covers(self.image, self.gsd_m * p.scale, self.store, p.heading_deg)

    def _views(self, poses: list[Pose], size: int | None = None) -> np.ndarray:
        """The query at each pose as the store's window, ``size`` px square [default: the network's input]."""
        return np.stack([to_network(self.image, self.gsd_m * p.scale, self.store, p.heading_deg, size=size)
                         for p in poses])

    def _features(self, views: np.ndarray, taps: tuple[str, ...]) -> dict[str, torch.Tensor]:
        parts = [self.loc.backbone.multi_features(_tensor(views[i:i + BATCH]), taps)
                 for i in range(0, len(views), BATCH)]
        return {t: torch.cat([p[t] for p in parts]) for t in taps}

    def run(self) -> list[Candidate]:
        st = self.store
        feats = self._features(self._views(self.poses), self.taps)
        codes = st.encode(feats[st.meta["tap"]].numpy())
        idx, score = st.search(codes, max(4 * self.loc.top_k, 20))
        cands = self._distinct(idx, score)
        if st.structure is not None and self.loc.refine:  # places to verify: only refinement can
            cands += self._structure_candidates(cands, codes)
        if self.loc.refine:
            codec = st.refine_codec
            qcells = [codec.encode(f) for f in feats[REFINE_TAP]]
            for c in cands:
                self._refine(c, qcells)
            found = [c for c in cands if c.refined]
            if found:
                best = max(found, key=lambda c: c.support)
                self._residuals(best)
                self._fine(best, feats)
        return cands

    def turn(self, best: Candidate, qcells: torch.Tensor) -> bool:
        """Heading and scale residuals of a refined candidate from its query's four quadrants:
        each is searched close around where it should lie, and the rotation and scale that best
        map the quadrants' expected centres onto where they fit (least squares about the
        window's centre) correct the candidate's heading and scale. False when the quadrants do
        not agree (nothing changed)."""
        ref = self.store.reference
        _, h, w = qcells.shape
        h2, w2 = h // 2, w // 2
        expected, found = [], []
        for i0, j0 in ((0, 0), (0, w - w2), (h - h2, 0), (h - h2, w - w2)):
            m = ref.search(qcells[:, i0:i0 + h2, j0:j0 + w2], best.col + j0 * ref.cell_px,
                           best.row + i0 * ref.cell_px, QUADRANT_SEARCH_PX)
            if m is None or m.border:
                return False
            centre = np.array([j0 + w2 / 2, i0 + h2 / 2]) * ref.cell_px
            expected.append(centre)
            found.append(centre + [m.col - best.col - j0 * ref.cell_px, m.row - best.row - i0 * ref.cell_px])
        p = np.array(expected) - np.mean(expected, 0)
        q = np.array(found) - np.mean(found, 0)
        # map px, y down: a positive angle turns the reference content clockwise from the view
        angle = math.degrees(math.atan2(float(np.sum(p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0])), float(np.sum(p * q))))
        stretch = float(np.sum(p * q) / np.sum(p * p))
        a = math.radians(angle)
        fit = stretch * p @ np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
        # four quadrants that disagree with one turn and scale (a poor or partial match) say nothing
        if abs(angle) > 15 or not 0.8 < stretch < 1.25 or np.sqrt(np.mean((q - fit) ** 2)) > TURN_FIT_PX:
            return False
        best.heading_deg = float((best.heading_deg + angle) % 360.0)  # clockwise in map px is clockwise on the ground
        best.scale = float(best.scale * stretch)
        return True

    def _fine(self, best: Candidate, feats: dict[str, torch.Tensor], reuse: bool = False) -> None:
        """Metres: the best candidate's position from :attr:`fine_tap` maps of the query at its
        (estimated) pose and of the store's reference map read around it at :attr:`fine_scale`,
        within two refinement cells (skipped when the map is gone). ``feats``: the poses' own
        maps, used at scale 1 when the pose is unchanged (or ``reuse``); at any other scale the
        query is read again at that scale (one more forward pass)."""
        ref = self.loc.reference_map(self.store) if self.loc.fine else None
        if ref is None:
            return
        g, tap = self.store.grid, self.fine_tap
        pose = Pose(best.heading_deg, best.scale)
        if not self._fits(pose):
            pose = self.poses[best._view]
        size = int(round(g.input_px * self.fine_scale))
        if self.fine_scale == 1 and (reuse or pose == self.poses[best._view]):
            q = feats[tap][best._view]
        else:
            q = self._features(self._views([pose], size), (tap,))[tap][0]
        q = q / q.norm(dim=0, keepdim=True).clamp_min(1e-6)
        m = fine_search(self.loc.backbone, ref, q, best.col, best.row, g.scale * size / g.input_px,
                        2 * self.store.reference.cell_px, tap)
        if m is not None and not m.border:
            self._place(best, m.col, m.row)

    def _distinct(self, idx: np.ndarray, score: np.ndarray) -> list[Candidate]:
        """The best windows over every pose, thinned so no two are within ``nms_px``."""
        st = self.store
        pool = sorted(((float(s), int(i), v) for v in range(len(idx)) for i, s in zip(idx[v], score[v])),
                      reverse=True)
        kept: list[Candidate] = []
        for s, i, v in pool:
            (col, row), = st.upper_left_px(i)
            if any(math.hypot(col - c.col, row - c.row) < self.nms_px for c in kept):
                continue
            kept.append(Candidate(st.district, float(st.x[i]), float(st.y[i]), float(st.lon[i]), float(st.lat[i]),
                                  float(col), float(row), self.poses[v].heading_deg, s, 0, False,
                                  scale=self.poses[v].scale, district_probability=self.probability,
                                  retrieved_lon=float(st.lon[i]), retrieved_lat=float(st.lat[i]), _view=v))
            if len(kept) == self.loc.top_k:
                break
        return kept

    def _structure_candidates(self, found: list[Candidate], codes: np.ndarray) -> list[Candidate]:
        """Up to ``top_k`` places where the query's orientation field correlates best with the
        map's at any pose, none within ``nms_px`` of another candidate or of ``found``; each
        scored by the query's descriptor (at its pose) against the nearest store window. Every
        candidate's structure correlation is recorded."""
        st, sm = self.store, self.store.structure
        self._structure = [sm.scores(query_template(v)) for v in self._views(self.poses, CELLS_PER_WINDOW)]
        pool = sorted(((pk.score, v, pk) for v, s in enumerate(self._structure)
                       for pk in sm.peaks(s, self.loc.top_k, self.nms_px)), key=lambda t: -t[0])
        added: list[Candidate] = []
        half = st.grid.window_px / 2
        for _, v, pk in pool:
            if len(added) == self.loc.top_k:
                break
            if any(math.hypot(pk.col - c.col, pk.row - c.row) < self.nms_px for c in found + added):
                continue
            x, y = st.georef.window_centre(pk.col, pk.row, st.grid.window_px)
            lon, lat = st.georef.lonlat(pk.col + half, pk.row + half)
            k = int(np.argmin((st.x - x) ** 2 + (st.y - y) ** 2))
            p = self.poses[v]
            added.append(Candidate(st.district, float(x), float(y), float(lon), float(lat), pk.col, pk.row,
                                   p.heading_deg, float(st.descriptors[k] @ codes[v]), 0, False, scale=p.scale,
                                   source="structure", district_probability=self.probability,
                                   retrieved_lon=float(lon), retrieved_lat=float(lat), _view=v))
        for c in found + added:
            c.structure = self._structure_at(c)
        return added

    def _structure_at(self, c: Candidate) -> float | None:
        """The structure correlation of the candidate's window at its pose (None off the valid map)."""
        v = self.store.structure.at(self._structure[c._view], c.col, c.row)
        return v if math.isfinite(v) else None

    def _near_poses(self, v: int) -> list[int]:
        """The poses next to pose ``v`` on the grid of poses (one heading and one scale step either
        side), itself included."""
        p, hs, ss = self.poses[v], self._heading_step, self._scale_step
        return [k for k, q in enumerate(self.poses)
                if abs((q.heading_deg - p.heading_deg + 180) % 360 - 180) <= 1.01 * hs
                and abs(q.scale - p.scale) <= 1.01 * ss]

    def _refine(self, c: Candidate, qcells: list[torch.Tensor]) -> None:
        """Search the candidate's neighbourhood with the query at its pose and the poses next to it;
        move it to the highest peak that is not on the edge of its search, and take that pose's
        heading and scale."""
        best, view = None, 0
        for v in self._near_poses(c._view):
            m = self.store.reference.search(qcells[v], c.col, c.row, self.search_px, self._kernels.setdefault(v, {}))
            if m is not None and not m.border and (best is None or m.peak > best.peak):
                best, view = m, v
        if best is not None:
            c._view, c.heading_deg, c.scale = view, self.poses[view].heading_deg, self.poses[view].scale
            c.peak, c.refined = best.peak, True
            self._place(c, best.col, best.row)
            c.support, c.confidence = best.margin + SCORE_WEIGHT * c.score, confidence(best.margin)
            if self._structure:
                c.structure = self._structure_at(c)
                c.support += STRUCTURE_WEIGHT * (c.structure or 0.0)

    def _place(self, c: Candidate, col: float, row: float) -> None:
        """Move a candidate's window to upper-left (col, row) map px."""
        st, g = self.store, self.store.grid
        c.col, c.row = col, row
        x, y = st.georef.window_centre(col, row, g.window_px)
        lon, lat = st.georef.lonlat(col + g.window_px / 2, row + g.window_px / 2)
        c.x, c.y, c.lon, c.lat = float(x), float(y), float(lon), float(lat)

    def _residuals(self, best: Candidate) -> None:
        """Estimate the heading and scale left over by the pose grid: poses half a step either side
        of the best one, searched close around its position; a parabola through the three peaks."""
        steps = []
        if self._heading_step:
            steps.append(("heading_deg", self._heading_step / 2))
        if self._scale_step:
            steps.append(("scale", self._scale_step / 2))
        near = 2 * self.store.reference.cell_px
        for attr, delta in steps:
            base = getattr(best, attr)
            trial = [Pose(best.heading_deg + (d if attr == "heading_deg" else 0.0),
                          best.scale + (d if attr == "scale" else 0.0)) for d in (-delta, delta)]
            if not all(self._fits(p) for p in trial):
                continue
            feats = self._features(self._views(trial), (REFINE_TAP,))[REFINE_TAP]
            peaks = [best.peak]
            moves = []
            for f in feats:
                m = self.store.reference.search(self.store.refine_codec.encode(f), best.col, best.row, near)
                peaks.append(m.peak if m is not None else -np.inf)
                moves.append(m)
            lo, mid, hi = peaks[1], peaks[0], peaks[2]
            if np.isfinite(lo) and np.isfinite(hi):
                den = lo - 2 * mid + hi
                off = float(np.clip(0.5 * (lo - hi) / den, -1.0, 1.0)) if den < 0 else (1.0 if hi > lo else -1.0)
                setattr(best, attr, (base + off * delta) % 360.0 if attr == "heading_deg" else base + off * delta)
                k = int(np.argmax(peaks))
                if k:  # a half-step pose fits better: its position too
                    best.peak = moves[k - 1].peak
                    self._place(best, moves[k - 1].col, moves[k - 1].row)
