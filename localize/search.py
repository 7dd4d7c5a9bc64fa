"""One query against one district's feature store: the search behind :class:`localize.locate.Locator`.

:class:`DistrictSearch` holds a query image, the poses to try (:mod:`localize.views`) and a
store, and runs the search in public steps, each a method:

0. :meth:`~DistrictSearch.prune`: with many poses (the whole circle), the query's orientation
   field is correlated over the map at every pose first (no network), and only the poses whose
   correlation peaks highest, and those next to them, go on to the network.
1. :meth:`~DistrictSearch.features`: one forward pass per pose gives the retrieval descriptor
   (the store's tap) and the refinement cells (the backbone's ``refine`` role).
2. :meth:`~DistrictSearch.candidates`: the poses' best windows, thinned to distinct places
   (non-maximum suppression), and, with refinement on a store with an orientation field, the
   highest peaks of the query's field correlated over the whole map (:mod:`localize.structure`).
3. :meth:`~DistrictSearch.refine`: each candidate's cells searched over the store's reference
   cells within a margin around it (:mod:`localize.refine`); its *support* is the peak's margin
   over its rivals plus a little of the retrieval score and of the structure correlation. The
   best candidates on the edge of where windows fit (the image over the map's edge) are searched
   again with the window cut inwards off the image's centre (:meth:`~DistrictSearch.edges`).
4. :meth:`~DistrictSearch.context`: where the whole circle is searched, the best refined
   candidates' support gains the cosine of the image's ground beyond the window with the map's
   there (:mod:`localize.context`): a look-alike window at another heading rarely has look-alike
   surroundings.
5. :meth:`~DistrictSearch.residuals`: the best one's heading and scale left over by the pose grid;
   :meth:`~DistrictSearch.fine`: its position finished by the fine stage.

:meth:`~DistrictSearch.run` is all of it; :meth:`~DistrictSearch.near` is the tracker's step (one
pose, searched around a predicted position, no retrieval). Its settings are one frozen
:class:`SearchOptions`; it reads nothing of the locator that made it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
import torch

from geotiles.maps import DistrictMap

from .backbones import Backbone
from .context import context_view, map_context, query_context, ring_cosine
from .errors import QueryError, StoreError
from .featurestore import FeatureStore
from .refine import check_fine_scale, fine_search, fine_tap, parabola_offset, unit_cells
from .registry import FINE_ROLE, REFINE_ROLE
from .structure import CELLS_PER_WINDOW, query_template
from .views import Pose, covers, share_on_image, shifted_view, to_network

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
#: The least a quadrant's match is taken to miss by, in refinement cells (its peak is interpolated).
FIT_FLOOR_CELLS = 0.1
#: A search of at least this many poses ranks them first by the structure correlation (cheap: no
#: network) and runs the network only for the :data:`PRUNE_KEEP` best and the poses next to them
#: (the margin: on NAIP the true heading is the best-ranked one for 75% of queries, among the best
#: 3 for 92.5%, the best 12 for all; keeping 3 lost 2.5 points within 100 m, keeping 6 none).
PRUNE_MIN_POSES = 12
PRUNE_KEEP = 6
#: Refinement cells an answer's window must be able to move any way and stay on its map
#: (:func:`window_inland`): one on the edge of where windows fit may be the best of what the map
#: holds for a place beyond it.
INLAND_CELLS = 3
#: A window cut off the frame's centre (:meth:`DistrictSearch.shifted`) must lie on the frame by
#: at least this share; its cells off the frame (eroded by :data:`OFF_FRAME_PX` network px, what
#: their receptive fields reach) weigh nothing.
MIN_ON_FRAME = 0.85
OFF_FRAME_PX = 8
#: Refined candidates on the edge of where windows fit that are searched again with a shifted
#: window (the most supported first).
EDGE_TRIES = 3
#: Forward passes at once (bounds memory when many poses are tried).
BATCH = 8
#: Windows whose ground sides differ by at most this share see the query alike (0.1 network px at
#: a 224 px window's edge): one district's network maps of the query serve the other's search.
SHARED_WINDOW = 1e-3
#: The fine stage's scale (times the store's network scale) when several poses are searched: a
#: turned view has lost detail to its interpolation, and deeper maps at twice the scale match what
#: is left best. It costs two passes of about 450 px to block3 (a north-up query takes 3x as long
#: with it), small beside a wide search's passes; one pose keeps 1.
WIDE_FINE_SCALE = 2.0
#: Refined candidates whose context is measured when the whole circle is searched (each costs two
#: forward passes of the image's disc, fewer where candidates share a pose), and the context's
#: weight in their support. On the 120 heading-unknown queries of `benchmarks/retrieval.py --speed
#: --data naip` (their refined candidates scored offline) the best 7 or 10 verified put 111 answers
#: within 100 m (107 without), the best 5 110, the best 3 109, at any weight from 1 up (0.5: one
#: fewer); in the search itself 111 (92.5%) at 1.77 s a query against 1.06 s, Joplin 119 against
#: 118 (docs/results.md).
CONTEXT_TOP = 7
CONTEXT_WEIGHT = 1.0
#: Headings searched at most this far apart all round count as the whole circle.
CIRCLE_STEP_DEG = 30.0


@dataclass(frozen=True)
class SearchOptions:
    """How a district is searched.

    Parameters
    ----------
    top_k:
        Distinct candidates kept per district (and refined, with ``refine``).
    refine:
        Register candidates against the store's reference cells (stores with refinement cells,
        backbones with a ``refine`` role).
    unsure:
        The district classifier's probability under which its two best districts are searched.
    search_px, nms_px:
        Map px searched around each candidate, and the distance below which two candidates
        are the same place [defaults: two and three store strides].
    fine:
        With ``refine``, end with the fine stage (maps read from the reference map around the best).
    fine_scale:
        The fine stage's network scale, times the store's (see :func:`localize.refine.fine_tap`)
        [default: 1 for one pose, :data:`WIDE_FINE_SCALE` when several poses are searched].
    score_weight, structure_weight:
        Weights of the retrieval cosine and of the structure correlation in a candidate's support.
    prune_keep:
        With ``refine`` on a store with an orientation field and at least :data:`PRUNE_MIN_POSES`
        poses: the network runs only for the ``prune_keep`` poses whose structure correlation peaks
        highest and the poses next to them (None: every pose).
    context_top:
        With ``refine``, a reference map, and the whole circle searched (the heading unknown): the
        best this many refined candidates gain :data:`CONTEXT_WEIGHT` times their context in their
        support (:meth:`DistrictSearch.context`; 0: none).
    """

    top_k: int = 10
    refine: bool = False
    unsure: float = 0.6
    search_px: float | None = None
    nms_px: float | None = None
    fine: bool = True
    fine_scale: float | None = None
    score_weight: float = SCORE_WEIGHT
    structure_weight: float = STRUCTURE_WEIGHT
    prune_keep: int | None = PRUNE_KEEP
    context_top: int = CONTEXT_TOP

    def __post_init__(self) -> None:
        if self.top_k < 1:
            raise QueryError(f"top_k must be at least 1, got {self.top_k}")
        if self.fine_scale is not None:
            check_fine_scale(self.fine_scale)
        if self.context_top < 0:
            raise QueryError(f"context_top must be at least 0, got {self.context_top}")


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
    #: the standard error of the quadrant fit's heading (degrees), from how far its four quadrants
    #: miss the fit (:meth:`DistrictSearch.turn`); None without a fit
    heading_sigma_deg: float | None = None
    source: str = "descriptor"  # what proposed it: "descriptor" or "structure"
    structure: float | None = None  # the orientation fields' correlation where it lies (structure stores)
    support: float | None = None
    confidence: float | None = None
    peak: float | None = None
    district_probability: float | None = None
    retrieved_lon: float | None = None  # the retrieval's own answer, before refinement
    retrieved_lat: float | None = None
    #: the matched window's centre from the image's (map px, right and down), when the window was
    #: cut off the image's centre (:meth:`DistrictSearch.shifted`); its position is the image's centre
    offset_px: tuple[float, float] | None = None
    #: the cosine of the image's ground beyond the window with the map's there (the whole circle
    #: searched; :mod:`localize.context`), counted in the support
    context: float | None = None
    _view: int = field(default=0, repr=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("_view")
        return d

    @property
    def centred_px(self) -> tuple[float, float]:
        """Upper-left (map px) of the window about the image's centre: the matched window's less
        its ``offset_px``."""
        dc, dr = self.offset_px or (0.0, 0.0)
        return self.col - dc, self.row - dr


def distinct_places(cands: list[Candidate], same: Callable[[Candidate, Candidate], bool]) -> list[Candidate]:
    """The candidates less every refined one that ``same(it, other)`` puts at the place of a
    better-supported refined one kept: two answers at one place are one answer, not two (nor a
    tie between places). Order kept."""
    kept: list[Candidate] = []
    for c in sorted((c for c in cands if c.refined), key=lambda c: -c.support):
        if not any(same(c, k) for k in kept):
            kept.append(c)
    ids = {id(c) for c in kept}
    return [c for c in cands if not c.refined or id(c) in ids]


def one_per_place(cands: list[Candidate], apart_px: float) -> list[Candidate]:
    """:func:`distinct_places` of one store's candidates: a place is the image's centre (map px),
    and refinement may move retrieval windows apart onto one place, within ``apart_px``."""
    return distinct_places(cands, lambda a, b: math.dist(a.centred_px, b.centred_px) < apart_px)


def confidence(margin: float) -> float:
    """Confidence in [0, 1) of a refined position from its peak margin."""
    return float(1.0 - math.exp(-max(margin, 0.0) / MARGIN_SCALE))


def upper_left(st: FeatureStore, lon: float, lat: float) -> tuple[float, float]:
    """Upper-left map px (col, row) of the store's window centred on (lon, lat)."""
    col, row = st.georef.px(lon, lat)
    half = st.grid.window_px / 2
    return col - half, row - half


def window_inside(st: FeatureStore, col: float, row: float) -> bool:
    """Whether the window at upper-left (col, row) lies on the store's valid reference cells."""
    ref, n = st.reference, st.grid.window_px
    i0, j0 = int(np.floor(row / ref.cell_px)), int(np.floor(col / ref.cell_px))
    i1, j1 = int(np.ceil((row + n) / ref.cell_px)), int(np.ceil((col + n) / ref.cell_px))
    if i0 < 0 or j0 < 0 or i1 > ref.shape[0] or j1 > ref.shape[1]:
        return False
    return float(ref.valid[i0:i1, j0:j1].mean()) >= 0.95


def window_inland(st: FeatureStore, col: float, row: float, cells: int = INLAND_CELLS) -> bool:
    """Whether the window at upper-left (col, row) map px could move ``cells`` refinement cells any
    way and still lie on the store's valid reference cells."""
    d = cells * st.reference.cell_px
    return all(window_inside(st, col + a, row + b) for a, b in ((-d, 0), (d, 0), (0, -d), (0, d)))


def inward(st: FeatureStore, col: float, row: float, reach_px: float) -> tuple[float, float] | None:
    """The shortest move (map px, right and down) of at most ``reach_px`` that takes the window at
    upper-left (col, row) inland (:func:`window_inland`), in steps of a refinement cell and 16
    directions; (0, 0) when it is inland, None when no such move reaches it."""
    step = st.reference.cell_px
    if window_inland(st, col, row):
        return 0.0, 0.0
    for k in range(1, int(reach_px / step) + 1):
        for a in np.arange(16) * (math.pi / 8):
            dc, dr = k * step * math.cos(a), k * step * math.sin(a)
            if window_inland(st, col + dc, row + dr):
                return float(dc), float(dr)
    return None


def _cell_weights(on_image: np.ndarray, shape: tuple[int, int]) -> torch.Tensor:
    """1 for a view's cells (h, w) that lie wholly on the image (its mask eroded by OFF_FRAME_PX),
    else 0."""
    k = 2 * OFF_FRAME_PX + 1
    on = cv2.erode(on_image.astype(np.uint8), np.ones((k, k), np.uint8), borderType=cv2.BORDER_REPLICATE)
    share = cv2.resize(on.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return torch.from_numpy((share >= 0.999).astype(np.float32))


def _tensor(views: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(views.transpose(0, 3, 1, 2)))


def check_searchable(store: FeatureStore, backbone: Backbone, options: SearchOptions) -> None:
    """Refuse a store and backbone the search cannot use as ``options`` ask: another backbone than
    the store's, or refinement without the backbone's roles or the store's refinement cells."""
    store.check_backbone(backbone)
    if not options.refine:
        return
    backbone.role(REFINE_ROLE)  # a backbone without the refinement's roles is refused, naming the role
    backbone.role(FINE_ROLE)
    if store.reference is None or store.meta.refine_tap is None:
        raise StoreError(f"{store.path.name} holds no refinement cells (made by an earlier version): "
                         f"rebuild it with dus index")
    if store.meta.refine_tap not in backbone.taps:
        raise StoreError(f"{store.path.name} keeps {store.meta.refine_tap} cells, which {backbone.name} lacks")


class DistrictSearch:
    """One query image (H, W, 3) uint8 of ``gsd_m`` ground metres per pixel against one district's
    store, at ``poses`` (those the image is too small for are skipped; if none is left, the first
    one says why). ``probability``: the district classifier's, recorded on every candidate;
    ``reference_map``: the store's district map for the fine stage (None: no fine stage);
    ``shared``: the network maps of this image's views kept for the searches of other districts
    (:meth:`pose_maps`). The store and backbone must pass :func:`check_searchable` for ``options``."""

    def __init__(self, store: FeatureStore, backbone: Backbone, image: np.ndarray, gsd_m: float,
                 poses: list[Pose], options: SearchOptions, *, probability: float | None = None,
                 reference_map: DistrictMap | None = None, shared: dict | None = None) -> None:
        self.store, self.backbone, self.image, self.gsd_m = store, backbone, image, gsd_m
        self.options, self.reference_map, self.shared = options, reference_map, shared
        fitting = [p for p in poses if self.fits(p)]
        if not fitting:
            to_network(image, gsd_m * poses[0].scale, store, poses[0].heading_deg)
        self.poses, self.probability = fitting, probability
        self._structure: list[np.ndarray] = []  # structure correlation per pose, when the store has a field
        self.pruned = (len(fitting), len(fitting))  # poses given the network, of those tried
        self._kernels: dict[int, dict] = {}  # per pose: its query cells' transforms (see refine.correlate)
        stride = store.meta.stride_px
        self.search_px = options.search_px if options.search_px is not None else 2 * stride
        self.nms_px = options.nms_px if options.nms_px is not None else 3 * stride
        self.fine_scale = options.fine_scale or (WIDE_FINE_SCALE if len(poses) > 1 else 1.0)
        self.refine_tap = store.meta.refine_tap if options.refine else None
        self.fine_tap = fine_tap(self.fine_scale, backbone.role(FINE_ROLE) if options.refine else None)
        # at the store's scale the fine stage's maps come from the poses' own forward pass
        own = (self.fine_tap,) if self.fine_scale == 1 else ()
        self.taps = (store.meta.tap, self.refine_tap, *own) if self.refine_tap else (store.meta.tap,)
        headings = sorted({p.heading_deg for p in self.poses})
        scales = sorted({p.scale for p in self.poses})
        gaps = [(b - a) % 360 for a, b in zip(headings, headings[1:] + headings[:1])] if len(headings) > 1 else []
        self._heading_step = min(gaps, default=0.0)
        self._scale_step = scales[1] - scales[0] if len(scales) > 1 else 0.0
        #: every heading searched (before pruning): look-alikes at other headings are the risk
        self.whole_circle = bool(gaps) and max(gaps) <= CIRCLE_STEP_DEG

    def fits(self, p: Pose) -> bool:
        """Whether the image holds the store's window at pose ``p``."""
        return covers(self.image, self.gsd_m * p.scale, self.store, p.heading_deg)

    def views(self, poses: list[Pose], size: int | None = None) -> np.ndarray:
        """The query at each pose as the store's window, ``size`` px square [default: the network's input]."""
        return np.stack([to_network(self.image, self.gsd_m * p.scale, self.store, p.heading_deg, size=size)
                         for p in poses])

    def features(self, views: np.ndarray, taps: tuple[str, ...]) -> dict[str, torch.Tensor]:
        """The backbone's maps of ``views`` (N, H, W, 3) at ``taps``: {tap: (N, C, h, w)}, in batches."""
        parts = [self.backbone.multi_features(_tensor(views[i:i + BATCH]), taps)
                 for i in range(0, len(views), BATCH)]
        return {t: torch.cat([p[t] for p in parts]) for t in taps}

    def pose_maps(self) -> dict[str, torch.Tensor]:
        """The backbone's maps of the query at every pose (:meth:`features` of :meth:`views`), taken
        from ``shared`` when another district's search made them: its views are the same where
        its store's windows span the same ground, within :data:`SHARED_WINDOW` (districts of one
        zoom a few km apart differ by 0.02%), at the same network size."""
        g = self.store.grid
        side = g.window_px * self.store.gsd_m
        key = (tuple(self.poses), g.input_px, self.taps)
        if self.shared is not None:
            for (k, m), feats in self.shared.items():
                if k == key and abs(m / side - 1) <= SHARED_WINDOW:
                    return feats
        feats = self.features(self.views(self.poses), self.taps)
        if self.shared is not None:
            self.shared[(key, side)] = feats
        return feats

    def query_cells(self, feats: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """Each pose's refinement cells, encoded as the store's (dims, h, w)."""
        return [self.store.refine_codec.encode(f) for f in feats[self.refine_tap]]

    def structure_scores(self) -> list[np.ndarray]:
        """The query's orientation field correlated over the store's map at each pose (see
        :meth:`localize.structure.StructureMap.scores`)."""
        return [self.store.structure.scores(query_template(v)) for v in self.views(self.poses, CELLS_PER_WINDOW)]

    def prune(self) -> tuple[int, int]:
        """Keep only the poses worth a forward pass (see :class:`SearchOptions`' ``prune_keep``), ranked
        by the best structure correlation each reaches anywhere on the map; returns (kept, tried).
        Nothing is pruned without refinement, an orientation field, or enough poses."""
        tried, o, sm = len(self.poses), self.options, self.store.structure
        if not o.refine or sm is None or o.prune_keep is None or tried < PRUNE_MIN_POSES:
            return tried, tried
        scores = self.structure_scores()
        best = np.array([float(np.max(s)) if s.size else -np.inf for s in scores])
        order = [int(k) for k in np.argsort(-best)]
        keep = sorted({n for k in order[:o.prune_keep] for n in self._near_poses(k)})
        self.poses, self._structure = [self.poses[k] for k in keep], [scores[k] for k in keep]
        self.pruned = (len(keep), tried)
        return self.pruned

    def run(self) -> list[Candidate]:
        """Every step: the poses pruned, the candidates, refined (with ``refine``: one per place,
        :func:`one_per_place`), the best one's residuals and fine stage."""
        self.prune()
        feats = self.pose_maps()
        cands = self.candidates(feats)
        if self.options.refine:
            qcells = self.query_cells(feats)
            for c in cands:
                self.refine(c, qcells)
            shifted = self.edges(cands)
            cands = one_per_place(cands, self.nms_px)
            found = [c for c in cands if c.refined]
            if self.whole_circle:
                self.context(found)
            if found:
                best = max(found, key=lambda c: c.support)
                if best.offset_px is None:
                    self.residuals(best)
                own = shifted.get(id(best), feats)
                self.fine(best, own[self.fine_tap][0 if id(best) in shifted else best._view]
                          if self.fine_tap in own else None)
        return cands

    def candidates(self, feats: dict[str, torch.Tensor]) -> list[Candidate]:
        """The retrieval's distinct best windows over every pose and, with ``refine`` on a store with an
        orientation field, the structure search's (places to verify: only refinement can)."""
        st = self.store
        codes = st.encode(feats[st.meta.tap].numpy())
        idx, score = st.search(codes, max(4 * self.options.top_k, 20))
        cands = self._distinct(idx, score)
        if st.structure is not None and self.options.refine:
            cands += self._structure_candidates(cands, codes)
        return cands

    def near(self, lon: float, lat: float, radius_m: float) -> Candidate | None:
        """The tracker's step: the image at its one pose, its refinement cells searched within
        ``radius_m`` of a predicted position (lon, lat), with no retrieval (one forward pass). The
        heading and scale left over are estimated from where the query's four quadrants fit
        (:meth:`turn`). Where the window about the prediction reaches past the map, the window is
        cut inwards off the image's centre (:meth:`shifted_view`) to lie inland by the search's
        radius, as far as the image holds it. None when nothing is found inside the search, or no
        window the image holds fits the map there."""
        if not self.options.refine:
            raise QueryError("tracking near a predicted position needs refinement (a backbone with a refine role)")
        st = self.store
        # never narrower than a retrieval candidate's search: the margin (and so the confidence)
        # needs rivals beyond the peak's own cells to mean what it means there
        search_px = max(radius_m / st.gsd_m, 2 * st.meta.stride_px)
        col, row = upper_left(st, lon, lat)
        shift, weight = None, None
        if not window_inland(st, col, row):  # the window about the prediction reaches past the map
            shift = self._inward_shift(self.poses[0], col, row, search_px)
            if shift is None:
                return None
            feats, qcells, weight = self._shifted_cells(self.poses[0], shift)
            col, row = col + shift[0], row + shift[1]
        else:
            feats = self.features(self.views(self.poses), self.taps[1:])
            qcells = self.query_cells(feats)[0]
        x, y = st.georef.window_centre(col, row, st.grid.window_px)
        c = Candidate(st.district, float(x), float(y), float(lon), float(lat), col, row, self.poses[0].heading_deg,
                      0.0, 1, False, retrieved_lon=float(lon), retrieved_lat=float(lat), offset_px=shift)
        self.refine(c, [qcells], search_px, weight)
        if not c.refined:
            return None
        pose = (c.heading_deg, c.scale)
        self.turn(c, qcells, weight)
        # a small residual leaves the fine stage's view as it is (no second forward pass)
        small = abs((c.heading_deg - pose[0] + 180) % 360 - 180) < 2 and abs(c.scale / pose[1] - 1) < 0.02
        self.fine(c, feats[self.fine_tap][0] if self.fine_tap in feats else None, reuse=small)
        return c

    def shifted_view(self, pose: Pose, shift_px: tuple[float, float], size: int | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The query at ``pose`` as the store's window about a point ``shift_px`` map px (right,
        down) from the image's centre, and its pixels on the image (:func:`localize.views.shifted_view`)."""
        return shifted_view(self.image, self.gsd_m * pose.scale, self.store, pose.heading_deg, shift_px, size)

    def _shifted_cells(self, pose: Pose, shift_px: tuple[float, float]
                       ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        """The maps (the taps after the store's own) of the query's window cut ``shift_px`` map px
        from the image's centre at ``pose``, its encoded refinement cells, and the cells' weights
        (0 off the image)."""
        view, on = self.shifted_view(pose, shift_px)
        feats = self.features(view[None], self.taps[1:])
        q = self.store.refine_codec.encode(feats[self.refine_tap][0])
        return feats, q, _cell_weights(on, tuple(q.shape[1:]))

    def farthest_shift(self, pose: Pose, direction: tuple[float, float]) -> float:
        """How far (map px, in refinement cells) the window can be cut from the image's centre along
        the unit ``direction`` and still lie on the image by :data:`MIN_ON_FRAME`."""
        st, step, far = self.store, self.store.reference.cell_px, 0.0
        for k in range(1, int(st.grid.window_px / 2 / step) + 1):
            shift = (k * step * direction[0], k * step * direction[1])
            if share_on_image(self.image.shape, self.gsd_m * pose.scale, st, pose.heading_deg, shift) < MIN_ON_FRAME:
                break
            far = k * step
        return far

    def _inwards(self, pose: Pose, col: float, row: float, reach_px: float
                 ) -> tuple[tuple[float, float], float, float] | None:
        """Which way (a unit vector, map px right and down) and how far (map px) the window at
        upper-left (col, row) must move to lie inland (:func:`inward`, within ``reach_px``), and
        how far along that way the image holds it (:meth:`farthest_shift`); None when it is inland,
        no move within reach takes it there, or the image does not hold the window that far."""
        move = inward(self.store, col, row, reach_px)
        need = math.hypot(*move) if move is not None else 0.0
        if not need:
            return None
        n = (move[0] / need, move[1] / need)
        far = self.farthest_shift(pose, n)
        return (n, need, far) if far >= need else None

    def _inward_shift(self, pose: Pose, col: float, row: float, slack_px: float) -> tuple[float, float] | None:
        """The shift (map px) that takes the window at upper-left (col, row) inland with ``slack_px``
        to spare, as far as the image holds it; None when the image cannot reach inland."""
        way = self._inwards(pose, col, row, self.store.grid.window_px / 2)
        if way is None:
            return None
        n, need, far = way
        s = min(need + slack_px, far)
        return s * n[0], s * n[1]

    def edges(self, cands: list[Candidate]) -> dict[int, dict[str, torch.Tensor]]:
        """Refined candidates on the edge of where windows fit (the :data:`EDGE_TRIES` best supported)
        searched again with the window cut inwards off the image's centre, as far as the frame
        allows (:meth:`shifted`): the place may lie beyond the edge, where no window about the
        image's centre fits. Returns the maps of the views that found them, by candidate id."""
        st = self.store
        edge = sorted((c for c in cands if c.refined and not window_inland(st, c.col, c.row)),
                      key=lambda c: -c.support)[:EDGE_TRIES]
        out = {}
        for c in edge:
            way = self._inwards(self.poses[c._view], c.col, c.row, st.grid.window_px / 4)
            if way is None:
                continue
            n, _, far = way
            # the place lies up to ``far`` beyond the edge: its shifted window between here and ``far`` in
            half = far / 2
            feats = self.shifted(c, (far * n[0], far * n[1]), c.col + half * n[0], c.row + half * n[1],
                                 half + self.search_px)
            if feats is not None:
                out[id(c)] = feats
        return out

    def shifted(self, c: Candidate, shift_px: tuple[float, float], col: float, row: float,
                margin_px: float) -> dict[str, torch.Tensor] | None:
        """Search for candidate ``c`` again with the window cut ``shift_px`` map px from the image's
        centre (at its pose), within ``margin_px`` of the window at upper-left (col, row); the cells
        off the frame weigh nothing. When found (not on the search's edge) ``c`` moves there, the
        shift recorded as its ``offset_px``, and the view's maps are returned; else None."""
        feats, q, weight = self._shifted_cells(self.poses[c._view], shift_px)
        m = self.store.reference.search(q, col, row, margin_px, weight=weight)
        if m is None or m.border:
            return None
        c.offset_px = (float(shift_px[0]), float(shift_px[1]))
        c.peak, c.refined = m.peak, True
        self.place(c, m.col, m.row)
        self._support(c, m.margin)
        return feats

    def turn(self, best: Candidate, qcells: torch.Tensor, weight: torch.Tensor | None = None) -> bool:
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
            wq = None if weight is None else weight[i0:i0 + h2, j0:j0 + w2]
            if wq is not None and float(wq.mean()) < MIN_ON_FRAME:
                return False  # a quadrant mostly off the frame
            m = ref.search(qcells[:, i0:i0 + h2, j0:j0 + w2], best.col + j0 * ref.cell_px,
                           best.row + i0 * ref.cell_px, QUADRANT_SEARCH_PX, weight=wq)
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
        # least squares of a turn, a scale and a shift (4 parameters) on 8 coordinates: the misses'
        # deviation per coordinate over its 4 degrees of freedom (at least FIT_FLOOR_CELLS), across
        # the quadrants' spread about the centre
        sigma = max(math.sqrt(float(np.sum((q - fit) ** 2)) / 4.0), FIT_FLOOR_CELLS * ref.cell_px)
        best.heading_sigma_deg = math.degrees(sigma / (stretch * math.sqrt(float(np.sum(p * p)))))
        return True

    def context(self, found: list[Candidate]) -> None:
        """The best ``context_top`` refined candidates by support gain :data:`CONTEXT_WEIGHT` times
        their context: the image turned north-up at the candidate's pose and the reference map about
        it, as wide as the image's disc, through the store's tap; the cosine of their cells beyond
        the window and on both (see :mod:`localize.context`). Nothing without a reference map or
        when the image's disc reaches too little past the window, nor for a window cut off the
        image's centre (:meth:`edges`: its own cells lie on that ground already)."""
        ref, st = self.reference_map, self.store
        if ref is None or not self.options.context_top:
            return
        g, tap = st.grid, st.meta.tap
        top = sorted((c for c in found if c.offset_px is None), key=lambda c: -c.support)[:self.options.context_top]
        by_scale: dict[float, list[Candidate]] = {}
        for c in top:
            by_scale.setdefault(c.scale, []).append(c)
        # a view size and a batch per scale: the image at each heading, the map about each place
        for scale, group in by_scale.items():
            view = context_view(self.image.shape, self.gsd_m * scale, g.window_px * st.gsd_m, g.input_px,
                                self.backbone.taps[tap].stride)
            if view is None:
                continue
            headings = list(dict.fromkeys(c.heading_deg for c in group))  # candidates at one pose share its view
            maps = [map_context(ref, (c.centred_px[0] + g.window_px / 2, c.centred_px[1] + g.window_px / 2),
                                st.gsd_m, view) for c in group]
            images = [query_context(self.image, self.gsd_m * scale, h, view) for h in headings] + [m[0] for m in maps]
            feats = self.features(np.stack(images), (tap,))[tap]
            for k, (c, (_, on_map)) in enumerate(zip(group, maps)):
                c.context = ring_cosine(feats[headings.index(c.heading_deg)], feats[len(headings) + k],
                                        view.ring & on_map)
                if c.context is not None:
                    c.support += CONTEXT_WEIGHT * c.context

    def fine(self, best: Candidate, own: torch.Tensor | None = None, reuse: bool = False) -> None:
        """Metres: the best candidate's position from :attr:`fine_tap` maps of the query at its
        (estimated) pose (and offset) and of the store's reference map read around it at
        :attr:`fine_scale`, within two refinement cells (skipped when the map is gone). ``own``:
        the query's map at the candidate's view, used at scale 1 when the pose is unchanged (or
        ``reuse``); else the query is read again (one more forward pass)."""
        ref = self.reference_map if self.options.fine else None
        if ref is None:
            return
        g, tap = self.store.grid, self.fine_tap
        pose = Pose(best.heading_deg, best.scale)
        if not self.fits(pose):
            pose = self.poses[best._view]
        size = int(round(g.input_px * self.fine_scale))
        cut = self.shifted_view(pose, best.offset_px, size) if best.offset_px is not None else None
        if own is not None and self.fine_scale == 1 and (reuse or pose == self.poses[best._view]):
            q = own
        else:
            q = self.features(cut[0][None] if cut is not None else self.views([pose], size), (tap,))[tap][0]
        weight = _cell_weights(cut[1], tuple(q.shape[1:])) if cut is not None else None
        q = unit_cells(q)
        m = fine_search(self.backbone, ref, q, best.col, best.row, g.scale * size / g.input_px,
                        2 * self.store.reference.cell_px, tap, weight)
        if m is not None and not m.border:
            self.place(best, m.col, m.row)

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
            if len(kept) == self.options.top_k:
                break
        return kept

    def _structure_candidates(self, found: list[Candidate], codes: np.ndarray) -> list[Candidate]:
        """Up to ``top_k`` places where the query's orientation field correlates best with the
        map's at any pose, none within ``nms_px`` of another candidate or of ``found``; each
        scored by the query's descriptor (at its pose) against the nearest store window. Every
        candidate's structure correlation is recorded."""
        st, sm = self.store, self.store.structure
        if not self._structure:  # else the pruning computed them
            self._structure = self.structure_scores()
        pool = sorted(((pk.score, v, pk) for v, s in enumerate(self._structure)
                       for pk in sm.peaks(s, self.options.top_k, self.nms_px)), key=lambda t: -t[0])
        added: list[Candidate] = []
        half = st.grid.window_px / 2
        for _, v, pk in pool:
            if len(added) == self.options.top_k:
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

    def refine(self, c: Candidate, qcells: list[torch.Tensor], search_px: float | None = None,
               weight: torch.Tensor | None = None) -> None:
        """Search the candidate's neighbourhood (``search_px`` map px around it [default: the
        search's]) with the query at its pose and the poses next to it (``weight``: its cells'
        weights, see :meth:`localize.refine.ReferenceMap.search`); move it to the highest peak
        that is not on the edge of its search, and take that pose's heading and scale."""
        best, view = None, 0
        margin = self.search_px if search_px is None else search_px
        for v in self._near_poses(c._view):
            kernels = self._kernels.setdefault(v, {}) if weight is None else None
            m = self.store.reference.search(qcells[v], c.col, c.row, margin, kernels, weight)
            if m is not None and not m.border and (best is None or m.peak > best.peak):
                best, view = m, v
        if best is not None:
            c._view, c.heading_deg, c.scale = view, self.poses[view].heading_deg, self.poses[view].scale
            c.peak, c.refined = best.peak, True
            self.place(c, best.col, best.row)
            if self._structure:
                c.structure = self._structure_at(c)
            self._support(c, best.margin)

    def _support(self, c: Candidate, margin: float) -> None:
        """A refined candidate's support (its peak's margin, plus a little of its retrieval score and
        structure correlation) and confidence (from the margin)."""
        c.support, c.confidence = margin + self.options.score_weight * c.score, confidence(margin)
        if self._structure:
            c.support += self.options.structure_weight * (c.structure or 0.0)

    def place(self, c: Candidate, col: float, row: float) -> None:
        """Move a candidate's window to upper-left (col, row) map px; its position is the window's
        centre less the candidate's ``offset_px``, the image's centre."""
        st, g = self.store, self.store.grid
        c.col, c.row = col, row
        ucol, urow = c.centred_px
        x, y = st.georef.window_centre(ucol, urow, g.window_px)
        lon, lat = st.georef.lonlat(ucol + g.window_px / 2, urow + g.window_px / 2)
        c.x, c.y, c.lon, c.lat = float(x), float(y), float(lon), float(lat)

    def residuals(self, best: Candidate) -> None:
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
            if not all(self.fits(p) for p in trial):
                continue
            feats = self.features(self.views(trial), (self.refine_tap,))[self.refine_tap]
            peaks = [best.peak]
            moves = []
            for f in feats:
                m = self.store.reference.search(self.store.refine_codec.encode(f), best.col, best.row, near)
                peaks.append(m.peak if m is not None else -np.inf)
                moves.append(m)
            lo, mid, hi = peaks[1], peaks[0], peaks[2]
            if np.isfinite(lo) and np.isfinite(hi):
                off = parabola_offset(lo, mid, hi)
                setattr(best, attr, (base + off * delta) % 360.0 if attr == "heading_deg" else base + off * delta)
                k = int(np.argmax(peaks))
                if k:  # a half-step pose fits better: its position too
                    best.peak = moves[k - 1].peak
                    self.place(best, moves[k - 1].col, moves[k - 1].row)
