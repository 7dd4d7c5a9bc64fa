"""``dus catalog ...``, ``dus build``, ``dus demo``: districts, whole-catalog builds, the demo
(:mod:`catalog.store`, :mod:`catalog.build`, :mod:`catalog.demo`)."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.files import dumps_json
from localize.registry import FAST_BACKBONE, PRECISIONS, RUNTIMES

from ..build import STAGES
from ..presets import PRESETS
from .options import (
    FINITE,
    backbone_option,
    catalog_option,
    logger,
    out_dir_option,
    quiet_option,
    window_m_option,
)
from .tiles import district_size_option, full_option

jobs_option = click.option("--jobs", "-j", type=click.IntRange(1, 32), default=2, show_default=True,
                           help="Tasks run at once.")


@click.group("catalog")
def catalog_group() -> None:
    """Districts and the artefacts built from them (a STAC catalog)."""


@catalog_group.command("init")
@catalog_option
@click.option("--preset", type=click.Choice(PRESETS), default=None,
              help="cairo7 (the paper's districts) or synthetic7 (the built-in city) [default: an empty catalog].")
@full_option
@district_size_option
@window_m_option("A feature store window's ground size for every preset district, m (repeatable, one store "
                 "each; see dus catalog add --window-m)")
def catalog_init(root, preset, full, size_px, windows_m):
    """Create a catalog folder, empty or from a preset."""
    from ..store import DistrictCatalog

    if windows_m and not preset:
        raise click.UsageError("--window-m sizes a preset's districts: give --preset, or give it to dus catalog add")
    cat = DistrictCatalog.init(root, preset, full=full, size_px=size_px, windows_m=list(windows_m))
    click.echo(f"{root}: {len(cat.slugs())} districts")


@catalog_group.command("list")
@catalog_option
def catalog_list(root):
    """One line per district: slug, name, zoom, artefacts."""
    from ..store import DistrictCatalog

    for d in DistrictCatalog.open(root).districts():
        click.echo(f"{d.slug}\t{d.name}\tzoom {d.zoom}\t{', '.join(sorted(d.artefacts)) or '-'}")


@catalog_group.command("show")
@click.argument("slug")
@catalog_option
def catalog_show(slug, root):
    """A district as JSON."""
    from ..store import DistrictCatalog, check_slug

    click.echo(dumps_json(DistrictCatalog.open(root).district(check_slug(slug)).to_dict(), indent=2))


@catalog_group.command("add")
@click.argument("slug")
@catalog_option
@click.option("--name", default=None, help="Display name [default: the slug].")
@click.option("--bbox", nargs=4, type=FINITE, default=None, metavar="WEST SOUTH EAST NORTH",
              help="The district's box, lon/lat degrees (WGS84).")
@click.option("--geojson", type=click.Path(path_type=Path), default=None, help="RFC 7946 polygon file.")
@click.option("--reference", "reference", required=True,
              help="Provider of the on-board map, or a local GeoTIFF (copied into the catalog).")
@click.option("--query", "query", required=True,
              help="Provider standing in for drone footage, or a local GeoTIFF.")
@click.option("--zoom", type=int, default=17, show_default=True, help="Zoom of the tiles (providers only).")
@click.option("--common", is_flag=True, help="Local maps: the district's polygon is where both maps have valid "
              "pixels [default: the reference map's extent].")
@window_m_option("Local maps: a feature store window's ground size, m (repeatable, one store each; about the "
                 "frames' footprint / 1.41 for a window inside them at any heading, e.g. 145 for 120 m and 84 "
                 "degrees)")
def catalog_add(slug, root, name, bbox, geojson, reference, query, zoom, common, windows_m):
    """Add a district SLUG: from providers over a bbox or a GeoJSON polygon, or from local GeoTIFFs
    (its polygon then defaults to the reference map's extent). Where every map has valid pixels
    is recorded as the district's flight area (dus fly keeps to it)."""
    from shapely.geometry import box, mapping

    from geotiles.areas import read_geojson_area
    from geotiles.providers import resolve_provider
    from geotiles.tilemath import validate_bbox

    from ..store import DistrictCatalog, check_slug, local_maps_overlap

    check_slug(slug)
    local = [Path(p).is_file() for p in (reference, query)]
    if any(local) and not all(local):
        raise click.UsageError("give --reference and --query both as providers or both as GeoTIFF files")
    if bbox is not None and geojson is not None or (bbox is None and geojson is None and not all(local)):
        raise click.UsageError("give exactly one of --bbox and --geojson")
    geom = (mapping(box(*validate_bbox(*bbox))) if bbox else
            mapping(read_geojson_area(geojson)) if geojson else None)
    cat = DistrictCatalog.open(root)
    if all(local):
        maps = {"reference": Path(reference), "query": Path(query)}
        d = cat.add_maps(slug, name or slug, maps, geom, common=common, windows_m=list(windows_m))
        shares = local_maps_overlap(maps, geom)
        click.echo("the reference map covers " + ", ".join(f"{v:.0%} of the {k}" for k, v in shares.items()))
    else:
        if common or windows_m:
            raise click.UsageError("--common and --window-m are for districts from local GeoTIFFs")
        for p in (reference, query):
            resolve_provider(p)
        d = cat.add_district(slug, name or slug, geom, {"reference": reference, "query": query}, zoom)
    click.echo(f"added {d.slug}: bbox {', '.join(f'{v:.5f}' for v in d.bbox)}")


@click.command("build")
@catalog_option
@click.option("--stage", "stages", multiple=True, type=click.Choice(list(STAGES)),
              help="Only these stages (repeatable) [default: all but city-index, in order].")
@click.option("--district", "districts", multiple=True, help="Only these districts (repeatable).")
@jobs_option
@backbone_option(help="Backbone of the classifier stage.")
@click.option("--verify", is_flag=True,
              help="Hash every recorded file (sha256) instead of trusting unchanged size and modification time.")
@click.option("--scheduler", metavar="ADDRESS",
              help="Run on the dask.distributed cluster at this address (tcp://host:8786), block by block.")
@click.option("--workers", type=click.IntRange(1, 256),
              help="Run on a new local Dask cluster of this many worker processes, block by block.")
@quiet_option
def build_cmd(root, stages, districts, jobs, backbone, verify, scheduler, workers, quiet):
    """Build every stage for every district of the catalog (skips what is up to date).

    By default in this process (--jobs tasks at once); with --scheduler or --workers on a Dask
    cluster, each map split into blocks, with the same results."""
    from ..build import build

    if scheduler is not None and workers is not None:
        raise click.UsageError("give --scheduler or --workers, not both")
    rep = build(root, stages=list(stages) or None, districts=list(districts) or None, jobs=jobs, quiet=True,
                backbone=backbone, verify=verify, log=logger(quiet),
                scheduler=scheduler, workers=workers)
    click.echo(rep.line())


@click.command("demo")
@out_dir_option("Report folder: new, empty, or an earlier demo's (only the demo's own files are replaced).",
                default=Path("demo-out"))
@district_size_option
@jobs_option
@backbone_option(default=FAST_BACKBONE, help="Classifier backbone (vgg16 is the paper's; about 2 minutes more).")
@click.option("--no-flight", is_flag=True, help="Skip the flight across a district boundary (about a minute).")
@click.option("--runtime", type=click.Choice(RUNTIMES), default=None,
              help="What runs the flight's backbone [default: openvino where installed, else torch].")
@click.option("--precision", type=click.Choice(PRECISIONS), default=None,
              help="The flight's backbone arithmetic [default: bf16 with openvino on CPUs with bf16 units, else fp32].")
@quiet_option
def demo_cmd(out_dir, size_px, jobs, backbone, no_flight, runtime, precision, quiet):
    """Run the whole pipeline on the built-in synthetic city and write a report folder."""
    from geotiles.synthetic import DEMO_SIZE_PX

    from ..demo import run_demo

    run_demo(out_dir, size_px=size_px or DEMO_SIZE_PX, jobs=jobs, quiet=quiet, backbone=backbone, flight=not no_flight,
             runtime=runtime, precision=precision, log=logger(quiet) or (lambda m: None))


COMMANDS = (catalog_group, build_cmd, demo_cmd)
