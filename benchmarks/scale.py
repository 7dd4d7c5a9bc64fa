"""Benchmark: `dus build` in one process and on a Dask LocalCluster of 1 and 2 workers, the cost
of each stage's blocks, and the scheduler's overhead per task.

Data: the built-in synthetic city (`synthetic7`), ``--districts`` districts of ``--size`` px at
zoom 17 (1.03 m/px on the ground), stages fetch, patches and index (VGG16 block4_pool dense
stores, packaged weights). Each build starts from an empty catalog and tile cache, so every
run renders, cuts and computes the same work. Per-block costs are timed in this process, one
block at a time, on blocks of the one-process build's maps: fetch bands of 4 tile rows (the
synthetic source renders its tiles: a real provider's cost is the network's), patch blocks of
256 windows, store blocks of the dense pass (40 x 40 block4 cells with their halo). The
scheduler's overhead is the wall time per task of ``--tasks`` no-op tasks on the 2-worker
cluster. Prints one JSON object; ``docs/scale.md`` uses its figures.

``--routes CATALOG`` instead compares the two ways to search a whole city on a built catalog
with a classifier (the demo's: ``demo-out/catalog``): it builds the catalog's ``city-index``
stage (recorded in that catalog) and runs :func:`localize.evaluation.compare_city_routes` for
each seed of ``--seeds`` (``--per-district`` north-up query windows of every query map).

Run: .venv/bin/python benchmarks/scale.py [--districts 2] [--size 1536]
     .venv/bin/python benchmarks/scale.py --routes demo-out/catalog [--per-district 10] [--seeds 0,1,2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

STAGES = ["fetch", "patches", "index"]


def _noop(i: int) -> int:
    return i


def timed_build(root: Path, districts: list[str], size: int, **cluster) -> dict:
    from catalog.build import build
    from catalog.store import DistrictCatalog

    shutil.rmtree(root, ignore_errors=True)
    os.environ["DUS_CACHE_DIR"] = str(root.parent / f"cache-{root.name}")
    shutil.rmtree(os.environ["DUS_CACHE_DIR"], ignore_errors=True)
    DistrictCatalog.init(root, "synthetic7", size_px=size)
    per = {}
    t0 = time.perf_counter()
    if cluster:  # one cluster for the three stages, its start-up timed apart
        from catalog.cluster import cluster_client

        with cluster_client(**cluster) as client:
            per["cluster_start_s"] = time.perf_counter() - t0
            for st in STAGES:
                t = time.perf_counter()
                build(root, stages=[st], districts=districts, client=client)
                per[f"{st}_s"] = time.perf_counter() - t
    else:
        for st in STAGES:
            t = time.perf_counter()
            build(root, stages=[st], districts=districts, jobs=1)
            per[f"{st}_s"] = time.perf_counter() - t
    per["total_s"] = time.perf_counter() - t0
    return per


def block_costs(root: Path, district: str) -> dict:
    """Seconds per block of each stage (and per unit), timed here one block at a time."""
    import numpy as np
    from shapely.geometry import shape

    from catalog.build import INDEX_PARAMS, PATCH_PARAMS, on_ground
    from catalog.store import DistrictCatalog
    from geotiles.ingest import fetch_band, fetch_bands, plan_fetch
    from geotiles.patches import PatchOptions, patch_bands, planned, write_patch_band
    from localize.backbones import load_backbone
    from localize.featurestore import StoreOptions, store_blocks, write_store_block

    d = DistrictCatalog.open(root).district(district)
    ref = d.artefacts["reference-map"].path
    scratch = Path(tempfile.mkdtemp(dir=root))
    out: dict = {}
    plan = plan_fetch(d.providers["reference"], scratch / "x.tif", area=shape(d.geometry), zoom=d.zoom, crop=True)
    bands = fetch_bands(plan, 4)
    fetch_band(plan, bands[0], scratch / "warm.tif")  # the synthetic scene is drawn once per process
    t = time.perf_counter()
    tiles = 0
    for i, b in enumerate(bands):
        fetch_band(plan, b, scratch / f"f{i}.tif")
        tiles += (b[1] - b[0]) * plan.tiles.width
    s = time.perf_counter() - t
    out["fetch"] = {"blocks": len(bands), "s_per_block": s / len(bands), "s_per_tile": s / tiles, "tiles": tiles,
                    "source": "synthetic renderer (a real provider: network bound)"}
    p = on_ground(ref, PATCH_PARAMS["reference"], ("window", "stride", "jitter"))
    opts = PatchOptions(**p)
    with planned([ref], [district], opts) as pl:
        pb = patch_bands(pl.count, 256)
    t = time.perf_counter()
    n = sum(write_patch_band([ref], scratch / f"p{i}.h5", b, opts, [district]) for i, b in enumerate(pb))
    s = time.perf_counter() - t
    out["patches"] = {"blocks": len(pb), "s_per_block": s / len(pb), "s_per_window": s / n, "windows": n,
                      "window_px": p["window"], "resize_px": p["resize"]}
    vgg = load_backbone("vgg16", "auto")
    q = on_ground(ref, INDEX_PARAMS, ("window", "stride"))
    sb = store_blocks(ref, StoreOptions(window_px=q["window"]))
    write_store_block(ref, scratch / "warm.npz", vgg, sb[0], StoreOptions(window_px=q["window"]))
    t = time.perf_counter()
    cells = 0
    for i, b in enumerate(sb):
        write_store_block(ref, scratch / f"s{i}.npz", vgg, b, StoreOptions(window_px=q["window"]))
        cells += (b[1] - b[0]) * (b[3] - b[2])
    s = time.perf_counter() - t
    import rasterio

    with rasterio.open(ref) as ds:
        gsd = 1.032  # zoom 17 at the synthetic city's latitude (30 N), m/px on the ground
        km2 = ds.width * ds.height * gsd ** 2 / 1e6
    cell_m = q["window"] * gsd / 14  # a 500 px window is 14 x 14 block4 cells
    out["index"] = {"blocks": len(sb), "s_per_block": s / len(sb), "s_per_cell": s / cells, "cells": cells,
                    "cell_m": cell_m, "s_per_km2_dense_pass": s / cells * (1e6 / cell_m ** 2),
                    "map_km2": km2, "threads": int(__import__("torch").get_num_threads())}
    with np.load(scratch / "s0.npz") as z:
        out["index"]["bytes_per_cell_block4"] = int(z["block4_pool"].nbytes / z["block4_pool"][0].size)
    shutil.rmtree(scratch, ignore_errors=True)
    return out


def scheduler_overhead(tasks: int) -> dict:
    from catalog.cluster import cluster_client

    with cluster_client(workers=2) as client:
        client.gather(client.map(_noop, range(20), pure=False))  # warm
        t = time.perf_counter()
        client.gather(client.map(_noop, range(tasks), pure=False))
        s = time.perf_counter() - t
    return {"tasks": tasks, "ms_per_task": 1e3 * s / tasks, "workers": 2}


def routes(root: Path, per_district: int, seeds: list[int]) -> dict:
    """City index at once vs classifier then district, on the catalog's own query maps."""
    from catalog.build import build
    from catalog.store import DistrictCatalog
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.evaluation import compare_city_routes

    t = time.perf_counter()
    build(root, stages=["city-index"])
    cat = DistrictCatalog.open(root)
    arts = cat.city_artefacts()
    out: dict = {"catalog": str(root), "city_index_build_s": time.perf_counter() - t,
                 "classifier": arts["classifier"].path.name, "seeds": {}}
    pairs = [(d.artefacts["store-block4_pool"].path, d.artefacts["query-map"].path) for d in cat.districts()]
    clf = DistrictClassifier.load(arts["classifier"].path)
    vgg = load_backbone("vgg16", "auto")
    for seed in seeds:
        out["seeds"][seed] = compare_city_routes(pairs, arts["city-index"].path, vgg, clf,
                                                 per_district=per_district, seed=seed)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--districts", type=int, default=2)
    ap.add_argument("--size", type=int, default=1536)
    ap.add_argument("--tasks", type=int, default=2000)
    ap.add_argument("--routes", type=Path)
    ap.add_argument("--per-district", type=int, default=10)
    ap.add_argument("--seeds", default="0,1,2")
    a = ap.parse_args()
    if a.routes:
        print(json.dumps(routes(a.routes, a.per_district, [int(x) for x in a.seeds.split(",")]), indent=2))
        return
    from geotiles.synthetic import SyntheticCity

    names = [s.slug for s in SyntheticCity("synthetic7", "reference", a.size).districts][:a.districts]
    base = Path(tempfile.mkdtemp(prefix="dus-scale-"))
    res: dict = {"data": f"synthetic7, {len(names)} districts of {a.size} px ({', '.join(names)}), zoom 17",
                 "stages": STAGES, "cores": os.cpu_count()}
    res["one_process"] = timed_build(base / "single", names, a.size)
    res["workers_1"] = timed_build(base / "w1", names, a.size, workers=1)
    res["workers_2"] = timed_build(base / "w2", names, a.size, workers=2)
    for k in ("workers_1", "workers_2"):
        res[k]["speedup_vs_one_process"] = res["one_process"]["total_s"] / res[k]["total_s"]
        res[k]["work_s"] = sum(res[k][f"{st}_s"] for st in STAGES)
    res["blocks"] = block_costs(base / "single", names[0])
    res["scheduler"] = scheduler_overhead(a.tasks)
    shutil.rmtree(base, ignore_errors=True)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
