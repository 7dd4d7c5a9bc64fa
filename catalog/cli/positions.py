"""``dus index``, ``dus locate``, ``dus evaluate-retrieval``: where in the district
(:mod:`localize.featurestore`, :mod:`localize.locate`, :mod:`localize.evaluation`)."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.files import dumps_json
from localize.registry import (
    DESCRIPTORS,
    FAISS_KINDS,
    ROTATE_MODES,
    STORE_LAYERS,
    STORE_MODES,
)

from .options import (
    FINITE,
    WINDOW_PX,
    FiniteFloat,
    backbone_option,
    backbone_run_options,
    existing_file,
    logger,
    out_dir_option,
    output_option,
    overwrite_option,
    progress_printer,
    quiet_option,
    seed_option,
    weights_option,
)

top_k_option = click.option("--top-k", type=click.IntRange(1, 100), default=10, show_default=True,
                            help="Candidates kept per query (and refined, with refinement).")
stores_option = click.option("--store", "stores", multiple=True, required=True,
                             type=click.Path(dir_okay=False, path_type=Path),
                             help="A district's feature store (repeatable).")
fine_scale_option = click.option(
    "--fine-scale", type=FiniteFloat(1, 4), default=None,
    help="The fine stage's network scale, times the store's (2: block3 maps, better on real imagery, about 3x "
         "a north-up query's time) [default: 1 for one pose, 2 when a heading or GSD tolerance, or the whole "
         "circle, is searched].")
classifier_option = click.option("--model", "model_path", type=click.Path(dir_okay=False, path_type=Path),
                                 default=None,
                                 help="District classifier choosing the store first [default: search every store].")


@click.command("index")
@click.argument("map_path", metavar="MAP", type=click.Path(dir_okay=False, path_type=Path))
@output_option
@click.option("--window", type=WINDOW_PX, default=500, show_default=True, help="Window edge, map px.")
@click.option("--stride", type=click.IntRange(1), default=50, show_default=True,
              help="Window stride, map px (rounded to whole feature cells).")
@click.option("--layer", "tap", type=click.Choice(STORE_LAYERS), default=None,
              help="Layer whose windows are described [default: the backbone's store layer: vgg16 block4_pool, "
                   "efficientnet-lite head].")
@click.option("--mode", type=click.Choice(STORE_MODES), default=STORE_MODES[0], show_default=True,
              help="dense: one pass over the map; patch: one pass per window (the paper's way).")
@click.option("--descriptor", type=click.Choice(DESCRIPTORS), default=DESCRIPTORS[0], show_default=True)
@click.option("--dims", type=click.IntRange(8), default=256, show_default=True, help="compact descriptor length.")
@click.option("--faiss", "faiss_index", type=click.Choice(FAISS_KINDS), default=None,
              help="Also store a FAISS index (ivf, ivfpq for large stores).")
@click.option("--district", default=None, help="District name [default: the map's folder or file name].")
@backbone_option()
@weights_option
@backbone_run_options
@overwrite_option
@quiet_option
def index_cmd(map_path, output, window, stride, tap, mode, descriptor, dims, faiss_index, district, backbone, weights,
              device, runtime, precision, overwrite, quiet):
    """Build a feature store of every window of a district MAP (GeoTIFF)."""
    from geotiles.files import check_not_input, check_output_path
    from localize.backbones import load_backbone
    from localize.featurestore import StoreOptions, build_store

    check_output_path(output, overwrite)
    check_not_input(output, [map_path])
    b = load_backbone(backbone, weights, device, runtime, precision)
    options = StoreOptions(tap=tap or b.spec.store_tap, window_px=window, stride_px=stride, mode=mode,
                           descriptor=descriptor, dims=dims, faiss_index=faiss_index)
    s = build_store(map_path, output, b, options, district=district, overwrite=overwrite,
                    progress=progress_printer(quiet))
    click.echo(s.line())


heading_tolerance_option = click.option(
    "--heading-tolerance", "heading_tolerance_deg", type=FiniteFloat(0, 180), default=None,
    help="The heading is known within +- this many degrees: rotations within it are searched, and the "
         "rest estimated [locate: 0, exact; evaluate-retrieval: 15].")


@click.command("locate")
@stores_option
@classifier_option
@click.argument("images", nargs=-1, type=existing_file())
@click.option("--cameras", "camera_table", type=existing_file(), default=None,
              help="CSV of per-image readings: an image column and any of heading, altitude, fov, gsd; its "
                   "images are located too.")
@click.option("--gsd", "gsd_m", type=FiniteFloat(min=0, min_open=True), default=None,
              help="Ground metres per image pixel [default: a GeoTIFF's own, or from altitude and field of view].")
@click.option("--altitude", type=FiniteFloat(min=0, min_open=True), default=None, help="Height above ground, m.")
@click.option("--fov", type=FiniteFloat(0, 180, min_open=True, max_open=True), default=None,
              help="Horizontal field of view, degrees.")
@click.option("--heading", type=FINITE, default=None, help="Where the images' top points, degrees clockwise from "
              "north [default: the images' own or the table's, else unknown: the whole circle is searched].")
@heading_tolerance_option
@click.option("--scale-tolerance", type=FiniteFloat(0, 0.5, max_open=True), default=0.0, show_default=True,
              help="The GSD (or altitude) is known within this fraction: scales within it are searched, the rest "
                   "estimated.")
@click.option("--no-metadata", is_flag=True, help="Ignore the images' own EXIF and XMP readings.")
@top_k_option
@click.option("--refine", is_flag=True, help="Register the top-k candidates against the map (metre level).")
@fine_scale_option
@click.option("--footprint", is_flag=True, help="Add the predicted ground polygon.")
@backbone_option()
@weights_option
@backbone_run_options
@output_option
@overwrite_option
def locate_cmd(stores, model_path, images, camera_table, gsd_m, altitude, fov, heading, heading_tolerance_deg,
               scale_tolerance, no_metadata, top_k, refine, fine_scale, footprint, backbone, weights, device, runtime,
               precision, output, overwrite):
    """Localize IMAGES (GeoTIFF, PNG, JPEG) and write their positions as RFC 7946 GeoJSON.

    What is known of each image comes from its own metadata (EXIF focal length; DJI XMP yaw and
    relative altitude), then the --cameras table, then the options, each overriding the one before.
    """
    from geotiles.errors import DusError, first_line
    from geotiles.files import check_not_input, check_output_path, printable
    from geotiles.geodesy import feature_collection, polygon_feature, write_geojson
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.errors import IncompleteBatch, QueryError
    from localize.featurestore import FeatureStore
    from localize.locate import Locator
    from localize.queries import (
        CameraReading,
        image_metadata,
        read_camera_table,
        read_query,
    )

    check_output_path(output, overwrite)
    table = read_camera_table(camera_table) if camera_table else {}
    todo = list(dict.fromkeys([*images, *table]))
    if not todo:
        raise click.UsageError("give IMAGES, or a --cameras table that lists them")
    check_not_input(output, [*todo, *stores, model_path, camera_table])
    flags = CameraReading(heading_deg=heading, altitude_m=altitude, fov_deg=fov, gsd_m=gsd_m).check("options")
    opened = [FeatureStore(s) for s in stores]
    b = load_backbone(backbone, weights, device, runtime, precision)
    clf = DistrictClassifier.load(model_path) if model_path else None
    feats, failed = [], []
    tol = heading_tolerance_deg or 0.0
    with Locator(opened, b, clf, top_k=top_k, refine=refine, fine_scale=fine_scale) as loc:
        for p in todo:  # each image on its own: one that cannot be localized costs no other its answer
            try:
                base = CameraReading() if no_metadata else image_metadata(p)
                q = read_query(p, base.merged(table.get(Path(p), CameraReading())).merged(flags))
                found = loc.locate(q.rgb, q.gsd_m, q.heading_deg, heading_tolerance_deg=tol,
                                   scale_tolerance=scale_tolerance)
                if not found:
                    raise QueryError(f"{p}: no candidate in any store")
            except DusError as exc:
                if len(todo) == 1:
                    raise  # one image: its own error, as it is
                reason = printable(f"{type(exc).__name__}: {first_line(exc)}")
                failed.append((p, reason))
                feats.append({"type": "Feature", "geometry": None, "properties": {"image": printable(p), "error": reason}})
                click.echo(dumps_json({"image": printable(p), "error": reason}))
                continue
            best = found[0]
            feat = loc.position(best, q, image=printable(q.name), told_heading_deg=q.heading_deg,
                                heading_tolerance_deg=tol if q.heading_deg is not None else None,
                                scale_tolerance=scale_tolerance)
            feats.append(feat)
            if footprint:
                feats.append(polygon_feature(loc.footprint(best), {"image": printable(q.name), "kind": "footprint"}))
            props = feat["properties"]
            click.echo(dumps_json({k: props[k] for k in ("image", "district", "lon", "lat", "score", "refined",
                                                         "confidence", "heading_deg")}
                                  | ({"error_m": round(props["error_m"], 2)} if "error_m" in props else {})))
    if len(failed) == len(todo):  # nothing to write
        raise IncompleteBatch(f"none of the {len(todo)} images could be localized (first: "
                              f"{printable(Path(failed[0][0]).name)}: {failed[0][1]})")
    write_geojson(feature_collection(feats), output, overwrite=overwrite)
    if failed:
        raise IncompleteBatch(f"{len(failed)} of {len(todo)} images could not be localized (first: "
                              f"{printable(Path(failed[0][0]).name)}: {failed[0][1]}); their reasons are in "
                              f"{printable(output)}")


@click.command("evaluate-retrieval")
@click.option("--store", "stores", multiple=True, required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A district's feature store (repeatable, paired with --query-map in order).")
@click.option("--query-map", "query_maps", multiple=True, required=True, type=existing_file(),
              help="That district's query-provider map.")
@click.option("--per-district", type=click.IntRange(1), default=20, show_default=True,
              help="Query windows per district.")
@top_k_option
@click.option("--refine/--no-refine", default=True, show_default=True)
@fine_scale_option
@classifier_option
@seed_option
@click.option("--rotate", type=click.Choice(ROTATE_MODES), default=ROTATE_MODES[0], show_default=True,
              help="Query windows north-up, or turned to random headings that the locator is told exactly "
                   "(known), within --heading-tolerance (tolerance), or not at all (unknown).")
@heading_tolerance_option
@click.option("--scale-error", type=FiniteFloat(0, 0.5, max_open=True), default=0.0, show_default=True,
              help="Tell the locator each query's GSD off by up to this fraction (and that it may be).")
@out_dir_option("Writes retrieval.json, retrieval.md, retrieval.png and positions.geojson here.")
@overwrite_option
@backbone_option()
@weights_option
@backbone_run_options
@quiet_option
def evaluate_retrieval_cmd(stores, query_maps, per_district, top_k, refine, fine_scale, model_path, seed, rotate,
                           heading_tolerance_deg, scale_error, out_dir, overwrite, backbone, weights, device, runtime,
                           precision, quiet):
    """Errors in metres of random query-provider windows against the stores (Tables 3 and 4).

    Writes retrieval.json (figures, per-query records, precision and recall by confidence),
    retrieval.md (the table), retrieval.png (a histogram of the errors) and positions.geojson.
    """
    from geotiles.files import check_output_dir
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.evaluation import Protocol, evaluate_retrieval
    from localize.evaluationreport import write_evaluation

    if len(stores) != len(query_maps):
        raise click.UsageError(f"{len(stores)} --store for {len(query_maps)} --query-map: give them in pairs")
    check_output_dir(out_dir, overwrite)
    b = load_backbone(backbone, weights, device, runtime, precision)
    clf = DistrictClassifier.load(model_path) if model_path else None
    if heading_tolerance_deg is not None and rotate != "tolerance":
        raise click.UsageError(f"--heading-tolerance goes with --rotate tolerance (with --rotate {rotate} the "
                               "locator is told the heading exactly or not at all)")
    protocol = Protocol(rotate, 15.0 if heading_tolerance_deg is None else heading_tolerance_deg, scale_error)
    r = evaluate_retrieval(list(zip(stores, query_maps)), b, per_district=per_district, top_k=top_k, refine=refine,
                           fine_scale=fine_scale, seed=seed, classifier=clf, protocol=protocol,
                           log=logger(quiet))
    out_dir.mkdir(parents=True, exist_ok=True)
    write_evaluation(r, out_dir / "retrieval.json")
    a = r["results"]["all"]
    click.echo(dumps_json({"evaluated": a["evaluated"], "asked": a["asked"], "retrieval": a["retrieval"],
                           "refined": a.get("refined")}))
    if a["evaluated"] < a["asked"]:
        click.echo(f"dus: {a['asked'] - a['evaluated']} of {a['asked']} queries were not evaluated (first: "
                   f"{a['refused'][0]}); retrieval.json lists why", err=True)


COMMANDS = (index_cmd, locate_cmd, evaluate_retrieval_cmd)
