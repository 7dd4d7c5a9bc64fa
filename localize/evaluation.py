"""Retrieval evaluation: random windows of the query maps against the reference stores.

As the paper's section 5.2.1: query windows are cut from the query provider's map at
seeded random positions (fully valid), localized against the district's store, and
their predicted centres compared with their true centres on the WGS84 ellipsoid.
Reported per district: mean, median and 90th-percentile error (m), recall within
25/50/100 m, and the paper's upper-left-corner error, without and with refinement.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rasterio.windows import Window

from geotiles.files import atomic_write_text
from geotiles.geodesy import feature_collection, geodesic_m, write_geojson
from geotiles.maps import DistrictMap, Georef
from geotiles.samplers import RandomSampler

from .backbones import Backbone
from .featurestore import FeatureStore
from .locate import Locator
from .queries import QueryImage

RECALL_M = (25, 50, 100)


def query_windows(path: str | Path, window: int, count: int, seed: int = 0,
                  max_masked: float = 0.0) -> Iterator[QueryImage]:
    """``count`` seeded random windows of ``window`` px of a query map, fully valid by default,
    each as a georeferenced :class:`QueryImage`."""
    with DistrictMap(path) as m:
        got = RandomSampler(window=window, count=count, seed=seed, max_masked=max_masked).sample(m.valid_mask())
        for r, c, img, _ in m.windows(got.positions, window):
            yield QueryImage(img, m.gsd_m, f"{m.path.name}@{c},{r}",
                             Georef(m.crs, m.window_transform(Window(c, r, window, window))))


def summarize(errors: Sequence[float]) -> dict:
    """Mean, median, 90th percentile and recalls of errors in metres."""
    e = np.asarray(errors, np.float64)
    if not len(e):
        return {"count": 0}
    return {"count": int(len(e)), "mean_m": float(e.mean()), "median_m": float(np.median(e)),
            "p90_m": float(np.percentile(e, 90)),
            **{f"recall_{m}m": float((e <= m).mean()) for m in RECALL_M}}


@dataclass
class DistrictErrors:
    """One district's queries: errors in metres, whether the right district won, their positions
    (GeoJSON features) and seconds per query."""

    retrieval: list[float] = field(default_factory=list)
    refined: list[float] = field(default_factory=list)
    upper_left: list[float] = field(default_factory=list)
    district_ok: list[bool] = field(default_factory=list)
    features: list[dict] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)

    def row(self, store: FeatureStore, refine: bool) -> dict:
        row = {"retrieval": summarize(self.retrieval), "upper_left_error_m": summarize(self.upper_left),
               "district_accuracy": float(np.mean(self.district_ok)) if self.district_ok else None,
               "store_bytes_per_patch": store.bytes_per_patch, "store_patches": len(store)}
        if refine:
            row["refined"] = summarize(self.refined)
        return row


def _evaluate_district(loc: Locator, store: FeatureStore, query_map: str | Path, *, per_district: int, seed: int,
                       refine: bool) -> DistrictErrors:
    """Localize one district's query windows against ``loc``."""
    errs = DistrictErrors()
    for q in query_windows(query_map, store.grid.window_px, per_district, seed):
        t0 = time.perf_counter()
        cands = loc.locate(q.rgb, q.gsd_m, heading_deg=0.0)
        errs.seconds.append(time.perf_counter() - t0)
        best, top = cands[0], max(cands, key=lambda c: c.score)  # refined winner, retrieval's own
        tlon, tlat = q.centre_lonlat()
        errs.district_ok.append(best.district == store.district)
        # a wrong district is simply far away: the geodesic distance says how far
        errs.retrieval.append(float(geodesic_m(tlon, tlat, top.retrieved_lon, top.retrieved_lat)))
        feat = loc.position(best, q, retrieval_error_m=errs.retrieval[-1], true_district=store.district)
        errs.upper_left.append(feat["properties"]["upper_left_error_m"])
        if refine:
            errs.refined.append(feat["properties"]["error_m"])
        errs.features.append(feat)
    return errs


def evaluate_retrieval(pairs: Sequence[tuple[str | Path, str | Path]], backbone: Backbone, *, per_district: int = 20,
                       top_k: int = 5, refine: bool = True, seed: int = 0, classifier=None,
                       log: Callable[[str], None] | None = None) -> dict:
    """Evaluate (store, query map) pairs; returns per-district figures and the predictions as GeoJSON."""
    stores = [FeatureStore(s) for s, _ in pairs]
    res: dict = {"districts": {}, "top_k": top_k, "refine": refine, "per_district": per_district, "seed": seed,
                 "two_stage": classifier is not None}
    everything = DistrictErrors()
    # with a classifier, the district is chosen among every store; without, each query is
    # searched in its own district's store (the paper's second stage)
    shared = Locator(stores, backbone, classifier, top_k=top_k, refine=refine) if classifier is not None else None
    try:
        for (_, qpath), store in zip(pairs, stores):
            loc = shared or Locator([store], backbone, top_k=top_k, refine=refine)
            try:
                errs = _evaluate_district(loc, store, qpath, per_district=per_district, seed=seed, refine=refine)
            finally:
                if shared is None:
                    loc.close()
            row = errs.row(store, refine)
            res["districts"][store.district] = row
            everything.retrieval += errs.retrieval
            everything.refined += errs.refined
            everything.features += errs.features
            everything.seconds += errs.seconds
            if log:
                msg = f"{store.district}: retrieval median {row['retrieval'].get('median_m', float('nan')):.1f} m"
                if refine:
                    msg += f", refined median {row['refined'].get('median_m', float('nan')):.1f} m"
                log(msg)
    finally:
        if shared is not None:
            shared.close()
    res["all"] = {"retrieval": summarize(everything.retrieval),
                  **({"refined": summarize(everything.refined)} if refine else {})}
    res["seconds_per_query"] = float(np.mean(everything.seconds)) if everything.seconds else None
    res["store"] = {k: stores[0].meta[k] for k in ("tap", "window_px", "stride_px", "descriptor", "mode")}
    return {"results": res, "positions": feature_collection(everything.features)}


def markdown_table(res: dict, title: str) -> str:
    """A table like the paper's Tables 3 and 4: per district, errors in metres."""
    refined = res.get("refine")
    head = "| district | mean (m) | median (m) | p90 (m) | recall 25 / 50 / 100 m |"
    if refined:
        head += " refined mean | refined median | refined p90 | refined recall 25 m |"
    lines = [f"### {title}", "", head, "|" + "---|" * (head.count("|") - 1)]

    def cells(s: dict) -> str:
        if not s.get("count"):
            return "- | - | - | - |"
        return (f"{s['mean_m']:.1f} | {s['median_m']:.1f} | {s['p90_m']:.1f} | "
                f"{s['recall_25m']:.0%} / {s['recall_50m']:.0%} / {s['recall_100m']:.0%} |")

    for name, row in list(res["districts"].items()) + [("**all**", res["all"])]:
        line = f"| {name} | " + cells(row["retrieval"])
        if refined:
            s = row["refined"]
            line += (f" {s['mean_m']:.1f} | {s['median_m']:.1f} | {s['p90_m']:.1f} | {s['recall_25m']:.0%} |"
                     if s.get("count") else " - | - | - | - |")
        lines.append(line)
    return "\n".join(lines) + "\n"


def write_evaluation(r: dict, path: str | Path) -> Path:
    """Write :func:`evaluate_retrieval`'s output: ``path`` (JSON figures), the same name with
    ``.md`` (the table) and ``positions.geojson`` beside it, each atomically."""
    path = Path(path)
    res = r["results"]
    write_geojson(r["positions"], path.with_name("positions.geojson"), overwrite=True)
    atomic_write_text(path.with_suffix(".md"), markdown_table(res, f"{res['store']['tap']}, {res['store']['window_px']} px"))
    atomic_write_text(path, json.dumps(res, indent=2) + "\n")
    return path
