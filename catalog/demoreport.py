"""The demo's report: district thumbnails, the contact sheet and ``report.md`` from ``report.json``'s figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geotiles.imaging import write_png
from geotiles.maps import DistrictMap


def thumbnail(path: Path, out: Path, max_px: int = 320) -> np.ndarray:
    """Write a PNG overview of a district map (masked pixels white); returns the RGB array."""
    with DistrictMap(path) as m:
        rgb = m.thumbnail(max_px)
    write_png(out, rgb)
    return rgb


def contact_sheet(rows: list[tuple[str, np.ndarray, np.ndarray]], out: Path, cell: int = 200) -> None:
    """One PNG: each district's reference (top) and query (bottom) rendering side by side."""
    import cv2

    cols = []
    for name, ref, qry in rows:
        pair = [cv2.resize(x, (cell, cell), interpolation=cv2.INTER_AREA) for x in (ref, qry)]
        label = np.full((22, cell, 3), 255, np.uint8)
        cv2.putText(label, name[:22], (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cols.append(np.vstack([label, pair[0], np.full((4, cell, 3), 255, np.uint8), pair[1]]))
    write_png(out, np.hstack([np.hstack([c, np.full((c.shape[0], 4, 3), 255, np.uint8)]) for c in cols]))


def flight_markdown(f: dict) -> str:
    """The flight section of the report: what was flown and a table of its errors in metres."""
    def fig(d: dict, key: str, fmt: str = "{:.1f}") -> str:
        return fmt.format(d[key]) if d and d.get(key) is not None else "-"

    e, one = f["track_error_m"], f["single_error_m"]
    rows = [f"{f['frames']} frames along {f['length_m']} m at {f['speed_mps']} m/s over "
            f"{', '.join(f['districts'])} (adjoining districts), camera at {f['altitude_m']:.0f} m with a "
            f"{f['fov_deg']:.0f} degree field of view, default faults (compass, altimeter, tilt, blur, exposure), "
            f"seed {f['seed']}. The filter converged at frame {f['converged_at']}; errors from there on.", "",
            "| | district accuracy | median (m) | p90 (m) | max (m) | within 25 m |", "|---|---|---|---|---|---|",
            f"| single frames | {fig(f, 'single_district_accuracy', '{:.1%}')} | {fig(one, 'median')} | "
            f"{fig(one, 'p90')} | {fig(one, 'max')} | {fig(one, 'within_25m', '{:.0%}')} |",
            f"| tracked | {fig(f, 'district_accuracy', '{:.1%}')} | {fig(e, 'median')} | {fig(e, 'p90')} | "
            f"{fig(e, 'max')} | {fig(e, 'within_25m', '{:.0%}')} |"]
    return "\n".join(rows)


def markdown_report(r: dict) -> str:
    """``report.md`` from the figures of ``report.json``."""
    lines = [
        "# Deep Urban Signatures: demo on the synthetic city", "",
        f"Seven districts of {r['district_size_px_at_zoom17']} px (zoom 17), two renderings each "
        "(reference as the on-board map, query as drone footage), fetched over loopback HTTP.", "",
        "![districts](districts.png)", "",
        "| district | style | map (px) |", "|---|---|---|",
    ]
    lines += [f"| {d['name']} | {d['style']} | {d['map_px'][0]} x {d['map_px'][1]} |" for d in r["districts"]]
    b = r["colour_histogram_baseline"]
    lines += ["", "## How hard is it?", "",
              f"Colour alone ({b['protocol']}): nearest centroid {b['nearest_centroid']:.1%}, "
              f"5-NN {b['knn']:.1%}, chance {b['chance']:.1%}.", ""]
    c = r["stages"].get("classifier")
    if c:
        lines += ["## District classification", "",
                  f"{c['backbone']} features, global average pooling, a dense layer (Adam): trained on "
                  f"{c['train_patches']} reference patches of {c['window_px']} px, tested on {c['test_patches']} "
                  f"jittered query patches: **{c['cross_provider_accuracy']:.1%}** (colour alone: "
                  f"{b['knn']:.1%}).", "", "![confusion](confusion.png)", ""]
    q = r["stages"].get("retrieval")
    if q:
        lines += ["## Where in the district?", "",
                  f"Each district's reference map is indexed densely ({q['store']['tap']}, "
                  f"{q['store']['window_px']} px windows every {q['store']['stride_px']:.0f} px, "
                  f"{q['bytes_per_patch']} bytes per window). {q['queries']} query windows cut from the query rendering "
                  f"at random places are localized: retrieval alone **{q['retrieval']['mean_m']:.1f} m mean, "
                  f"{q['retrieval']['median_m']:.1f} m median**; refined **{q['refined']['mean_m']:.1f} m mean, "
                  f"{q['refined']['median_m']:.1f} m median** ({q['seconds_per_query']} s per query). "
                  "The query rendering is misregistered by 4.3 m on purpose, so a few metres is the floor. "
                  "Predicted positions: [positions.geojson](positions.geojson).", "",
                  (Path(r["out"]) / "retrieval.md").read_text() if "out" in r else "", ""]
    f = r["stages"].get("flight")
    if f:
        lines += ["## A flight across a district boundary", "", flight_markdown(f), "",
                  "![track](track-map.png)", "", "![errors](track-errors.png)", ""]
    for name, s in r["stages"].items():
        lines.append(f"- stage `{name}`: {s}")
    lines += ["", f"Total: {r['seconds']} s.", ""]
    return "\n".join(lines)


#: The report's sections followed by a map on the demo's page, and what the map shows.
PAGE_MAPS = {"Where in the district?": ("positions.geojson", "catalog"),
             "A flight across a district boundary": ("track.geojson", "flight-catalog")}


def report_page(out: Path, report_md: str) -> Path:
    """``index.html`` beside ``report.md``: the report as a page, each section of :data:`PAGE_MAPS`
    followed by its map (the result over its catalog's districts and reference maps; see
    :mod:`catalog.resultmap`), Leaflet inside the page, so it opens offline."""
    import markdown

    from .resultmap import open_result
    from .store import DistrictCatalog
    from .webmap import write_page

    parts = ("\n" + report_md).split("\n## ")
    body, maps, places = [markdown.markdown(parts[0], extensions=["tables"])], [], {}
    for part in parts[1:]:
        body.append(markdown.markdown("## " + part, extensions=["tables"]))
        title = part.split("\n", 1)[0].strip()
        if title in PAGE_MAPS:
            result, catalog = PAGE_MAPS[title]
            if (out / result).is_file() and (out / catalog).is_dir():
                res = open_result(out / result, DistrictCatalog.open(out / catalog))
                places[len(maps)] = f"<!-- map {len(maps)} -->"
                body.append(places[len(maps)])
                maps.append(res.view)
    html = "<div class='report'>" + "\n".join(body) + "</div>"
    return write_page(out / "index.html", "Deep Urban Signatures: demo", maps, body_html=html, places=places)
