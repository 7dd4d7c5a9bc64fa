"""``dus index``, ``dus locate``, ``dus evaluate-retrieval``: where in the district
(:mod:`localize.featurestore`, :mod:`localize.locate`, :mod:`localize.evaluation`)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from localize.registry import DESCRIPTORS, FAISS_KINDS, STORE_LAYERS, STORE_MODES

from .options import (
    WINDOW_PX,
    backbone_option,
    existing_file,
    out_dir_option,
    output_option,
    overwrite_option,
    progress_printer,
    quiet_option,
    seed_option,
    weights_option,
)

top_k_option = click.option("--top-k", type=click.IntRange(1, 100), default=5, show_default=True,
                            help="Candidates kept per query (and refined, with refinement).")
stores_option = click.option("--store", "stores", multiple=True, required=True,
                             type=click.Path(dir_okay=False, path_type=Path),
                             help="A district's feature store (repeatable).")
classifier_option = click.option("--model", "model_path", type=click.Path(dir_okay=False, path_type=Path),
                                 default=None,
                                 help="District classifier choosing the store first [default: search every store].")


@click.command("index")
@click.argument("map_path", metavar="MAP", type=click.Path(dir_okay=False, path_type=Path))
@output_option
@click.option("--window", type=WINDOW_PX, default=500, show_default=True, help="Window edge, map px.")
@click.option("--stride", type=click.IntRange(1), default=50, show_default=True,
              help="Window stride, map px (rounded to whole feature cells).")
@click.option("--layer", "tap", type=click.Choice(STORE_LAYERS), default="block4_pool", show_default=True)
@click.option("--mode", type=click.Choice(STORE_MODES), default=STORE_MODES[0], show_default=True,
              help="dense: one pass over the map; patch: one pass per window (the paper's way).")
@click.option("--descriptor", type=click.Choice(DESCRIPTORS), default=DESCRIPTORS[0], show_default=True)
@click.option("--dims", type=click.IntRange(8), default=256, show_default=True, help="compact descriptor length.")
@click.option("--faiss", "faiss_index", type=click.Choice(FAISS_KINDS), default=None,
              help="Also store a FAISS index (ivf, ivfpq for large stores).")
@click.option("--district", default=None, help="District name [default: the map's folder or file name].")
@backbone_option()
@weights_option
@overwrite_option
@quiet_option
def index_cmd(map_path, output, window, stride, tap, mode, descriptor, dims, faiss_index, district, backbone, weights,
              overwrite, quiet):
    """Build a feature store of every window of a district MAP (GeoTIFF)."""
    from geotiles.files import check_output_path
    from localize.backbones import load_backbone
    from localize.featurestore import build_store

    check_output_path(output, overwrite)
    b = load_backbone(backbone, weights)
    s = build_store(map_path, output, b, tap=tap, window=window, stride=stride, mode=mode, descriptor=descriptor,
                    dims=dims, faiss_index=faiss_index, district=district, overwrite=overwrite,
                    progress=progress_printer(quiet))
    click.echo(s.line())


@click.command("locate")
@stores_option
@classifier_option
@click.argument("images", nargs=-1, required=True, type=existing_file())
@click.option("--gsd", "gsd_m", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Ground metres per image pixel [default: a GeoTIFF's own].")
@click.option("--altitude", type=click.FloatRange(min=0, min_open=True), default=None, help="Height above ground, m.")
@click.option("--fov", type=click.FloatRange(0, 180, min_open=True, max_open=True), default=None,
              help="Horizontal field of view, degrees.")
@click.option("--heading", type=float, default=None, help="Where the image's top points, degrees clockwise from "
              "north [default: try four headings].")
@top_k_option
@click.option("--refine", is_flag=True, help="Register the top-k candidates against the map (metre level).")
@click.option("--footprint", is_flag=True, help="Add the predicted ground polygon.")
@backbone_option()
@weights_option
@output_option
@overwrite_option
def locate_cmd(stores, model_path, images, gsd_m, altitude, fov, heading, top_k, refine, footprint, backbone, weights,
               output, overwrite):
    """Localize IMAGES (GeoTIFF, PNG, JPEG) and write their positions as RFC 7946 GeoJSON."""
    from geotiles.files import check_output_path
    from geotiles.geodesy import feature_collection, polygon_feature, write_geojson
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.featurestore import FeatureStore
    from localize.locate import Locator
    from localize.queries import read_query

    check_output_path(output, overwrite)
    if (altitude is None) != (fov is None):
        raise click.UsageError("--altitude and --fov go together")
    opened = [FeatureStore(s) for s in stores]
    b = load_backbone(backbone, weights)
    clf = DistrictClassifier.load(model_path) if model_path else None
    feats = []
    with Locator(opened, b, clf, top_k=top_k, refine=refine) as loc:
        for p in images:
            q = read_query(p, gsd_m, altitude, fov)
            best = loc.locate(q.rgb, q.gsd_m, heading)[0]
            feat = loc.position(best, q, image=str(p))
            feats.append(feat)
            if footprint:
                feats.append(polygon_feature(loc.footprint(best), {"image": str(p), "kind": "footprint"}))
            props = feat["properties"]
            click.echo(json.dumps({k: props[k] for k in ("image", "district", "lon", "lat", "score", "refined")}
                                  | ({"error_m": round(props["error_m"], 2)} if "error_m" in props else {})))
    write_geojson(feature_collection(feats), output, overwrite=overwrite)


@click.command("evaluate-retrieval")
@click.option("--store", "stores", multiple=True, required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A district's feature store (repeatable, paired with --query-map in order).")
@click.option("--query-map", "query_maps", multiple=True, required=True, type=existing_file(),
              help="That district's query-provider map.")
@click.option("--per-district", type=click.IntRange(1), default=20, show_default=True,
              help="Query windows per district.")
@top_k_option
@click.option("--refine/--no-refine", default=True, show_default=True)
@classifier_option
@seed_option
@out_dir_option("Writes retrieval.json, retrieval.md and positions.geojson here.")
@backbone_option()
@weights_option
@quiet_option
def evaluate_retrieval_cmd(stores, query_maps, per_district, top_k, refine, model_path, seed, out_dir, backbone,
                           weights, quiet):
    """Errors in metres of random query-provider windows against the stores (Tables 3 and 4)."""
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.evaluation import evaluate_retrieval, write_evaluation

    if len(stores) != len(query_maps):
        raise click.UsageError(f"{len(stores)} --store for {len(query_maps)} --query-map: give them in pairs")
    b = load_backbone(backbone, weights)
    clf = DistrictClassifier.load(model_path) if model_path else None
    r = evaluate_retrieval(list(zip(stores, query_maps)), b, per_district=per_district, top_k=top_k, refine=refine,
                           seed=seed, classifier=clf, log=None if quiet else (lambda m: click.echo(m, err=True)))
    out_dir.mkdir(parents=True, exist_ok=True)
    write_evaluation(r, out_dir / "retrieval.json")
    a = r["results"]["all"]
    click.echo(json.dumps({"retrieval": a["retrieval"], "refined": a.get("refined")}))


COMMANDS = (index_cmd, locate_cmd, evaluate_retrieval_cmd)
