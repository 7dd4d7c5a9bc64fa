"""``dus view``: any result the project writes as one offline map page (:mod:`catalog.resultmap`)."""

from __future__ import annotations

from pathlib import Path

import click

from .options import output_option, overwrite_option

#: ``--overlay-px``: the reference maps' overlay size in the page (0: none).
overlay_option = click.option("--overlay-px", type=click.IntRange(0, 4096), default=640, show_default=True,
                              help="Longest edge of each reference map's overlay in the page, px (0: none).")


@click.command("view")
@click.argument("result", type=click.Path(path_type=Path))
@click.option("-c", "--catalog", "root", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Draw the result over this catalog's districts and reference maps.")
@output_option
@click.option("--basemap", "basemaps", multiple=True, metavar="NAME",
              help="Add a web-map layer by its xyzservices name (Esri.WorldImagery, OpenStreetMap.Mapnik), "
                   "off until switched on: it needs the network.")
@click.option("--tiles", "tile_urls", multiple=True, metavar="URL",
              help="Add a tile layer from an XYZ URL template (what dus serve prints), off until switched on.")
@overlay_option
@overwrite_option
def view_cmd(result, root, output, basemaps, tile_urls, overlay_px, overwrite):
    """Write RESULT as one self-contained map page (HTML; opens offline, from file://).

    RESULT is what dus writes: a locate output or positions.geojson, an evaluate-retrieval folder,
    a track (.geojson), a flight folder, a catalog folder, or the loop's message log (.geojsons,
    .csv). Layers (switchable, with a legend and a scale bar): the districts and reference maps
    (with -c), footprints, true and predicted positions joined by error lines coloured by metres,
    accuracy circles, and for a track its true and tracked paths, lost stretches and district
    changes; a click on a point shows its numbers.
    """
    from geotiles.files import check_not_input, check_output_path

    from ..resultmap import open_result
    from ..store import DistrictCatalog
    from ..webmap import tile_layer, write_page

    check_output_path(output, overwrite)
    if output.suffix.lower() not in (".html", ".htm"):
        raise click.UsageError("--output must be an .html file")
    check_not_input(output, [result] + ([root] if root else []))
    cat = DistrictCatalog.open(root) if root is not None else None
    res = open_result(result, cat, overlay_px=overlay_px)
    res.view.layers[:0] = [tile_layer(u) for u in tile_urls] + [tile_layer(n) for n in basemaps]
    write_page(output, res.view.title, [res.view])
    n = sum(len(ly.features) for ly in res.view.layers)
    click.echo(f"{res.kind}: {len(res.view.layers)} layers, {n} features -> {output}")


COMMANDS = (view_cmd,)
