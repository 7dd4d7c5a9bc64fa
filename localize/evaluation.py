"""Retrieval evaluation: jittered query windows of the query maps against the reference stores.

As the paper's section 5.2.1: query windows are cut from the query provider's map at
seeded random positions (fully valid), localized against the district's store, and
their predicted centres compared with their true centres on the WGS84 ellipsoid.
Reported per district: mean, median and 90th-percentile error (m), recall within
25/50/100 m, and the paper's upper-left-pixel error, without and with refinement.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import rasterio
from rasterio.windows import Window

from .backbones import Backbone
from .featurestore import FeatureStore
from .geo import feature_collection, geodesic_m, to_lonlat
from .locate import Locator

RECALL_M = (25, 50, 100)


def query_windows(path: str | Path, window: int, count: int, seed: int = 0,
                  max_masked: float = 0.0) -> list[tuple[np.ndarray, float, float]]:
    """``count`` seeded random windows (image (w, w, 3), upper-left col, row) of a query map."""
    rng = np.random.default_rng(seed)
    out = []
    with rasterio.open(path) as ds:
        tries = 0
        while len(out) < count and tries < 50 * count:
            tries += 1
            c, r = int(rng.integers(0, ds.width - window + 1)), int(rng.integers(0, ds.height - window + 1))
            w = Window(c, r, window, window)
            if (ds.read_masks(1, window=w) == 0).mean() > max_masked:
                continue
            out.append((ds.read((1, 2, 3), window=w).transpose(1, 2, 0), float(c), float(r)))
    return out


def summarize(errors: Sequence[float]) -> dict:
    e = np.asarray(errors, np.float64)
    if not len(e):
        return {"count": 0}
    return {"count": int(len(e)), "mean_m": float(e.mean()), "median_m": float(np.median(e)),
            "p90_m": float(np.percentile(e, 90)),
            **{f"recall_{m}m": float((e <= m).mean()) for m in RECALL_M}}


def evaluate_retrieval(pairs: Sequence[tuple[str | Path, str | Path]], backbone: Backbone, *, per_district: int = 20,
                       top_k: int = 5, refine: bool = True, seed: int = 0, classifier=None,
                       log: Callable[[str], None] | None = None) -> dict:
    """Evaluate (store, query map) pairs; returns per-district figures and the predictions as GeoJSON."""
    from geotiles.patches import ground_m_per_px

    stores = [FeatureStore(s) for s, _ in pairs]
    res: dict = {"districts": {}, "top_k": top_k, "refine": refine, "per_district": per_district, "seed": seed,
                 "two_stage": classifier is not None}
    features = []
    all_ret, all_ref, times = [], [], []
    # with a classifier, the district is chosen among every store; without, each query is
    # searched in its own district's store (the paper's second stage)
    shared = Locator(stores, backbone, classifier, top_k=top_k, refine=refine) if classifier is not None else None
    try:
        for (_, qpath), store in zip(pairs, stores):
            loc = shared or Locator([store], backbone, top_k=top_k, refine=refine)
            g = store.grid
            with rasterio.open(qpath) as ds:
                gsd, crs, tr = ground_m_per_px(ds), ds.crs, ds.transform
            e_ret, e_ref, e_ul, district_ok = [], [], [], []
            for img, c, r in query_windows(qpath, g.window_px, per_district, seed):
                tlon, tlat = (float(v) for v in to_lonlat(crs, *(tr @ (c + g.window_px / 2, r + g.window_px / 2))))
                ulon, ulat = (float(v) for v in to_lonlat(crs, *(tr @ (c, r))))
                t0 = time.perf_counter()
                cands = loc.locate(img, gsd, heading_deg=0.0)
                times.append(time.perf_counter() - t0)
                best, top = cands[0], max(cands, key=lambda c: c.score)  # refined winner, retrieval's own
                district_ok.append(best.district == store.district)
                # a wrong district is simply far away: the geodesic distance says how far
                e_ret.append(float(geodesic_m(tlon, tlat, top.retrieved_lon, top.retrieved_lat)))
                err = float(geodesic_m(tlon, tlat, best.lon, best.lat))
                bs = loc.stores[best.district]
                plon, plat = to_lonlat(bs.meta["crs"], *(bs.transform @ (best.col, best.row)))
                e_ul.append(float(geodesic_m(ulon, ulat, plon, plat)))
                if refine:
                    e_ref.append(err)
                props = {**best.to_dict(), "true_lon": tlon, "true_lat": tlat, "error_m": err,
                         "retrieval_error_m": e_ret[-1], "upper_left_error_m": e_ul[-1], "true_district": store.district}
                features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [best.lon, best.lat]},
                                 "properties": props})
            if shared is None:
                loc.close()
            row = {"retrieval": summarize(e_ret), "upper_left_px_error": summarize(e_ul),
                   "district_accuracy": float(np.mean(district_ok)) if district_ok else None,
                   "store_bytes_per_patch": store.bytes_per_patch, "store_patches": len(store)}
            if refine:
                row["refined"] = summarize(e_ref)
            res["districts"][store.district] = row
            all_ret += e_ret
            all_ref += e_ref
            if log:
                msg = f"{store.district}: retrieval median {row['retrieval'].get('median_m', float('nan')):.1f} m"
                if refine:
                    msg += f", refined median {row['refined'].get('median_m', float('nan')):.1f} m"
                log(msg)
    finally:
        if shared is not None:
            shared.close()
    res["all"] = {"retrieval": summarize(all_ret), **({"refined": summarize(all_ref)} if refine else {})}
    res["seconds_per_query"] = float(np.mean(times)) if times else None
    res["store"] = {k: stores[0].meta[k] for k in ("tap", "window_px", "stride_px", "descriptor", "mode")}
    return {"results": res, "positions": feature_collection(features)}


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
    import json

    from geotiles.files import atomic_write_bytes

    from .geo import write_geojson

    path = Path(path)
    res = r["results"]
    write_geojson(r["positions"], path.with_name("positions.geojson"), overwrite=True)
    atomic_write_bytes(path.with_suffix(".md"),
                       markdown_table(res, f"{res['store']['tap']}, {res['store']['window_px']} px").encode())
    atomic_write_bytes(path, (json.dumps(res, indent=2) + "\n").encode())
    return path
