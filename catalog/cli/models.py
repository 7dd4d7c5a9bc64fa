"""``dus train``, ``dus evaluate``, ``dus classify``, ``dus sweep``: the district classifier
(:mod:`localize.classifier`)."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.files import dumps_json
from geotiles.samplers import MIN_WINDOW_PX
from localize.registry import TAPS

from .options import (
    FiniteFloat,
    backbone_option,
    catalog_option,
    device_option,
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

views_option = click.option("--views", type=click.IntRange(0, 16), default=1, show_default=True,
                            help="Augmented views per patch (seeded rotations and flips).")
fine_tune_option = click.option("--fine-tune", is_flag=True, help="Then retrain VGG16's last conv block with the head.")
model_option = click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
                            help="A district classifier (MODEL.pt with MODEL.json beside it).")


@click.command("train")
@click.option("--patches", "train_path", required=True, type=existing_file())
@click.option("--val", "val_path", type=existing_file(), default=None,
              help="Validation patches [default: the validation split of --patches, if it has one].")
@output_option
@backbone_option()
@weights_option
@device_option
@click.option("--tap", type=click.Choice(TAPS), default=None, help="Backbone layer to pool [default: the last one].")
@views_option
@click.option("--epochs", type=click.IntRange(1), default=300, show_default=True)
@click.option("--lr", type=FiniteFloat(min=0, min_open=True), default=1e-2, show_default=True)
@fine_tune_option
@click.option("--tune-epochs", type=click.IntRange(1), default=6, show_default=True)
@seed_option
@overwrite_option
@quiet_option
def train_cmd(train_path, val_path, output, backbone, weights, device, tap, views, epochs, lr, fine_tune, tune_epochs,
              seed, overwrite, quiet):
    """Train a district classifier (frozen backbone, pooled features, dense layer, Adam)."""
    from geotiles.files import check_not_input, check_output_path
    from localize.backbones import load_backbone
    from localize.classifier import train_classifier

    check_output_path(output, overwrite)
    check_not_input(output, [train_path, val_path])
    b = load_backbone(backbone, weights, device)
    if tap is not None:
        b.check_tap(tap)  # before any work
    clf, hist = train_classifier(b, train_path, val_path, tap=tap, views=views, epochs=epochs, lr=lr, seed=seed,
                                 fine_tune=fine_tune, tune_epochs=tune_epochs, progress=progress_printer(quiet))
    clf.save(output)
    click.echo(dumps_json({"model": str(output), "train_accuracy": hist["train_accuracy"],
                           "val_accuracy": hist.get("val_accuracy"),
                           **({"tuned_val_accuracy": hist.get("tuned_val_accuracy")} if fine_tune else {})}))


@click.command("evaluate")
@model_option
@click.option("--patches", required=True, type=existing_file())
@click.option("--out-dir", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also write metrics.json and confusion.png here.")
@overwrite_option
@quiet_option
def evaluate_cmd(model_path, patches, out_dir, overwrite, quiet):
    """Accuracy, per-district precision and recall, and the confusion matrix on test patches."""
    from geotiles.files import atomic_write_text, check_output_dir
    from localize.classifier import DistrictClassifier, evaluate_classifier
    from localize.classifierreport import plot_confusion

    if out_dir:
        check_output_dir(out_dir, overwrite)
    clf = DistrictClassifier.load(model_path)
    m = evaluate_classifier(clf, patches, progress=progress_printer(quiet))
    if out_dir:
        atomic_write_text(out_dir / "metrics.json", dumps_json(m, indent=2) + "\n")
        plot_confusion(m, out_dir / "confusion.png")
    click.echo(dumps_json({"accuracy": m["accuracy"],
                           "patches": int(sum(v["support"] for v in m["per_district"].values())),
                           "per_district": {k: v["recall"] for k, v in m["per_district"].items()}}))


@click.command("classify")
@model_option
@click.argument("images", nargs=-1, required=True, type=existing_file())
def classify_cmd(model_path, images):
    """District and probabilities of each image (PNG, JPEG or GeoTIFF), as JSON lines."""
    from localize.classifier import DistrictClassifier
    from localize.queries import read_image

    clf = DistrictClassifier.load(model_path)
    b = clf.backbone()
    for p in images:
        rgb = read_image(p)
        gsd_m = _gsd_of(p)
        if gsd_m is not None:  # a georeferenced image says how much ground it shows
            clf.check_ground_size(min(rgb.shape[:2]) * gsd_m, str(p))
        prob = clf.predict_image(rgb, b)
        k = int(prob.argmax())
        click.echo(dumps_json({"image": str(p), "district": clf.classes[k], "probability": float(prob[k]),
                               "probabilities": dict(zip(clf.classes, map(float, prob)))}))


def _gsd_of(path: Path) -> float | None:
    """Ground metres per pixel of a georeferenced GeoTIFF, else None."""
    from geotiles.errors import RasterError
    from geotiles.maps import DistrictMap

    if path.suffix.lower() not in (".tif", ".tiff"):
        return None
    try:
        with DistrictMap(path) as m:
            return m.gsd_m
    except RasterError:
        return None


def _windows(ctx, param, value: str) -> list[int]:
    try:
        ws = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated pixel sizes, got {value!r}") from None
    if not ws or min(ws) < MIN_WINDOW_PX:
        raise click.BadParameter(f"give window sizes of at least {MIN_WINDOW_PX} px, e.g. 200,300,400,500,600")
    return ws


@click.command("sweep")
@catalog_option
@click.option("--windows", callback=_windows, default="200,300,400,500,600", show_default=True,
              help="Window sizes (px), comma-separated.")
@out_dir_option("Folder for the patch files, models, sweep.json and sweep.png.")
@backbone_option()
@weights_option
@click.option("--train-per-district", type=click.IntRange(2), default=40, show_default=True)
@click.option("--test-per-district", type=click.IntRange(1), default=30, show_default=True)
@views_option
@fine_tune_option
@seed_option
@overwrite_option
@quiet_option
def sweep_cmd(root, windows, out_dir, backbone, weights, train_per_district, test_per_district, views, fine_tune,
              seed, overwrite, quiet):
    """One district classifier per window size: accuracy against window (the paper's Fig. 3)."""
    from geotiles.files import check_output_dir
    from localize.backbones import load_backbone
    from localize.sweep import sweep

    from ..errors import CatalogError
    from ..store import DistrictCatalog

    check_output_dir(out_dir, overwrite)
    ds = DistrictCatalog.open(root).districts()
    missing = [d.slug for d in ds if not {"reference-map", "query-map"} <= set(d.artefacts)]
    if missing:
        raise CatalogError(f"districts {missing} have no reference and query maps: "
                           f"run dus build -c {root} --stage fetch")
    r = sweep([d.artefacts["reference-map"].path for d in ds], [d.artefacts["query-map"].path for d in ds],
              [d.slug for d in ds], windows, out_dir, load_backbone(backbone, weights),
              train_per_district=train_per_district, test_per_district=test_per_district, views=views, seed=seed,
              fine_tune=fine_tune, log=logger(quiet))
    click.echo(dumps_json({"out_dir": str(out_dir), "accuracy": {row["window_px"]: row["accuracy"] for row in r["rows"]}}))


COMMANDS = (train_cmd, evaluate_cmd, classify_cmd, sweep_cmd)
