"""Retrieval evaluation: random windows of the query maps against the reference stores.

As the paper's section 5.2.1: query windows are cut from the query provider's map at
seeded random positions (fully valid), localized against the district's store, and
their predicted centres compared with their true centres on the WGS84 ellipsoid.
Reported per district: mean, median and 90th-percentile error (m), recall within
25/50/100 m, and the paper's upper-left-corner error, without and with refinement.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from affine import Affine
from rasterio.windows import Window

from geotiles.errors import first_line
from geotiles.geodesy import feature_collection, geodesic_m
from geotiles.maps import DistrictMap, Georef
from geotiles.samplers import RandomSampler

from .backbones import Backbone
from .errors import EmptyEvaluation, QueryError
from .featurestore import FeatureStore
from .locate import Locator
from .queries import QueryImage
from .registry import ROTATE_MODES

#: Recall is reported within these distances (metres).
RECALL_M = (10, 25, 50, 100)
#: A position counts as right within this many metres (for precision and recall by confidence).
RIGHT_M = 25.0
CONFIDENCE_THRESHOLDS = (0.0, 0.2, 0.4, 0.6, 0.8)


@dataclass(frozen=True)
class Protocol:
    """How query windows are posed: ``rotate`` (see :data:`localize.registry.ROTATE_MODES`), the
    heading tolerance of ``tolerance`` mode (degrees), and the largest GSD error told (a fraction).

    Turned or mis-scaled queries are cut wider than the store's window, sqrt(2) windows (707 m
    for 500 m windows; the paper's 333 m / 94 degree camera covers 714 m), so a north-up
    window fits inside at any heading.
    """

    rotate: str = "none"
    heading_tolerance_deg: float = 15.0
    scale_error: float = 0.0

    def check(self) -> None:
        if self.rotate not in ROTATE_MODES:
            raise QueryError(f"unknown rotate mode {self.rotate!r}: use one of {', '.join(ROTATE_MODES)}")
        if not 0 <= self.heading_tolerance_deg <= 180:
            raise QueryError(f"heading tolerance must lie in [0, 180] degrees, got {self.heading_tolerance_deg}")
        if not 0 <= self.scale_error < 0.5:
            raise QueryError(f"scale error must lie in [0, 0.5), got {self.scale_error}")

    @property
    def wide(self) -> bool:
        return self.rotate != "none" or self.scale_error > 0


@dataclass
class PosedQuery:
    """A query window and what the locator is told of it: its heading (None: unknown), the
    tolerances, and its GSD (perhaps wrong); with the truth (heading, GSD)."""

    image: QueryImage
    true_heading_deg: float
    told_heading_deg: float | None
    heading_tolerance_deg: float
    told_gsd_m: float
    scale_tolerance: float


def query_windows(path: str | Path, window_px: int, count: int, seed: int = 0, *, protocol: Protocol = Protocol(),
                  max_masked: float = 0.0) -> Iterator[PosedQuery]:
    """``count`` seeded random query windows of ``window_px`` map px of a query map (fully valid by
    default), posed as ``protocol`` says, each with its true georeferencing."""
    protocol.check()
    side = int(math.ceil(window_px * math.sqrt(2))) if protocol.wide else window_px
    source = 2 * window_px if protocol.rotate != "none" else side  # room to turn ``side`` px to any heading
    rng = np.random.default_rng([seed, 1])
    with DistrictMap(path) as m:
        m.check_square_pixels("query")  # its windows are cut square in pixels
        got = RandomSampler(window=source, count=count, seed=seed, max_masked=max_masked).sample(m.valid_mask())
        for r, c, img, _ in m.windows(got.positions, source):
            heading_deg = float(rng.uniform(0, 360)) if protocol.rotate != "none" else 0.0
            noise = float(rng.uniform(-1, 1))
            factor = 1.0 + protocol.scale_error * float(rng.uniform(-1, 1))
            # the camera's top points to ``heading``: the ground turns the other way in the image
            turn = cv2.getRotationMatrix2D(((source - 1) / 2, (source - 1) / 2), heading_deg, 1.0)
            if heading_deg:
                img = cv2.warpAffine(img, turn, (source, source), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            o = (source - side) / 2
            img = np.ascontiguousarray(img[int(o):int(o) + side, int(o):int(o) + side])
            # image px -> source crop px (corner convention: cv2 rotates about pixel centres)
            a = Affine(*turn[0], *turn[1])
            to_source = Affine.translation(0.5, 0.5) @ ~a @ Affine.translation(-0.5, -0.5) @ Affine.translation(o, o)
            georef = Georef(m.crs, m.window_transform(Window(c, r, source, source)) @ to_source)
            q = QueryImage(img, m.gsd_m, f"{m.path.name}@{c},{r}", georef)
            told = {"none": 0.0, "known": heading_deg, "unknown": None,
                    "tolerance": heading_deg + protocol.heading_tolerance_deg * noise}[protocol.rotate]
            yield PosedQuery(q, heading_deg, told if told is None else told % 360,
                             protocol.heading_tolerance_deg if protocol.rotate == "tolerance" else 0.0,
                             m.gsd_m * factor, protocol.scale_error)


def summarize(errors: Sequence[float]) -> dict:
    """Mean, median, 90th percentile and recalls of errors in metres."""
    e = np.asarray(errors, np.float64)
    if not len(e):
        return {"count": 0}
    return {"count": int(len(e)), "mean_m": float(e.mean()), "median_m": float(np.median(e)),
            "p90_m": float(np.percentile(e, 90)),
            **{f"recall_{m}m": float((e <= m).mean()) for m in RECALL_M}}


def by_confidence(errors: Sequence[float], confidences: Sequence[float | None]) -> list[dict]:
    """Precision (answers kept that are right, within :data:`RIGHT_M`) and recall (right answers
    kept, of all queries) when only answers of at least each confidence threshold are kept."""
    e = np.asarray(errors, np.float64)
    c = np.asarray([-1.0 if v is None else v for v in confidences], np.float64)
    rows = []
    for t in CONFIDENCE_THRESHOLDS:
        kept = c >= t
        right = kept & (e <= RIGHT_M)
        rows.append({"threshold": t, "kept": float(kept.mean()) if len(e) else 0.0,
                     "precision": float(right.sum() / kept.sum()) if kept.any() else None,
                     "recall": float(right.mean()) if len(e) else 0.0})
    return rows


def _angle_error(a: float, b: float) -> float:
    return float(abs((a - b + 180.0) % 360.0 - 180.0))


@dataclass
class DistrictErrors:
    """One district's queries: errors in metres, whether the right district won, per-query
    records, their positions (GeoJSON features) and seconds per query."""

    retrieval: list[float] = field(default_factory=list)
    refined: list[float] = field(default_factory=list)
    upper_left: list[float] = field(default_factory=list)
    district_ok: list[bool] = field(default_factory=list)
    queries: list[dict] = field(default_factory=list)
    features: list[dict] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    asked: int = 0  # query windows asked for
    refused: list[str] = field(default_factory=list)  # why each query that was not evaluated was not

    def extend(self, other: DistrictErrors) -> None:
        for f in ("retrieval", "refined", "upper_left", "district_ok", "queries", "features", "seconds", "refused"):
            getattr(self, f).extend(getattr(other, f))
        self.asked += other.asked

    def row(self, store: FeatureStore | None, refine: bool) -> dict:
        row = {"asked": self.asked, "evaluated": len(self.queries), "refused": self.refused[:10],
               "retrieval": summarize(self.retrieval),
               "district_accuracy": float(np.mean(self.district_ok)) if self.district_ok else None}
        if self.upper_left:
            row["upper_left_error_m"] = summarize(self.upper_left)
        if store is not None:
            row.update(store_bytes_per_patch=store.bytes_per_patch, store_patches=len(store))
        if refine:
            row["refined"] = summarize(self.refined)
            row["by_confidence"] = by_confidence(self.refined, [q["confidence"] for q in self.queries])
            if any(q["heading_error_deg"] is not None for q in self.queries):
                h = [q["heading_error_deg"] for q in self.queries if q["heading_error_deg"] is not None]
                row["heading_error_deg"] = {"median": float(np.median(h)), "p90": float(np.percentile(h, 90))}
        return row


def _evaluate_district(loc: Locator, store: FeatureStore, query_map: str | Path, *, per_district: int, seed: int,
                       refine: bool, protocol: Protocol) -> DistrictErrors:
    """Localize one district's query windows against ``loc``."""
    errs = DistrictErrors(asked=per_district)
    cut = list(query_windows(query_map, store.grid.window_px, per_district, seed, protocol=protocol))
    if len(cut) < per_district:
        side = store.grid.window_px * (2 if protocol.rotate != "none" else math.sqrt(2) if protocol.wide else 1)
        errs.refused += [f"{query_map}: only {len(cut)} fully valid windows of {side:.0f} px to cut"] * (
            per_district - len(cut))
    for pq in cut:
        q = pq.image
        t0 = time.perf_counter()
        try:
            cands = loc.locate(q.rgb, pq.told_gsd_m, pq.told_heading_deg,
                               heading_tolerance_deg=pq.heading_tolerance_deg, scale_tolerance=pq.scale_tolerance)
        except QueryError as exc:
            errs.refused.append(f"{q.name}: {first_line(exc)}")
            continue
        errs.seconds.append(time.perf_counter() - t0)
        best, top = cands[0], max(cands, key=lambda c: c.score)  # refined winner, retrieval's own
        tlon, tlat = q.centre_lonlat()
        found_in = loc.district_for(best)  # a halo's answer may lie in its neighbour
        errs.district_ok.append(found_in == store.district)
        # a wrong district is simply far away: the geodesic distance says how far
        errs.retrieval.append(float(geodesic_m(tlon, tlat, top.retrieved_lon, top.retrieved_lat)))
        told = QueryImage(q.rgb, pq.told_gsd_m, q.name, q.georef)
        feat = loc.position(best, told, retrieval_error_m=errs.retrieval[-1], true_district=store.district,
                            true_heading_deg=pq.true_heading_deg, told_heading_deg=pq.told_heading_deg,
                            true_gsd_m=q.gsd_m)
        props = feat["properties"]
        if "upper_left_error_m" in props:
            errs.upper_left.append(props["upper_left_error_m"])
        if refine:
            errs.refined.append(props["error_m"])
        heading_error = _angle_error(best.heading_deg, pq.true_heading_deg) if best.refined else None
        errs.queries.append({
            "query": q.name, "error_m": props["error_m"], "retrieval_error_m": errs.retrieval[-1],
            "refined": best.refined, "confidence": best.confidence, "support": best.support,
            "structure": best.structure, "source": best.source, "true_heading_deg": pq.true_heading_deg, "heading_deg": best.heading_deg,
            "heading_error_deg": heading_error, "true_scale": q.gsd_m / pq.told_gsd_m, "scale": best.scale,
            "district": found_in, "true_district": store.district,
        })
        errs.features.append(feat)
    return errs


def evaluate_retrieval(pairs: Sequence[tuple[str | Path, str | Path]], backbone: Backbone, *, per_district: int = 20,
                       top_k: int = 10, refine: bool = True, seed: int = 0, classifier=None,
                       protocol: Protocol = Protocol(), fine_scale: float | None = None,
                       log: Callable[[str], None] | None = None) -> dict:
    """Evaluate (store, query map) pairs; returns per-district figures, per-query records and the
    predictions as GeoJSON. ``fine_scale``: see :class:`~localize.locate.Locator`."""
    protocol.check()
    stores = [FeatureStore(s) for s, _ in pairs]
    res: dict = {"districts": {}, "top_k": top_k, "refine": refine, "fine_scale": fine_scale,
                 "per_district": per_district, "seed": seed,
                 "two_stage": classifier is not None, "protocol": asdict(protocol)}
    everything = DistrictErrors()
    # with a classifier, the district is chosen among every store; without, each query is
    # searched in its own district's store (the paper's second stage)
    kw = {"top_k": top_k, "refine": refine, "fine_scale": fine_scale}
    shared = Locator(stores, backbone, classifier, **kw) if classifier is not None else None
    try:
        for (_, qpath), store in zip(pairs, stores):
            loc = shared or Locator([store], backbone, **kw)
            try:
                errs = _evaluate_district(loc, store, qpath, per_district=per_district, seed=seed, refine=refine,
                                          protocol=protocol)
            finally:
                if shared is None:
                    loc.close()
            row = errs.row(store, refine)
            res["districts"][store.district] = row
            everything.extend(errs)
            if log:
                msg = f"{store.district}: retrieval median {row['retrieval'].get('median_m', float('nan')):.1f} m"
                if refine:
                    msg += f", refined median {row['refined'].get('median_m', float('nan')):.1f} m"
                log(msg)
    finally:
        if shared is not None:
            shared.close()
    res["all"] = everything.row(None, refine)
    if not everything.queries:
        why = everything.refused[0] if everything.refused else "no query window"
        raise EmptyEvaluation(f"no query could be evaluated ({everything.asked} asked; first: {why}): use a "
                              "larger query map, a smaller --window store, or --rotate none")
    res["queries"] = everything.queries
    res["seconds_per_query"] = float(np.mean(everything.seconds)) if everything.seconds else None
    res["store"] = {k: getattr(stores[0].meta, k) for k in ("tap", "window_px", "stride_px", "descriptor", "mode")}
    return {"results": res, "positions": feature_collection(everything.features)}


def compare_city_routes(pairs: Sequence[tuple[str | Path, str | Path]], city_index: str | Path, backbone: Backbone,
                        classifier, *, per_district: int = 20, seed: int = 0) -> dict:
    """The two ways to search a city, on the same north-up query windows of every (store, query
    map) pair: the city index at once (FAISS, and exact search over its codes), and the classifier
    then its district's store. Retrieval only (no refinement): district accuracy, errors in
    metres (geodesic, window centres), seconds per query, and the FAISS index's recall of the
    exact top-1 and top-10 on these queries."""
    from .cityindex import CityIndex

    stores = [FeatureStore(s) for s, _ in pairs]
    routes: dict[str, DistrictErrors] = {k: DistrictErrors() for k in ("city_faiss", "city_exact", "classifier")}
    codes = []
    with CityIndex(city_index) as city, Locator(stores, backbone, classifier, top_k=1) as loc:
        for (_, qpath), store in zip(pairs, stores):
            for pq in query_windows(qpath, store.grid.window_px, per_district, seed):
                q = pq.image
                tlon, tlat = q.centre_lonlat()
                t0 = time.perf_counter()
                codes.append(city.encode(q.rgb, q.gsd_m, backbone, 0.0))
                encoded = time.perf_counter() - t0
                for name, exact in (("city_faiss", False), ("city_exact", True)):
                    t0 = time.perf_counter()
                    got = city.matches(codes[-1], k=10, exact=exact)
                    routes[name].seconds.append(encoded + time.perf_counter() - t0)  # both: one forward pass
                    routes[name].district_ok.append(got[0].district == store.district)
                    routes[name].retrieval.append(float(geodesic_m(tlon, tlat, got[0].lon, got[0].lat)))
                t0 = time.perf_counter()
                best = loc.locate(q.rgb, q.gsd_m, 0.0)[0]
                routes["classifier"].seconds.append(time.perf_counter() - t0)
                routes["classifier"].district_ok.append(best.district == store.district)
                routes["classifier"].retrieval.append(float(geodesic_m(tlon, tlat, best.lon, best.lat)))
        at1, at10 = city.recall_vs_exact(np.concatenate(codes))
        index = {k: city.meta[k] for k in ("kind", "nlist", "nprobe", "train_windows", "recall_at_1", "recall_at_10")}
        index["windows"] = len(city)
    return {"per_district": per_district, "seed": seed, "queries": len(codes), "index": index,
            "recall_vs_exact": {"at_1": at1, "at_10": at10},
            "routes": {k: {**v.row(None, False), "seconds_per_query": float(np.mean(v.seconds))}
                       for k, v in routes.items()}}
