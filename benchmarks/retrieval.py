"""Benchmark: feature stores and retrieval, in one run, on one synthetic district map.

- dense vs per-patch store build time on the same map (per-patch timed on a random sample
  of windows and scaled to all of them: the full per-patch build is the slow path being
  measured), and how close dense window features are to per-patch ones;
- bytes per patch and retrieval error, compact vs the paper's flat descriptors;
- query latency: backbone plus search, heading known;
- search alone over 100,000 descriptors: exact (numpy) against FAISS IVF;
- peak RSS. ``--full`` instead indexes all seven districts at the paper's Table 1 sizes
  and reports the peak RSS of the whole run.

Run: .venv/bin/python benchmarks/retrieval.py [--size 2048] [--full]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=2048, help="District edge, px.")
    ap.add_argument("--patch-sample", type=int, default=40, help="Windows timed in per-patch mode.")
    ap.add_argument("--small", type=int, default=1024, help="District edge (px) of the whole per-patch store.")
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--full", action="store_true", help="Index all seven districts at Table 1 sizes.")
    ap.add_argument("--workdir", default=None, help="With --full: keep (and reuse) the rendered maps here.")
    ap.add_argument("--refinement-only", action="store_true",
                    help="Only the refinement side by side with the previous method.")
    a = ap.parse_args()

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
