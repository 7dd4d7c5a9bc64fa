"""``dus fetch``, ``dus serve``, ``dus patches``: the tile and patch stages (:mod:`geotiles`)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from geotiles.files import check_not_input, dumps_json
from geotiles.gtiff import COMPRESSIONS
from geotiles.synthetic import CITIES, MIN_SIZE_PX, ROLES

from .options import (
    FINITE,
    WINDOW_PX,
    FiniteFloat,
    download_options,
    json_option,
    logger,
    make_download_options,
    output_option,
    overwrite_option,
    quiet_option,
    seed_option,
)

#: ``--size`` of a synthetic district, wherever one is asked for.
district_size_option = click.option("--size", "size_px", type=click.IntRange(min=MIN_SIZE_PX), default=None,
                                    help="Synthetic district edge in zoom-17 px [default: the demo size, 1024].")
full_option = click.option("--full", is_flag=True, help="Synthetic districts at the paper's Table 1 sizes.")


@click.command("fetch")
@click.option("--provider", "-p", required=True,
              help="Preset (google, bing, esri), URL template ({z} {x} {y} {-y} {q} {s}), tile folder, "
                   "or synthetic:CITY/ROLE.")
@click.option("--bbox", nargs=4, type=FINITE, default=None, metavar="WEST SOUTH EAST NORTH",
              help="Area as lon/lat degrees.")
@click.option("--geojson", type=click.Path(path_type=Path), default=None,
              help="Area as an RFC 7946 polygon file; pixels outside it are masked.")
@click.option("--zoom", "-z", type=int, default=None, help="Tile zoom (0-23).")
@click.option("--gsd", "--resolution", "gsd_m", type=FINITE, default=None,
              help="Ground metres per pixel at the area's latitude (the zoom is chosen and reported; --resolution "
                   "is the same).")
@click.option("--crs", default=None, help="Reproject the output (e.g. EPSG:32636 for UTM metres).")
@click.option("--crop", is_flag=True, help="Cut to the exact bbox instead of whole tiles.")
@click.option("--cog", is_flag=True, help="Write a Cloud Optimized GeoTIFF with overviews.")
@click.option("--compress", type=click.Choice(list(COMPRESSIONS)), default="deflate", show_default=True,
              help="GeoTIFF compression (deflate level 1; deflate9 smaller, slower; jpeg lossy).")
@click.option("--max-tiles", type=click.IntRange(min=1), default=None,
              help="Refuse requests for more tiles [default: 20000].")
@click.option("--max-missing", type=FiniteFloat(0, 1), default=None, metavar="FRACTION",
              help="Accept up to this fraction of tiles failing for good (masked) [default: 0: any failure is an "
                   "error and leaves the output as it was].")
@click.option("--allow-missing", is_flag=True, help="Accept any number of failed tiles (same as --max-missing 1).")
@download_options
@output_option
@overwrite_option
@quiet_option
@json_option
def fetch_cmd(provider, bbox, geojson, zoom, gsd_m, crs, crop, cog, compress, max_tiles, max_missing, allow_missing,
              workers, rate, timeout, retries, cache_dir, no_cache, user_agent, output, overwrite, quiet, as_json):
    """Fetch provider tiles over an area into one GeoTIFF with exact georeferencing."""
    from geotiles.ingest import DEFAULT_MAX_TILES, fetch

    if (bbox is None) == (geojson is None):
        raise click.UsageError("give exactly one of --bbox and --geojson")
    if (zoom is None) == (gsd_m is None):
        raise click.UsageError("give exactly one of --zoom and --resolution")
    if allow_missing and max_missing is not None:
        raise click.UsageError("give at most one of --allow-missing and --max-missing")
    if geojson is not None:
        check_not_input(output, [geojson])
    summary = fetch(
        provider, output, bbox=bbox, area=geojson, zoom=zoom, gsd_m=gsd_m, crs=crs, crop=crop,
        cog=cog, compress=compress, max_tiles=DEFAULT_MAX_TILES if max_tiles is None else max_tiles,
        max_missing=1.0 if allow_missing else (max_missing or 0.0), overwrite=overwrite, quiet=quiet,
        options=make_download_options(workers, rate, timeout, retries, cache_dir, no_cache, user_agent),
        log=logger(quiet),
    )
    click.echo(dumps_json(summary.to_dict()) if as_json else summary.line())


@click.command("serve")
@click.argument("directory", required=False, type=click.Path(path_type=Path))
@click.option("--synthetic", type=click.Choice(CITIES), default=None, help="Serve the synthetic city.")
@click.option("-c", "--catalog", "root", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Serve a catalog's maps (GeoTIFFs warped to Web Mercator tiles, PNG).")
@click.option("--role", type=click.Choice(ROLES), default=ROLES[0], show_default=True,
              help="Which rendering of the synthetic city, or which of the catalog's maps.")
@district_size_option
@full_option
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to bind (loopback unless told).")
@click.option("--port", type=click.IntRange(0, 65535), default=8000, show_default=True)
@click.option("-v", "--verbose", is_flag=True, help="Log every request.")
def serve_cmd(directory, synthetic, root, role, size_px, full, host, port, verbose):
    """Serve tiles (XYZ, TMS and quadkey URLs) from a tile folder, the synthetic city, or a
    catalog's maps (what dus view --tiles and the live map draw)."""
    from geotiles.server import TileServer
    from geotiles.sources import directory_source, maps_source
    from geotiles.synthetic import DEMO_SIZE_PX, SyntheticCity

    if sum(x is not None for x in (directory, synthetic, root)) != 1:
        raise click.UsageError("give one of a tile DIRECTORY, --synthetic CITY or --catalog DIR")
    ext = "jpg"
    if directory is not None:
        source = directory_source(directory)
    elif root is not None:
        from ..store import DistrictCatalog

        cat = DistrictCatalog.open(root)
        paths = [a.path for d in cat.districts() if (a := d.artefacts.get(f"{role}-map")) and a.path.is_file()]
        if not paths:
            raise click.UsageError(f"the catalog at {root} has no {role} map yet: dus build -c {root} --stage fetch")
        source, ext = maps_source(paths), "png"
    else:
        source = SyntheticCity(synthetic, role, None if full else (size_px or DEMO_SIZE_PX)).tile_bytes
    srv = TileServer(source, host=host, port=port, verbose=verbose)
    for scheme in ("xyz", "tms", "quadkey"):
        click.echo(f"{scheme}: {srv.template(scheme, ext)}")
    sys.stdout.flush()
    try:
        srv.serve_forever()
    finally:
        srv.stop()


@click.command("patches")
@click.argument("maps", nargs=-1, required=True, type=click.Path(path_type=Path))
@output_option
@click.option("--window", type=WINDOW_PX, default=None, help="Window edge in pixels.")
@click.option("--window-m", type=FiniteFloat(min=0, min_open=True), default=None,
              help="Window edge in ground metres.")
@click.option("--stride", type=click.IntRange(min=1), default=None, help="Stride in pixels [default: the window].")
@click.option("--stride-m", type=FiniteFloat(min=0, min_open=True), default=None, help="Stride in ground metres.")
@click.option("--balance", type=click.IntRange(min=1), default=None,
              help="Choose each map's stride to yield about N patches.")
@click.option("--jitter", type=click.IntRange(min=0), default=0, show_default=True,
              help="Move each window by a seeded uniform integer in [-J, J] px per axis.")
@seed_option
@click.option("--split", type=FiniteFloat(0, 1, min_open=True, max_open=True), default=None,
              help="Share of each map's rows kept for validation (spatial split).")
@click.option("--split-gap", type=click.IntRange(min=0), default=None, help="Pixels between the two bands [default: 0].")
@click.option("--max-masked", type=FiniteFloat(0, 1), default=0.05, show_default=True,
              help="Skip windows with a larger share of masked pixels.")
@click.option("--resize", type=click.IntRange(8, 4096), default=None,
              help="Store patches at this size (e.g. 224); geometry stays.")
@click.option("--names", default=None, help="District names, comma-separated, one per map [default: from paths].")
@overwrite_option
@json_option
def patches_cmd(maps, output, window, window_m, stride, stride_m, balance, jitter, seed, split, split_gap,
                max_masked, resize, names, overwrite, as_json):
    """Cut district maps (GeoTIFF) into labelled windows in one HDF5 file."""
    from geotiles.patches import write_patches

    if window is None and window_m is None:
        raise click.UsageError("give --window or --window-m")
    check_not_input(output, maps)
    s = write_patches(list(maps), output, window=window, window_m=window_m, stride=stride, stride_m=stride_m,
                      balance=balance, jitter=jitter, seed=seed, split=split, split_gap=split_gap,
                      max_masked=max_masked, resize=resize, names=names.split(",") if names else None,
                      overwrite=overwrite)
    click.echo(dumps_json(s.to_dict()) if as_json else s.line())


COMMANDS = (fetch_cmd, serve_cmd, patches_cmd)
