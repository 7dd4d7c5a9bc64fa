"""Command-line interface of the localization stages: ``dus train``, ``dus evaluate``, ``dus classify``."""

from __future__ import annotations

import json
from pathlib import Path

import click

from geotiles import cli as geotiles_cli

from .errors import LocalizeError

geotiles_cli.HANDLED_ERRORS.append(LocalizeError)

backbone_option = click.option("--backbone", type=click.Choice(["vgg16", "efficientnet-lite0"]), default="vgg16",
                               show_default=True)
weights_option = click.option("--weights", default="auto", show_default=True,
                              help="PATH, torchvision, packaged or auto (torchvision file if cached, else packaged).")


def progress_printer(quiet: bool):
    """A ``progress(label, done, total)`` callback printing to stderr, or None when quiet."""
    if quiet:
        return None
    return lambda label, done, total: click.echo(f"\r{label}: {done}/{total}", err=True, nl=done == total)


@click.command("train")
@click.option("--patches", "train_path", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--val", "val_path", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Validation patches [default: the validation split of --patches, if it has one].")
@geotiles_cli.output_option
@backbone_option
@weights_option
@click.option("--tap", default=None, help="Backbone layer to pool [default: the last conv block].")
@click.option("--views", type=click.IntRange(0, 16), default=1, show_default=True, help="Augmented views per patch.")
@click.option("--epochs", type=click.IntRange(1), default=300, show_default=True)
@click.option("--lr", type=float, default=1e-2, show_default=True)
@click.option("--fine-tune", is_flag=True, help="Then retrain VGG16's last conv block with the head.")
@click.option("--tune-epochs", type=click.IntRange(1), default=6, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@geotiles_cli.overwrite_option
@geotiles_cli.quiet_option
def train_cmd(train_path, val_path, output, backbone, weights, tap, views, epochs, lr, fine_tune, tune_epochs, seed,
              overwrite, quiet):
    """Train a district classifier (frozen backbone, pooled features, dense layer, Adam)."""
    from geotiles.files import check_output_path

    from .backbones import load_backbone
    from .classifier import train_classifier

    check_output_path(output, overwrite)
    b = load_backbone(backbone, weights)
    clf, hist = train_classifier(b, train_path, val_path, tap=tap, views=views, epochs=epochs, lr=lr, seed=seed,
                                 fine_tune=fine_tune, tune_epochs=tune_epochs, progress=progress_printer(quiet))
    clf.save(output)
    click.echo(json.dumps({"model": str(output), "train_accuracy": hist["train_accuracy"],
                           "val_accuracy": hist.get("val_accuracy"),
                           **({"tuned_val_accuracy": hist.get("tuned_val_accuracy")} if fine_tune else {})}))


@click.command("evaluate")
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--patches", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write metrics.json and confusion.png here.")
@geotiles_cli.quiet_option
def evaluate_cmd(model_path, patches, out_dir, quiet):
    """Accuracy, per-district precision and recall, and the confusion matrix on test patches."""
    from .classifier import DistrictClassifier, evaluate_classifier, plot_confusion

    clf = DistrictClassifier.load(model_path)
    m = evaluate_classifier(clf, patches, progress=progress_printer(quiet))
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "metrics.json").write_text(json.dumps(m, indent=2) + "\n")
        plot_confusion(m, out_dir / "confusion.png")
    click.echo(json.dumps({"accuracy": m["accuracy"], "patches": int(sum(v["support"] for v in m["per_district"].values())),
                           "per_district": {k: v["recall"] for k, v in m["per_district"].items()}}))


@click.command("classify")
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.argument("images", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
def classify_cmd(model_path, images):
    """District and probabilities of each image (PNG, JPEG or GeoTIFF), as JSON lines."""
    import cv2
    import torch

    from .classifier import DistrictClassifier

    clf = DistrictClassifier.load(model_path)
    b = clf.backbone()
    for p in images:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise LocalizeError(f"cannot read image {p}")
        img = cv2.resize(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), (224, 224), interpolation=cv2.INTER_AREA)
        prob = clf.predict_images(torch.from_numpy(img.transpose(2, 0, 1).copy())[None], b)[0]
        k = int(prob.argmax())
        click.echo(json.dumps({"image": str(p), "district": clf.classes[k], "probability": float(prob[k]),
                               "probabilities": dict(zip(clf.classes, map(float, prob)))}))


LAYERS = ["block4_pool", "block5_pool", "layer14", "layer18", "block4_conv3", "block5_conv3", "head"]


@click.command("index")
@click.argument("map_path", metavar="MAP", type=click.Path(dir_okay=False, path_type=Path))
@geotiles_cli.output_option
@click.option("--window", type=click.IntRange(32), default=500, show_default=True, help="Window edge, map px.")
@click.option("--stride", type=click.IntRange(1), default=50, show_default=True,
              help="Window stride, map px (rounded to whole feature cells).")
@click.option("--layer", "tap", type=click.Choice(LAYERS), default="block4_pool", show_default=True)
@click.option("--mode", type=click.Choice(["dense", "patch"]), default="dense", show_default=True,
              help="dense: one pass over the map; patch: one pass per window (the paper's way).")
@click.option("--descriptor", type=click.Choice(["compact", "flat"]), default="compact", show_default=True)
@click.option("--dims", type=click.IntRange(8), default=256, show_default=True, help="compact descriptor length.")
@click.option("--faiss", "faiss_index", type=click.Choice(["flat", "ivf", "ivfpq"]), default=None,
              help="Also store a FAISS index (ivf, ivfpq for large stores).")
@click.option("--district", default=None, help="District name [default: the map's file name].")
@backbone_option
@weights_option
@geotiles_cli.overwrite_option
@geotiles_cli.quiet_option
def index_cmd(map_path, output, window, stride, tap, mode, descriptor, dims, faiss_index, district, backbone, weights,
              overwrite, quiet):
    """Build a feature store of every window of a district MAP (GeoTIFF)."""
    from .backbones import load_backbone
    from .featurestore import build_store

    b = load_backbone(backbone, weights)
    s = build_store(map_path, output, b, tap=tap, window=window, stride=stride, mode=mode, descriptor=descriptor,
                    dims=dims, faiss_index=faiss_index, district=district, overwrite=overwrite,
                    progress=progress_printer(quiet))
    click.echo(s.line())


def _read_query(path: Path, gsd: float | None, altitude: float | None, fov: float | None):
    """RGB array, ground sampling distance (m), and the true centre (lon, lat) when georeferenced."""
    import cv2
    import rasterio

    from .errors import QueryError
    from .locate import gsd_from_camera

    truth, img = None, None
    if path.suffix.lower() in (".tif", ".tiff"):
        from geotiles.patches import ground_m_per_px

        try:
            with rasterio.open(path) as ds:
                if ds.count < 3:
                    raise QueryError(f"{path} has {ds.count} band(s): RGB images are required")
                img = ds.read((1, 2, 3)).transpose(1, 2, 0)
                if ds.crs is not None and not ds.transform.is_identity:
                    from .geo import to_lonlat

                    lon, lat = to_lonlat(ds.crs, *(ds.transform @ (ds.width / 2, ds.height / 2)))
                    truth = {"lon": float(lon), "lat": float(lat), "crs": ds.crs, "transform": ds.transform,
                             "shape": (ds.height, ds.width)}
                    gsd = gsd or ground_m_per_px(ds)
        except rasterio.errors.RasterioIOError as exc:
            raise QueryError(f"cannot read {path}: {str(exc).splitlines()[0]}") from exc
    else:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise QueryError(f"cannot read image {path}")
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if gsd is None and altitude is not None and fov is not None:
        gsd = gsd_from_camera(altitude, fov, img.shape[1])
    if gsd is None:
        raise QueryError(f"{path}: give --gsd M, or --altitude M with --fov DEG (the image is not georeferenced)")
    return img, gsd, truth


def _upper_left_error(loc, best, truth: dict, gsd: float) -> float:
    """The paper's error: metres between the true and the predicted upper-left corner of the window
    (the query's centre window of the store's size, north-up georeferenced images)."""
    from .geo import geodesic_m, to_lonlat

    st = loc.stores[best.district]
    crop = st.grid.window_px * float(st.meta["ground_m_per_px"]) / gsd  # query px
    h, w = truth["shape"]
    tl = to_lonlat(truth["crs"], *(truth["transform"] @ ((w - crop) / 2, (h - crop) / 2)))
    pl = to_lonlat(st.meta["crs"], *(st.transform @ (best.col, best.row)))
    return float(geodesic_m(tl[0], tl[1], pl[0], pl[1]))


@click.command("locate")
@click.option("--store", "stores", multiple=True, required=True,
              type=click.Path(dir_okay=False, path_type=Path), help="A district's feature store (repeatable).")
@click.option("--model", "model_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="District classifier choosing the store [default: search every store].")
@click.argument("images", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--gsd", type=click.FloatRange(min=0, min_open=True), default=None, help="Ground metres per image pixel.")
@click.option("--altitude", type=click.FloatRange(min=0, min_open=True), default=None, help="Height above ground, m.")
@click.option("--fov", type=click.FloatRange(0, 180, min_open=True, max_open=True), default=None,
              help="Horizontal field of view, degrees.")
@click.option("--heading", type=float, default=None, help="Where the image's top points, degrees clockwise from north "
              "[default: try four headings].")
@click.option("--top-k", type=click.IntRange(1, 100), default=5, show_default=True)
@click.option("--refine", is_flag=True, help="Register the top-k candidates against the map (metre level).")
@click.option("--footprint", is_flag=True, help="Add the predicted ground polygon.")
@backbone_option
@weights_option
@geotiles_cli.output_option
@geotiles_cli.overwrite_option
def locate_cmd(stores, model_path, images, gsd, altitude, fov, heading, top_k, refine, footprint, backbone, weights,
               output, overwrite):
    """Localize IMAGES (GeoTIFF, PNG, JPEG) and write their positions as RFC 7946 GeoJSON."""
    from geotiles.files import check_output_path

    from .backbones import load_backbone
    from .classifier import DistrictClassifier
    from .featurestore import FeatureStore
    from .geo import feature_collection, geodesic_m, write_geojson
    from .locate import Locator

    check_output_path(output, overwrite)
    if (altitude is None) != (fov is None):
        raise click.UsageError("--altitude and --fov go together")
    opened = [FeatureStore(s) for s in stores]
    b = load_backbone(backbone, weights)
    clf = DistrictClassifier.load(model_path) if model_path else None
    feats = []
    with Locator(opened, b, clf, top_k=top_k, refine=refine) as loc:
        for p in images:
            img, g, truth = _read_query(p, gsd, altitude, fov)
            best = loc.locate(img, g, heading)[0]
            props = {"image": str(p), **best.to_dict(), "gsd_m": g}
            if truth:
                props.update(true_lon=truth["lon"], true_lat=truth["lat"],
                             error_m=float(geodesic_m(truth["lon"], truth["lat"], best.lon, best.lat)),
                             upper_left_error_m=_upper_left_error(loc, best, truth, g))
            feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [best.lon, best.lat]},
                          "properties": props})
            if footprint:
                feats.append({"type": "Feature", "geometry": loc.footprint(best),
                              "properties": {"image": str(p), "kind": "footprint"}})
            click.echo(json.dumps({k: props[k] for k in ("image", "district", "lon", "lat", "score", "refined")
                                   if k in props} | ({"error_m": round(props["error_m"], 2)} if truth else {})))
    write_geojson(feature_collection(feats), output, overwrite=overwrite)


@click.command("evaluate-retrieval")
@click.option("--store", "stores", multiple=True, required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A district's feature store (repeatable, paired with --query-map in order).")
@click.option("--query-map", "query_maps", multiple=True, required=True,
              type=click.Path(exists=True, dir_okay=False, path_type=Path), help="That district's query-provider map.")
@click.option("--per-district", type=click.IntRange(1), default=20, show_default=True)
@click.option("--top-k", type=click.IntRange(1, 100), default=5, show_default=True)
@click.option("--refine/--no-refine", default=True, show_default=True)
@click.option("--model", "model_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Choose the district with this classifier first (two stages).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Writes retrieval.json, retrieval.md and positions.geojson here.")
@backbone_option
@weights_option
@geotiles_cli.quiet_option
def evaluate_retrieval_cmd(stores, query_maps, per_district, top_k, refine, model_path, seed, out_dir, backbone,
                           weights, quiet):
    """Errors in metres of jittered query-provider windows against the stores (Tables 3 and 4)."""
    from .backbones import load_backbone
    from .classifier import DistrictClassifier
    from .evaluation import evaluate_retrieval, write_evaluation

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


COMMANDS = (train_cmd, evaluate_cmd, classify_cmd, index_cmd, locate_cmd, evaluate_retrieval_cmd)
