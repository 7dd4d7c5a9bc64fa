"""Benchmark: feature stores and retrieval, in one run, on one synthetic district map.

- dense vs per-patch store build time on the same map (per-patch timed on a random sample
  of windows and scaled to all of them: the full per-patch build is the slow path being
  measured), and how close dense window features are to per-patch ones;
- bytes per patch and retrieval error, compact vs the paper's flat descriptors;
- query latency: backbone plus search, heading known;
- search alone over 100,000 descriptors: exact (numpy) against FAISS IVF;
- peak RSS. ``--full`` instead indexes all seven districts at the paper's Table 1 sizes
  and reports the peak RSS of the whole run.

``--speed`` instead times every search case (north-up; heading within +-15 degrees; GSD off by
10%; heading unknown) by several methods side by side on the same queries, in turns, in one
process: ``--methods`` (default: ``baseline`` = torch fp32 with every pose given the network,
the search before issue 27; ``fast`` = OpenVINO bf16 with the poses pruned by the structure
correlation and, when the heading is unknown, the best candidates verified by the ground beyond
the window, :mod:`localize.context`; ``fast-no-context`` the same without that), on ``--data``
(``naip``: the 2010 map as reference, 2020 as query, 500 m windows;
``joplin``: pre-tornado reference, post-tornado query on its grid, 100 m windows; ``synthetic``:
heliopolis at ``--size``), ``--queries`` per seed of ``--seeds`` (the baseline on
``--baseline-seeds`` only, it is slow). Each method's row: seconds per query (mean, median),
errors (median, p90, recall within 10/25/100 m), poses given the network, and seconds per query
by stage (pose ranking, network, retrieval, refinement, fine stage).

Run: .venv/bin/python benchmarks/retrieval.py [--size 2048] [--full]
     .venv/bin/python benchmarks/retrieval.py --speed --data naip --seeds 0-2 [--cases none,unknown]
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rasterio.windows import Window

from geotiles.maps import DistrictMap


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def district_maps(out: Path, size: int | None, slugs: list[str] | None = None,
                  roles=("reference", "query")) -> dict[str, dict[str, Path]]:
    from geotiles import fetch
    from geotiles.synthetic import city_districts

    suffix = "@full" if size is None else f"@{size}"
    maps: dict[str, dict[str, Path]] = {}
    for d in city_districts("synthetic7", size):
        if slugs and d.slug not in slugs:
            continue
        for role in roles:
            p = out / f"{d.slug}-{role}.tif"
            maps.setdefault(d.slug, {})[role] = p
            if p.is_file():
                continue
            fetch(f"synthetic:synthetic7/{role}{suffix}", p, bbox=d.bbox, zoom=17, crop=True, quiet=True,
                  max_tiles=10_000)
    return maps


def fetch_missing(work: Path) -> None:
    """The seven districts at Table 1 sizes (reference rendering), unless already in ``work``."""
    from geotiles.synthetic import city_districts

    if len(list(work.glob("*-reference.tif"))) < len(city_districts("synthetic7", None)):
        district_maps(work, None, roles=("reference",))


def refinement(b, tmp: Path, store_path: Path, ref: Path, qry: Path, n: int) -> dict:
    """:func:`side_by_side` on the synthetic district and, when ``../shared`` is there, on the
    real NAIP 2010 / 2020 pair (500 m windows, 40 queries)."""
    from localize.featurestore import StoreOptions, build_store

    out = {"synthetic_heliopolis": side_by_side(b, store_path, ref, qry, n)}
    naip = Path(__file__).resolve().parents[2] / "shared" / "data" / "naip"
    if naip.is_dir():
        st = build_store(naip / "m_4709963_se_14_1_20100629.tif", tmp / "naip.h5", b,
                         StoreOptions(window_px=100, stride_px=7), district="naip")
        out["naip_2010_2020"] = side_by_side(b, st.path, naip / "m_4709963_se_14_1_20100629.tif",
                                             naip / "m_4709963_se_14_1_20200831.tif", 40)
    return out


def side_by_side(b, store_path: Path, ref_map: Path, query_map: Path, n: int, seed: int = 0) -> dict:
    """Refined, north-up queries (seeded random windows of the query map), located by this
    project's refinement (its default fine stage, and at ``--fine-scale 2``) and by the previous
    one (``legacy_refinement.py``), in turns: seconds per query and errors (metres) of each."""
    from legacy_refinement import legacy_locate

    from geotiles.geodesy import geodesic_m
    from localize.evaluation import query_windows
    from localize.featurestore import FeatureStore
    from localize.locate import Locator

    out = {"queries": n, "seed": seed}
    with FeatureStore(store_path) as st, DistrictMap(ref_map) as ref, Locator([st], b, refine=True) as loc, \
            Locator([st], b, refine=True, fine_scale=2.0) as loc2:
        qs = list(query_windows(query_map, st.grid.window_px, n, seed))
        for w in (loc, loc2):  # warm up all three
            w.locate(qs[0].image.rgb, qs[0].told_gsd_m, 0.0)
        legacy_locate(st, b, ref, qs[0].image.rgb, qs[0].told_gsd_m)
        times: dict[str, list[float]] = {"new": [], "new_fine_scale_2": [], "previous": []}
        errs: dict[str, list[float]] = {k: [] for k in times}
        for pq in qs:
            q = pq.image
            tlon, tlat = q.centre_lonlat()
            for k, w in (("new", loc), ("new_fine_scale_2", loc2)):
                t = time.perf_counter()
                c = w.locate(q.rgb, pq.told_gsd_m, 0.0)[0]
                times[k].append(time.perf_counter() - t)
                errs[k].append(float(geodesic_m(tlon, tlat, c.lon, c.lat)))
            t = time.perf_counter()
            lon, lat = legacy_locate(st, b, ref, q.rgb, pq.told_gsd_m)
            times["previous"].append(time.perf_counter() - t)
            errs["previous"].append(float(geodesic_m(tlon, tlat, lon, lat)))
    for k in times:
        e = np.array(errs[k])
        out[k] = {"seconds_per_query": round(float(np.median(times[k])), 3), "median_m": round(float(np.median(e)), 2),
                  "p90_m": round(float(np.percentile(e, 90)), 1), "recall_10m": round(float(np.mean(e <= 10)), 3),
                  "recall_100m": round(float(np.mean(e <= 100)), 3)}
    out["speedup"] = round(out["previous"]["seconds_per_query"] / out["new"]["seconds_per_query"], 2)
    return out


#: --speed's cases: (evaluate-retrieval's --rotate, --scale-error).
SPEED_CASES = {"none": ("none", 0.0), "tolerance": ("tolerance", 0.0), "scale": ("none", 0.1),
               "unknown": ("unknown", 0.0)}
#: --speed's methods: name -> (runtime, precision, pose pruning, context: the ground beyond the window
#: verifying the best candidates when the heading is unknown, :mod:`localize.context`).
SPEED_METHODS = {"baseline": ("torch", "fp32", False, False), "fast": ("openvino", "bf16", True, True),
                 "torch-bf16": ("torch", "bf16", True, True), "openvino-fp32": ("openvino", "fp32", True, True),
                 "fast-all-poses": ("openvino", "bf16", False, True),
                 "fast-no-context": ("openvino", "bf16", True, False)}


class StageClock:
    """Exclusive seconds per stage: each wrapped function's time less that of wrapped calls inside it."""

    STAGES = {"network": ("localize.backbones", "Backbone", "multi_features"),
              "pose ranking": ("localize.search", "DistrictSearch", "prune"),
              "retrieval": ("localize.search", "DistrictSearch", "candidates"),
              "refinement": ("localize.search", "DistrictSearch", "refine"),
              "residuals": ("localize.search", "DistrictSearch", "residuals"),
              "fine stage": ("localize.search", "DistrictSearch", "fine")}

    def __init__(self) -> None:
        import importlib

        self.seconds: dict[str, float] = {k: 0.0 for k in self.STAGES}
        self._stack: list[float] = []
        for stage, (mod, cls, name) in self.STAGES.items():
            owner = getattr(importlib.import_module(mod), cls)
            setattr(owner, name, self._wrap(stage, getattr(owner, name)))

    def _wrap(self, stage: str, f):
        def timed(*a, **k):
            self._stack.append(0.0)
            t = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                total = time.perf_counter() - t
                inner = self._stack.pop()
                self.seconds[stage] += total - inner
                if self._stack:
                    self._stack[-1] += total
        return timed

    def take(self) -> dict[str, float]:
        out, self.seconds = self.seconds, {k: 0.0 for k in self.STAGES}
        return out


def on_grid(src_path: Path, grid_path: Path, out: Path) -> None:
    """``src_path`` warped (bilinear) onto ``grid_path``'s grid, masked where it has no pixels."""
    import rasterio
    from rasterio.warp import Resampling, reproject

    with rasterio.open(src_path) as src, rasterio.open(grid_path) as g:
        rgb = np.zeros((3, g.height, g.width), np.uint8)
        cover = np.zeros((g.height, g.width), np.uint8)
        kw = dict(src_transform=src.transform, src_crs=src.crs, dst_transform=g.transform, dst_crs=g.crs)
        reproject(src.read((1, 2, 3)), rgb, resampling=Resampling.bilinear, **kw)
        reproject(np.full((src.height, src.width), 255, np.uint8), cover, resampling=Resampling.nearest,
                  dst_nodata=0, **kw)
        profile = {**g.profile, "count": 3, "dtype": "uint8", "nodata": None}
    with rasterio.open(out, "w", **profile) as dst:
        dst.write(rgb)
        dst.write_mask(cover)


def speed_data(name: str, tmp: Path, b, size: int) -> tuple[Path, Path]:
    """(store, query map) of ``--speed``'s data ``name``, built in ``tmp``."""
    from localize.featurestore import StoreOptions, build_store

    shared = Path(__file__).resolve().parents[2] / "shared" / "data"
    if name == "naip":
        ref, qry = shared / "naip" / "m_4709963_se_14_1_20100629.tif", shared / "naip" / "m_4709963_se_14_1_20200831.tif"
        opts = StoreOptions(window_px=100, stride_px=7)
    elif name == "joplin":
        ref, qry = shared / "joplin" / "joplin_pre_tile_337-9136.tif", tmp / "joplin-post-on-pre.tif"
        if not qry.is_file():
            on_grid(shared / "joplin" / "joplin_post_tile_31500-5137.tif", ref, qry)
        opts = StoreOptions(window_px=167, stride_px=8)  # 100 m windows at 0.6 m/px
    else:
        maps = district_maps(tmp, size, ["heliopolis"])["heliopolis"]
        ref, qry, opts = maps["reference"], maps["query"], StoreOptions()
    store = tmp / f"speed-{name}.h5"
    if not store.is_file():
        build_store(ref, store, b, opts, district=name)
    return store, qry


def speed(a, tmp: Path) -> dict:
    """``--speed``: see the module's docstring."""
    import dataclasses

    from geotiles.geodesy import geodesic_m
    from localize.backbones import load_backbone
    from localize.evaluation import Protocol, query_windows
    from localize.featurestore import FeatureStore
    from localize.locate import Locator

    clock = StageClock()
    methods = {m: SPEED_METHODS[m] for m in a.methods.split(",")}
    backbones = {(rt, pr): load_backbone("vgg16", runtime=rt, precision=pr) for rt, pr, _, _ in methods.values()}
    out: dict = {"methods": {m: dict(zip(("runtime", "precision", "prune", "context"), v)) for m, v in methods.items()},
                 "queries_per_seed": a.queries, "seeds": a.seeds, "baseline_seeds": a.baseline_seeds,
                 "cpu_threads": torch.get_num_threads(), "data": {}}
    for data in a.data.split(","):
        store_path, qmap = speed_data(data, tmp, backbones[("torch", "fp32")] if ("torch", "fp32") in backbones
                                      else load_backbone("vgg16"), a.size)
        res: dict = {"store": str(store_path.name), "query_map": str(qmap.name), "cases": {}}
        with FeatureStore(store_path) as st:
            locs = {}
            for m, (rt, pr, prune, context) in methods.items():
                loc = Locator([st], backbones[(rt, pr)], refine=True)
                if not prune:
                    loc.options = dataclasses.replace(loc.options, prune_keep=None)
                if not context:
                    loc.options = dataclasses.replace(loc.options, context_top=0)
                locs[m] = loc
            for case in a.cases.split(","):
                rotate, scale_error = SPEED_CASES[case]
                rec = {m: {"seconds": [], "errors": [], "poses": [], "stages": []} for m in methods}
                for seed in a.seeds:
                    qs = list(query_windows(qmap, st.grid.window_px, a.queries, seed,
                                            protocol=Protocol(rotate=rotate, scale_error=scale_error)))
                    for m, loc in locs.items():  # warm up: graphs exported and compiled, maps read
                        loc.locate(qs[0].image.rgb, qs[0].told_gsd_m, qs[0].told_heading_deg,
                                   heading_tolerance_deg=qs[0].heading_tolerance_deg,
                                   scale_tolerance=qs[0].scale_tolerance)
                    clock.take()
                    for pq in qs:
                        tlon, tlat = pq.image.centre_lonlat()
                        for m, loc in locs.items():
                            if m == "baseline" and seed not in a.baseline_seeds:
                                continue
                            searches = []
                            real = loc.search
                            loc.search = lambda *x, _r=real, **k: searches.append(_r(*x, **k)) or searches[-1]
                            t = time.perf_counter()
                            c = loc.locate(pq.image.rgb, pq.told_gsd_m, pq.told_heading_deg,
                                           heading_tolerance_deg=pq.heading_tolerance_deg,
                                           scale_tolerance=pq.scale_tolerance)[0]
                            rec[m]["seconds"].append(time.perf_counter() - t)
                            del loc.search
                            rec[m]["stages"].append(clock.take())
                            rec[m]["poses"].append(sum(s.pruned[0] for s in searches))
                            rec[m]["errors"].append(float(geodesic_m(tlon, tlat, c.lon, c.lat)))
                res["cases"][case] = {m: speed_row(r) for m, r in rec.items() if r["seconds"]}
                print(json.dumps({"data": data, "case": case, **res["cases"][case]}), flush=True)
            for loc in locs.values():
                loc.close()
        out["data"][data] = res
    return out


def speed_row(r: dict) -> dict:
    e, s = np.array(r["errors"]), np.array(r["seconds"])
    return {"queries": len(e), "seconds_mean": round(float(s.mean()), 3), "seconds_median": round(float(np.median(s)), 3),
            "median_m": round(float(np.median(e)), 2), "p90_m": round(float(np.percentile(e, 90)), 1),
            **{f"recall_{k}m": round(float(np.mean(e <= k)), 3) for k in (10, 25, 100)},
            "network_poses_mean": round(float(np.mean(r["poses"])), 1),
            "stage_seconds": {k: round(float(np.mean([x[k] for x in r["stages"]])), 3) for k in StageClock.STAGES}}


def main() -> None:
    from flight import (
        seeds_arg,  # benchmarks/flight.py's (this script's folder is on sys.path)
    )

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=2048, help="District edge, px.")
    ap.add_argument("--patch-sample", type=int, default=40, help="Windows timed in per-patch mode.")
    ap.add_argument("--small", type=int, default=1024, help="District edge (px) of the whole per-patch store.")
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--full", action="store_true", help="Index all seven districts at Table 1 sizes.")
    ap.add_argument("--workdir", default=None, help="With --full or --speed: keep (and reuse) the rendered maps and stores here.")
    ap.add_argument("--refinement-only", action="store_true",
                    help="Only the refinement side by side with the previous method.")
    ap.add_argument("--speed", action="store_true", help="Every search case by several methods, side by side.")
    ap.add_argument("--data", default="naip", help="--speed: naip, joplin, synthetic (comma-separated).")
    ap.add_argument("--cases", default=",".join(SPEED_CASES), help="--speed: " + ", ".join(SPEED_CASES) + ".")
    ap.add_argument("--methods", default="baseline,fast", help="--speed: " + ", ".join(SPEED_METHODS) + ".")
    ap.add_argument("--seeds", type=seeds_arg, default=[0, 1, 2], help="--speed: query seeds, 0-2 or 0,2.")
    ap.add_argument("--baseline-seeds", type=seeds_arg, default=[0], help="--speed: seeds the baseline runs.")
    a = ap.parse_args()
    if a.speed:
        work = Path(a.workdir) if a.workdir else Path(tempfile.mkdtemp(prefix="dus-speed-"))
        work.mkdir(parents=True, exist_ok=True)
        print(json.dumps(speed(a, work), indent=2))
        return

    from localize.backbones import load_backbone
    from localize.evaluation import evaluate_retrieval
    from localize.features import Grid, dense_features, patch_features
    from localize.featurestore import FeatureStore, StoreOptions, build_store
    from localize.locate import Locator
    from localize.views import to_network

    b = load_backbone("vgg16")
    tmp = Path(tempfile.mkdtemp(prefix="dus-bench-"))
    out: dict = {"backbone": b.describe()}
    if a.full:
        import multiprocessing as mp

        work = Path(a.workdir) if a.workdir else tmp
        work.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        # rendering the city is not indexing: it runs in its own process, so this one's peak RSS
        # is the indexing's alone
        child = mp.get_context("spawn").Process(target=fetch_missing, args=(work,))
        child.start()
        child.join()
        out["fetch_s"] = round(time.perf_counter() - t, 1)
        out["districts"] = {}
        out["rss_mb_before_indexing"] = round(rss_mb())
        for path in sorted(work.glob("*-reference.tif")):
            slug = path.name[: -len("-reference.tif")]
            t = time.perf_counter()
            s = build_store(path, work / f"{slug}.h5", b, district=slug, overwrite=True)
            with DistrictMap(path) as dm:
                shape = [dm.width, dm.height]
            out["districts"][slug] = {"map_px": shape, "windows": s.patches, "seconds": round(time.perf_counter() - t, 1),
                                      "store_mb": round(s.path.stat().st_size / 2 ** 20, 1), "rss_mb_so_far": round(rss_mb())}
        out["peak_rss_mb"] = round(rss_mb())
        print(json.dumps(out, indent=2))
        return

    maps = district_maps(tmp, a.size, ["heliopolis"])["heliopolis"]
    ref, qry = maps["reference"], maps["query"]
    t = time.perf_counter()
    dense = build_store(ref, tmp / "dense.h5", b, district="heliopolis")
    t_dense = time.perf_counter() - t
    if a.refinement_only:
        out["refinement_side_by_side"] = refinement(b, tmp, dense.path, ref, qry, a.queries)
        print(json.dumps(out, indent=2))
        return
    g = Grid(500, 224, 16)
    with FeatureStore(dense.path) as st, DistrictMap(ref) as m:
        rng = np.random.default_rng(0)
        pick = rng.choice(len(st), min(a.patch_sample, len(st)), replace=False)
        t = time.perf_counter()
        per = patch_features(b, m, g, "block4_pool", st.cells[pick]).astype(np.float32)
        t_patch_each = (time.perf_counter() - t) / len(pick)
        fmap = dense_features(b, m, g, "block4_pool")
        n = g.window_cells
        cos = [float(np.dot(fmap[:, r:r + n, c:c + n].astype(np.float32).ravel(), p.ravel())
                     / np.linalg.norm(fmap[:, r:r + n, c:c + n].astype(np.float32)) / np.linalg.norm(p))
               for (r, c), p in zip(st.cells[pick], per)]
    out["store_build"] = {"map_px": a.size, "windows": dense.patches, "stride_px": round(dense.stride_px, 1),
                          "dense_s": round(t_dense, 1), "patch_s_per_window": round(t_patch_each, 3),
                          "patch_s_all_windows_scaled": round(t_patch_each * dense.patches, 1),
                          "dense_speedup": round(t_patch_each * dense.patches / t_dense, 1),
                          "dense_vs_patch_feature_cosine_mean": round(float(np.mean(cos)), 3),
                          "dense_vs_patch_feature_cosine_min": round(float(np.min(cos)), 3)}

    # a whole per-patch store, and a dense one, of a smaller district (the per-patch build is slow)
    (tmp / "small").mkdir()
    small = district_maps(tmp / "small", a.small, ["heliopolis"])["heliopolis"]
    t = time.perf_counter()
    patch_store = build_store(small["reference"], tmp / "patch-small.h5", b, StoreOptions(mode="patch"), district="heliopolis")
    t_patch_small = time.perf_counter() - t
    t = time.perf_counter()
    dense_small = build_store(small["reference"], tmp / "dense-small.h5", b, district="heliopolis")
    t_dense_small = time.perf_counter() - t
    out["store_build"]["whole_per_patch_store"] = {"map_px": a.small, "windows": dense_small.patches, "dense_s": round(t_dense_small, 1),
                                        "patch_s": round(t_patch_small, 1),
                                        "dense_speedup": round(t_patch_small / t_dense_small, 1)}
    flat = build_store(ref, tmp / "flat.h5", b, StoreOptions(descriptor="flat"), district="heliopolis")
    ev = {}
    for name, path, q in (("compact_dense", dense.path, qry), ("flat_dense", flat.path, qry),
                          ("compact_dense_small_map", dense_small.path, small["query"]),
                          ("compact_patch_small_map", patch_store.path, small["query"])):
        r = evaluate_retrieval([(path, q)], b, per_district=a.queries, refine=False)["results"]
        ev[name] = {"mean_m": round(r["all"]["retrieval"]["mean_m"], 1), "median_m": round(r["all"]["retrieval"]["median_m"], 1),
                    "bytes_per_patch": r["districts"]["heliopolis"]["store_bytes_per_patch"]}
    ev["bytes_ratio_paper_vs_compact"] = round(100_352 * 4 / ev["compact_dense"]["bytes_per_patch"], 1)
    r = evaluate_retrieval([(dense.path, qry)], b, per_district=a.queries, refine=True)["results"]
    ev["compact_dense_refined"] = {"mean_m": round(r["all"]["refined"]["mean_m"], 1),
                                   "median_m": round(r["all"]["refined"]["median_m"], 1),
                                   "seconds_per_query": round(r["seconds_per_query"], 2)}
    out["retrieval"] = ev
    out["refinement_side_by_side"] = refinement(b, tmp, dense.path, ref, qry, a.queries)

    with FeatureStore(dense.path) as st, Locator([st], b) as loc, DistrictMap(qry) as m:
        rgb, _ = m.read(Window(100, 100, 500, 500))
        img = rgb.transpose(1, 2, 0).copy()
        gsd = st.gsd_m
        loc.locate(img, gsd, 0.0)
        ts, tb = [], []
        for _ in range(10):
            t = time.perf_counter()
            x = to_network(img, gsd, st, 0.0)
            f = b.features(torch.from_numpy(x.transpose(2, 0, 1).copy())[None], "block4_pool").numpy()
            tb.append(time.perf_counter() - t)
            t = time.perf_counter()
            st.search(st.encode(f), 5)
            ts.append(time.perf_counter() - t)
        out["query_latency_ms"] = {"backbone": round(1000 * float(np.median(tb)), 1),
                                   "encode_and_search": round(1000 * float(np.median(ts)), 2),
                                   "total": round(1000 * float(np.median(tb) + np.median(ts)), 1)}
        # 100,000 descriptors: the store's, repeated with noise
        base = st.descriptors
    rng = np.random.default_rng(1)
    big = np.tile(base, (-(-100_000 // len(base)), 1))[:100_000]
    big = big + rng.normal(0, 0.02, big.shape).astype(np.float32)
    big /= np.linalg.norm(big, axis=1, keepdims=True)
    q = big[rng.choice(len(big), 50, replace=False)] + rng.normal(0, 0.01, (50, big.shape[1])).astype(np.float32)
    t_exact, hits = [], []
    for v in q:
        t = time.perf_counter()
        s = big @ v
        i = np.argpartition(-s, 5)[:5]
        i = i[np.argsort(-s[i])]
        t_exact.append(time.perf_counter() - t)
        hits.append(i[0])
    import faiss

    from localize.featurestore import faiss_index_bytes

    t = time.perf_counter()
    index = faiss.deserialize_index(faiss_index_bytes(big, "ivf", True))
    t_train = time.perf_counter() - t
    index.nprobe = 16
    t_faiss, agree = [], 0
    for v, h in zip(q, hits):
        t = time.perf_counter()
        _, i = index.search(v[None], 5)
        t_faiss.append(time.perf_counter() - t)
        agree += int(i[0, 0] == h)
    out["search_100k"] = {"dims": int(big.shape[1]), "exact_ms": round(1000 * float(np.median(t_exact)), 2),
                          "faiss_ivf_ms": round(1000 * float(np.median(t_faiss)), 3),
                          "faiss_top1_agreement": agree / len(q), "faiss_build_s": round(t_train, 1)}
    out["peak_rss_mb"] = round(rss_mb())
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
