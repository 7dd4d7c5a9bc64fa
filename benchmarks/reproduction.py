"""Write docs/reproduction.md: the paper's figures beside ours on the same protocol.

Every number is computed here, from a catalog (the synthetic city: `dus demo`'s, or any
`dus build` catalog with maps, patches, a classifier and stores) and, when given, the real
imagery in ../shared/data (the NAIP 2010/2020 pair, the OpenAerialMap towns); nothing is
copied from an earlier run. Each section says which data, which command or function made it,
and what differs from the paper's Cairo setup.

Run: .venv/bin/python benchmarks/reproduction.py --catalog demo-out/catalog
     [--naip ../shared/data/naip] [--oam ../shared/data/oam] [--seeds 3] [-o docs/reproduction.md]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from catalog.analysis import PAPER, classifier_meta, demo_catalog, retrieval_results

TOWNS = ["zanzibar", "kampala", "kathmandu", "virac", "nairobi"]


def fmt(v, spec=".1f", unit="") -> str:
    return "-" if v is None else f"{v:{spec}}{unit}"


def synthetic_section(cat) -> list[str]:
    meta, ret = classifier_meta(cat), retrieval_results(cat)
    test = meta.get("test", {})
    lines = ["## The synthetic city", "",
             f"Catalog `{cat.root}`: {len(cat.slugs())} districts of the synthetic city (preset "
             f"`{cat.stac.extra_fields.get('dus:preset')}`), two renderings standing in for two providers. Built by "
             "`dus demo` (or `dus build`); the figures below are read from the catalog's own artefacts "
             "(`classifier.json`, `retrieval.json`).", "",
             "| | the paper (Cairo, Google -> Bing) | this project (synthetic city) | how ours was made |",
             "|---|---|---|---|"]
    if test:
        lines.append(f"| district classification, {meta.get('window_px')} px windows | "
                     f"{PAPER['classification_accuracy_500px']:.1%} (VGG16, 500 px) | **{test['accuracy']:.1%}** on "
                     f"{test.get('patches', '?')} query patches ({meta['backbone']['backbone']}) | "
                     f"`dus build --stage classifier`: trained on the reference rendering, tested on jittered "
                     "query windows |")
    a = ret.get("all", {})
    if a:
        r, f = a["retrieval"], a.get("refined") or {}
        tap = ret.get("store", {}).get("tap")
        paper = PAPER["retrieval_mean_error_m"].get(tap)
        lines.append(f"| retrieval error, {tap} ({PAPER['feature_maps'].get(tap, '')} in the paper) | "
                     f"{fmt(paper, 'g')} m mean | **{fmt(r.get('mean_m'))} m mean**, {fmt(r.get('median_m'))} m median "
                     f"over {r.get('count')} query windows | `dus build --stage retrieval` "
                     f"({ret.get('per_district')} windows per district, seed {ret.get('seed')}) |")
        if f:
            lines.append(f"| refined error | - (none) | **{fmt(f.get('median_m'))} m median**, "
                         f"{fmt(f.get('recall_25m'), '.0%')} within 25 m | the same queries, refined |")
        bpp = next(iter(ret.get("districts", {}).values()), {}).get("store_bytes_per_patch")
        lines.append(f"| memory | {PAPER['memory_gb']} GB for one district (largest impossible) | "
                     f"{bpp} bytes per reference window | store files of `dus build --stage index` |")
        lines.append(f"| time per query | about {PAPER['seconds_per_query']:.0f} s | "
                     f"{fmt(ret.get('seconds_per_query'), '.2f')} s (backbone, search"
                     f"{', refinement' if ret.get('refine') else ''}; 2 CPU cores) | the same run |")
    lines += ["", "Differences from the paper: synthetic imagery (its renderings differ in colour, sharpness, "
              "JPEG quality, shadows, a few metres of misregistration and 8% of buildings); errors in geodesic "
              f"metres on WGS84 (the paper's: {PAPER['note']}).", ""]
    return lines


def naip_section(naip: Path, seeds: int) -> list[str]:
    from localize.backbones import load_backbone
    from localize.evaluation import evaluate_retrieval
    from localize.featurestore import StoreOptions, build_store

    ref, qry = naip / "m_4709963_se_14_1_20100629.tif", naip / "m_4709963_se_14_1_20200831.tif"
    vgg = load_backbone("vgg16")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        store = build_store(ref, Path(tmp) / "naip.h5", vgg, StoreOptions(window_px=100, stride_px=7), district="naip")
        build_s = time.perf_counter() - t
        for seed in range(seeds):
            r = evaluate_retrieval([(store.path, qry)], vgg, per_district=40, seed=seed, refine=True)["results"]
            rows.append(r["all"] | {"seconds_per_query": r["seconds_per_query"]})
    med = lambda key, sub: float(np.mean([x[sub][key] for x in rows]))  # noqa: E731
    return ["## Real imagery: NAIP 2010 -> 2020", "",
            "One rural quarter quad in North Dakota (USDA NAIP, public domain), 5 m/px, imaged in 2010 (the "
            "reference map) and 2020 (the query): one district, two dates instead of two providers. "
            f"`build_store(2010 map, StoreOptions(window_px=100, stride_px=7))` (500 m windows; {build_s:.0f} s), then "
            f"`evaluate_retrieval(per_district=40, refine=True)` for seeds 0-{seeds - 1} (what "
            "`dus index` and `dus evaluate-retrieval` run); means over the seeds:", "",
            "| | the paper (Cairo, layer 14) | NAIP, retrieval | NAIP, refined |", "|---|---|---|---|",
            f"| mean error | {PAPER['retrieval_mean_error_m']['block4_pool']} m | {med('mean_m', 'retrieval'):.1f} m | "
            f"{med('mean_m', 'refined'):.1f} m |",
            f"| median error | - | {med('median_m', 'retrieval'):.1f} m | {med('median_m', 'refined'):.1f} m |",
            f"| within 10 / 25 / 100 m | - | {med('recall_10m', 'retrieval'):.0%} / {med('recall_25m', 'retrieval'):.0%}"
            f" / {med('recall_100m', 'retrieval'):.0%} | {med('recall_10m', 'refined'):.0%} / "
            f"{med('recall_25m', 'refined'):.0%} / {med('recall_100m', 'refined'):.0%} |",
            f"| time per query | about {PAPER['seconds_per_query']:.0f} s | "
            f"{np.mean([x['seconds_per_query'] for x in rows]):.2f} s (with refinement) | |", "",
            "Differences: 5 m pixels (the paper's are 1.19 Web Mercator m), fields and lakes rather than city "
            "blocks, ten years between the dates, 500 m windows of 100 px.", ""]


def oam_section(oam: Path) -> list[str]:
    from geotiles import fetch
    from geotiles.downloader import DownloadOptions
    from geotiles.ingest import resample_map
    from geotiles.patches import write_patches
    from geotiles.server import TileServer
    from geotiles.sources import directory_source
    from localize.backbones import load_backbone
    from localize.classifier import train_classifier

    lines = ["## Real imagery: five OpenAerialMap towns", "",
             "Drone orthophotos of Zanzibar, Kampala, Kathmandu, Virac and Nairobi (OpenAerialMap contributors, "
             "CC BY 4.0), fetched from their zoom-19 tile pyramids (`dus fetch`), resampled to a ground "
             "resolution (`resample_map`), cut into 48 m windows, 60 per town, with a spatial split (a band of "
             "each town's rows, 40 m from the training rows, for validation), classified by town "
             "(`train_classifier`, EfficientNet-Lite0, 2 augmented views). A town stands in for a district; "
             "the areas are small (a few hundred metres), so this is a hard, small test.", "",
             "| ground resolution | validation accuracy (chance 20%) | the paper (Cairo districts, 500 px) |",
             "|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        raw = []
        for t in TOWNS:
            zdir = oam / t / "19"
            tiles = [(int(p.parent.name), int(p.stem)) for p in zdir.glob("*/*.png")]
            import mercantile

            b = [mercantile.bounds(mercantile.Tile(x, y, 19)) for x, y in tiles]
            e = 1e-9
            bbox = (min(v.west for v in b) + e, min(v.south for v in b) + e, max(v.east for v in b) - e,
                    max(v.north for v in b) - e)
            with TileServer(directory_source(oam / t)) as srv:
                fetch(srv.template(ext="png"), tmp / f"{t}.tif", bbox=bbox, zoom=19, crop=True, quiet=True,
                      options=DownloadOptions(cache_dir=tmp / "cache"))
            raw.append(tmp / f"{t}.tif")
        lite = load_backbone("efficientnet-lite0")
        for gsd in (1.2, 0.6):
            maps = [resample_map(p, tmp / f"{p.stem}-{gsd}.tif", gsd) for p in raw]
            s = write_patches(maps, tmp / f"p-{gsd}.h5", window_m=48, balance=60, split=0.3,
                              split_gap=int(40 / gsd), resize=224, names=TOWNS)
            _, hist = train_classifier(lite, s.path, views=2)
            lines.append(f"| {gsd} m/px | **{hist['val_accuracy']:.1%}** | "
                         f"{PAPER['classification_accuracy_500px']:.1%} |")
    return lines + [""]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--catalog", default="demo-out/catalog")
    ap.add_argument("--naip", type=Path, default=None, help="../shared/data/naip, for the real cross-date pair.")
    ap.add_argument("--oam", type=Path, default=None, help="../shared/data/oam, for the five towns.")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("-o", "--output", type=Path, default=Path("docs/reproduction.md"))
    a = ap.parse_args(argv)
    from geotiles.files import atomic_write_text

    cat = demo_catalog(a.catalog, log=lambda m: print(m, file=sys.stderr))
    cmd = " ".join(["benchmarks/reproduction.py", *(argv if argv is not None else sys.argv[1:])])
    lines = ["# Reproduction: the paper's figures beside ours", "",
             f"Generated by `.venv/bin/python {cmd}`; rerun it to regenerate this file. The paper: Amer et al., "
             "*Deep Urban Signatures* (seven Cairo districts, Google tiles as the on-board map, Bing tiles as the "
             "drone's view, zoom 17, VGG16). Its figures are quoted; ours are measured by this script.", ""]
    lines += synthetic_section(cat)
    if a.naip:
        lines += naip_section(a.naip, a.seeds)
    if a.oam:
        lines += oam_section(a.oam)
    lines += ["## Not reproduced", "",
              "- The paper's per-district Tables 3 and 4 and its real Cairo tiles: Google and Bing imagery cannot be "
              "fetched here (no network, and their terms limit bulk download); `dus catalog init --preset cairo7` "
              "plus `dus build` runs the same protocol on them where they can be fetched.",
              "- Notebook `notebooks/03-neighbourhood-retrieval.ipynb` sets both layers side by side per district "
              "on any catalog.", ""]
    atomic_write_text(a.output, "\n".join(lines))
    print(a.output)


if __name__ == "__main__":
    main()
