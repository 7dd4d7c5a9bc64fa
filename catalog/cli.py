"""The ``dus`` console script: every stage's commands under one group."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import click

from geotiles import cli as geotiles_cli

from .errors import CatalogError

geotiles_cli.HANDLED_ERRORS.append(CatalogError)

catalog_option = click.option("-c", "--catalog", "root", type=click.Path(file_okay=False, path_type=Path),
                              default=Path("."), show_default=True, help="Catalog folder.")


@click.group("dus")
@click.version_option(package_name="deep-urban-signatures")
def dus() -> None:
    """Deep Urban Signatures: localize a drone against on-board satellite maps."""


@dus.group("catalog")
def catalog_group() -> None:
    """Districts and the artefacts built from them (a STAC catalog)."""


@catalog_group.command("init")
@click.argument("root", type=click.Path(file_okay=False, path_type=Path))
@click.option("--preset", type=str, default=None, help="cairo7 (the paper's districts) or synthetic7 (built-in city).")
@click.option("--full", is_flag=True, help="synthetic7 at the paper's Table 1 sizes.")
@click.option("--size", "size_px", type=click.IntRange(min=256), default=None, help="synthetic7 district edge (zoom-17 px).")
def catalog_init(root, preset, full, size_px):
    """Create a catalog folder ROOT, empty or from a preset."""
    from .store import DistrictCatalog

    cat = DistrictCatalog.init(root, preset, full=full, size_px=size_px)
    click.echo(f"{root}: {len(cat.slugs())} districts")


@catalog_group.command("list")
@catalog_option
def catalog_list(root):
    """One line per district: slug, name, zoom, artefacts."""
    from .store import DistrictCatalog

    for d in DistrictCatalog.open(root).districts():
        click.echo(f"{d.slug}\t{d.name}\tzoom {d.zoom}\t{', '.join(sorted(d.artefacts)) or '-'}")


@catalog_group.command("show")
@click.argument("slug")
@catalog_option
def catalog_show(slug, root):
    """A district as JSON."""
    from .store import DistrictCatalog, check_slug

    click.echo(json.dumps(DistrictCatalog.open(root).district(check_slug(slug)).to_dict(), indent=2))


@catalog_group.command("add")
@click.argument("slug")
@catalog_option
@click.option("--name", default=None, help="Display name [default: the slug].")
@click.option("--bbox", nargs=4, type=float, default=None, metavar="WEST SOUTH EAST NORTH")
@click.option("--geojson", type=click.Path(path_type=Path), default=None, help="RFC 7946 polygon file.")
@click.option("--reference", "reference", required=True, help="Provider of the on-board map.")
@click.option("--query", "query", required=True, help="Provider standing in for drone footage.")
@click.option("--zoom", type=int, default=17, show_default=True)
def catalog_add(slug, root, name, bbox, geojson, reference, query, zoom):
    """Add a district SLUG from a bbox or a GeoJSON polygon."""
    from shapely.geometry import box, mapping

    from geotiles.areas import read_geojson_area
    from geotiles.providers import resolve_provider
    from geotiles.tilemath import validate_bbox

    from .store import DistrictCatalog, check_slug

    check_slug(slug)
    if (bbox is None) == (geojson is None):
        raise click.UsageError("give exactly one of --bbox and --geojson")
    geom = mapping(box(*validate_bbox(*bbox))) if bbox else mapping(read_geojson_area(geojson))
    for p in (reference, query):
        resolve_provider(p)
    d = DistrictCatalog.open(root).add_district(slug, name or slug, geom, {"reference": reference, "query": query}, zoom)
    click.echo(f"added {d.slug}: bbox {', '.join(f'{v:.5f}' for v in d.bbox)}")


@dus.command("build")
@click.argument("root", type=click.Path(file_okay=False, path_type=Path))
@click.option("--stage", "stages", multiple=True, help="Only these stages (repeatable).")
@click.option("--district", "districts", multiple=True, help="Only these districts (repeatable).")
@click.option("--jobs", "-j", type=click.IntRange(1, 32), default=2, show_default=True)
@click.option("--backbone", type=click.Choice(["vgg16", "efficientnet-lite0"]), default=None,
              help="Backbone of the classifier stage [default: vgg16, the paper's].")
@geotiles_cli.quiet_option
def build_cmd(root, stages, districts, jobs, backbone, quiet):
    """Build every stage for every district of the catalog at ROOT (skips what is up to date)."""
    from .build import STAGES, build

    for s in stages:
        if s not in STAGES:
            raise click.UsageError(f"unknown stage {s!r}: use {', '.join(STAGES)}")
    rep = build(root, stages=list(stages) or None, districts=list(districts) or None, jobs=jobs, quiet=True,
                backbone=backbone, log=None if quiet else (lambda m: click.echo(m, err=True)))
    click.echo(rep.line())


def _windows(ctx, param, value: str) -> list[int]:
    try:
        ws = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated pixel sizes, got {value!r}") from None
    if not ws or min(ws) < 32:
        raise click.BadParameter("give window sizes of at least 32 px, e.g. 200,300,400,500,600")
    return ws


@dus.command("sweep")
@catalog_option
@click.option("--windows", callback=_windows, default="200,300,400,500,600", show_default=True,
              help="Window sizes (px), comma-separated.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for the patch files, models, sweep.json and sweep.png.")
@click.option("--backbone", type=click.Choice(["vgg16", "efficientnet-lite0"]), default="vgg16", show_default=True)
@click.option("--weights", default="auto", show_default=True, help="PATH, torchvision, packaged or auto.")
@click.option("--train-per-district", type=click.IntRange(2), default=40, show_default=True)
@click.option("--test-per-district", type=click.IntRange(1), default=30, show_default=True)
@click.option("--views", type=click.IntRange(0, 16), default=1, show_default=True)
@click.option("--fine-tune", is_flag=True, help="Also retrain VGG16's last conv block.")
@click.option("--seed", type=int, default=0, show_default=True)
@geotiles_cli.quiet_option
def sweep_cmd(root, windows, out, backbone, weights, train_per_district, test_per_district, views, fine_tune, seed,
              quiet):
    """One district classifier per window size: accuracy against window (the paper's Fig. 3)."""
    from localize.backbones import load_backbone
    from localize.sweep import sweep

    from .store import DistrictCatalog

    ds = DistrictCatalog.open(root).districts()
    missing = [d.slug for d in ds if not {"reference-map", "query-map"} <= set(d.artefacts)]
    if missing:
        raise click.UsageError(f"districts {missing} have no reference and query maps: run dus build {root} --stage fetch")
    r = sweep([d.artefacts["reference-map"].path for d in ds], [d.artefacts["query-map"].path for d in ds],
              [d.slug for d in ds], windows, out, load_backbone(backbone, weights),
              train_per_district=train_per_district, test_per_district=test_per_district, views=views, seed=seed,
              fine_tune=fine_tune, log=None if quiet else (lambda m: click.echo(m, err=True)))
    click.echo(json.dumps({"out": str(out), "accuracy": {row["window_px"]: row["accuracy"] for row in r["rows"]}}))


@dus.command("demo")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("demo-out"), show_default=True)
@click.option("--size", "size_px", type=click.IntRange(min=512), default=None, help="District edge in zoom-17 px.")
@click.option("--jobs", "-j", type=click.IntRange(1, 32), default=2, show_default=True)
@click.option("--backbone", type=click.Choice(["efficientnet-lite0", "vgg16"]), default="efficientnet-lite0",
              show_default=True, help="Classifier backbone (vgg16 is the paper's; about 2 minutes more).")
@geotiles_cli.quiet_option
def demo_cmd(out, size_px, jobs, backbone, quiet):
    """Run the whole pipeline on the built-in synthetic city and write a report folder."""
    from geotiles.synthetic import DEMO_SIZE_PX

    from .demo import run_demo

    run_demo(out, size_px=size_px or DEMO_SIZE_PX, jobs=jobs, quiet=quiet, backbone=backbone,
             log=(lambda m: None) if quiet else (lambda m: click.echo(m, err=True)))


for _cmd in (geotiles_cli.fetch_cmd, geotiles_cli.serve_cmd, geotiles_cli.patches_cmd):
    dus.add_command(_cmd)
try:  # the localization commands need PyTorch (the "ml" extra)
    from localize.cli import COMMANDS as _LOCALIZE_COMMANDS
except ImportError:  # pragma: no cover - a tiles-only install
    _LOCALIZE_COMMANDS = ()
for _cmd in _LOCALIZE_COMMANDS:
    dus.add_command(_cmd)


def main(args: Sequence[str] | None = None) -> None:
    sys.exit(geotiles_cli.run_cli(dus, args, prog_name="dus"))
