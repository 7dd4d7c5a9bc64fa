"""Offline map pages: one HTML file that carries Leaflet, its CSS and every layer's data.

A page opens from ``file://`` with no network: Leaflet comes from the registry package
``XStatic-Leaflet`` (the library's own release files, no other code) and is written into the
page, its CSS's images as ``data:`` URIs; the project's own drawing code is ``web/dusmap.js``.
Each map is a :class:`MapView` (layers, a legend), written as a JSON block that the script
draws; vector layers are GeoJSON (lon/lat, RFC 7946) whose features carry their own style
(``_style``: Leaflet path options), popup rows (``_popup``: label, value) and, for accuracy
circles, a radius in ground metres (``_radius_m``). Nothing leaves the page but a tile layer
asked for (:func:`tile_layer`: a ``dus serve`` address or a web-map provider).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

from geotiles.files import atomic_write_text

from .errors import ViewError

WEB = Path(__file__).with_name("web")

#: Error classes (upper bound in metres, colour, label): the recall thresholds of the reports.
ERROR_CLASSES = ((10.0, "#1a9850", "within 10 m"), (25.0, "#91cf60", "10-25 m"), (100.0, "#fc8d59", "25-100 m"),
                 (math.inf, "#d73027", "over 100 m"))
UNKNOWN_COLOUR = "#777777"


def error_colour(error_m: float | None) -> str:
    """The colour of an error in metres (:data:`ERROR_CLASSES`; grey when unknown)."""
    if error_m is None or not math.isfinite(error_m):
        return UNKNOWN_COLOUR
    return next(c for top, c, _ in ERROR_CLASSES if error_m <= top)


def error_legend() -> list[dict]:
    return [{"label": f"error {label}", "colour": c, "shape": "line"} for _, c, label in ERROR_CLASSES]


@dataclass
class Layer:
    """One switchable layer: ``vector`` (GeoJSON features), ``image`` (overlays: ``images``, each
    ``{"url", "bounds": [[south, west], [north, east]], "name"}``) or ``tiles`` (``url``, an XYZ
    template, with its ``attribution``)."""

    name: str
    kind: str = "vector"
    features: list[dict] = field(default_factory=list)
    images: list[dict] = field(default_factory=list)
    url: str | None = None
    attribution: str = ""
    max_zoom: int = 19
    subdomains: str = ""
    visible: bool = True

    def to_dict(self) -> dict:
        d: dict = {"name": self.name, "kind": self.kind, "visible": self.visible}
        if self.kind == "vector":
            d["features"] = {"type": "FeatureCollection", "features": self.features}
        elif self.kind == "image":
            d["images"] = self.images
        else:
            d.update(url=self.url, attribution=self.attribution, max_zoom=self.max_zoom, subdomains=self.subdomains)
        return d

    def lonlats(self) -> np.ndarray:
        """Every vertex of the layer (lon, lat), image corners included."""
        pts: list = []
        for f in self.features:
            _vertices((f.get("geometry") or {}).get("coordinates"), pts)
        for im in self.images:
            (s, w), (n, e) = im["bounds"]
            pts += [(w, s), (e, n)]
        return np.asarray(pts, np.float64).reshape(-1, 2)


def _vertices(coords, out: list) -> None:
    if coords is None:
        return
    if len(coords) and isinstance(coords[0], (int, float)):
        out.append((float(coords[0]), float(coords[1])))
        return
    for c in coords:
        _vertices(c, out)


@dataclass
class MapView:
    """One map on a page: its layers (drawn in order), legend rows (``label``, ``colour``,
    ``shape``: point, line, dash, area, circle), and, for the live page, where its events come
    from (``{"events": "/events", "trail": N}``)."""

    title: str
    layers: list[Layer]
    legend: list[dict] = field(default_factory=list)
    note: str = ""
    live: dict | None = None
    #: where the map opens, [[south, west], [north, east]] [default: :meth:`bounds`]
    focus: list[list[float]] | None = None

    def bounds(self) -> list[list[float]] | None:
        """[[south, west], [north, east]] of every visible vector layer (all layers if none)."""
        shown = [ly for ly in self.layers if ly.kind != "tiles"]
        pts = [ly.lonlats() for ly in shown if ly.visible] or [ly.lonlats() for ly in shown]
        pts = np.concatenate(pts) if pts else np.empty((0, 2))
        pts = pts[np.isfinite(pts).all(axis=1)]
        if not len(pts):
            return None
        (w, s), (e, n) = pts.min(axis=0), pts.max(axis=0)
        return [[float(s), float(w)], [float(n), float(e)]]

    def to_dict(self) -> dict:
        return {"title": self.title, "layers": [ly.to_dict() for ly in self.layers], "legend": self.legend,
                "bounds": self.focus or self.bounds(), **({"live": self.live} if self.live else {})}


def feature(geometry: dict | None, style: dict, popup: list[tuple[str, object]] | None = None,
            title: str | None = None, radius_m: float | None = None) -> dict:
    """A GeoJSON feature styled for the page: ``popup`` rows are (label, value), values shown as
    given (floats to 4 significant digits, None left out)."""
    props: dict = {"_style": style}
    if popup:
        props["_popup"] = [[k, _shown(v)] for k, v in popup if v is not None]
    if title:
        props["_title"] = title
    if radius_m is not None:
        props["_radius_m"] = float(radius_m)
    return {"type": "Feature", "geometry": geometry, "properties": props}


def _shown(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.7g}"
    return str(v)


def point(lon: float, lat: float) -> dict:
    return {"type": "Point", "coordinates": [float(lon), float(lat)]}


def line(coords) -> dict:
    return {"type": "LineString", "coordinates": [[float(a), float(b)] for a, b in coords]}


def tile_layer(spec: str, name: str | None = None) -> Layer:
    """A web-map tile layer: an XYZ URL template (``dus serve``'s address: ``http://127.0.0.1:8000/{z}/{x}/{y}.png``)
    or an xyzservices provider's name (``Esri.WorldImagery``), with its attribution. Hidden at
    first: the page draws nothing from the network until the layer is switched on."""
    from geotiles.providers import xyz_provider

    if "://" in spec:
        if not all(k in spec for k in ("{z}", "{x}")) or not ("{y}" in spec or "{-y}" in spec):
            raise ViewError(f"a tile layer's URL must hold {{z}}, {{x}} and {{y}}, got {spec!r}")
        return Layer(name or "tiles", "tiles", url=spec.replace("{-y}", "{y}"), attribution=spec.split("/")[2],
                     visible=False)
    p = xyz_provider(spec)
    return Layer(name or p.name, "tiles", url=p.template, attribution=p.terms, max_zoom=p.max_zoom,
                 subdomains="".join(p.subdomains), visible=False)


# -- the page ---------------------------------------------------------------------------------------

@cache
def leaflet_assets() -> tuple[str, str]:
    """Leaflet's script and CSS (its images inlined as data: URIs), from XStatic-Leaflet."""
    try:
        import xstatic.pkg.leaflet as xs
    except ImportError:  # a dependency of the project: only a broken environment lacks it
        raise ViewError("the map page needs Leaflet's files: pip install XStatic-Leaflet") from None
    base = Path(xs.BASE_DIR)
    css = (base / "leaflet.css").read_text(encoding="utf-8")

    def inline(m: re.Match) -> str:
        f = base / m.group(1)
        return f"url(data:image/png;base64,{base64.b64encode(f.read_bytes()).decode()})" if f.is_file() else m.group(0)

    css = re.sub(r"url\((images/[\w.-]+\.png)\)", inline, css)
    js = (base / "leaflet.js").read_text(encoding="utf-8")
    js = re.sub(r"//# sourceMappingURL=\S+", "", js)  # no request for a map file that is not there
    return js, css


def _script(text: str) -> str:
    return text.replace("</", "<\\/")


def page_html(title: str, maps: list[MapView], *, body_html: str = "", places: dict[int, str] | None = None) -> str:
    """The whole page: ``body_html`` (already HTML) with the maps after it, or each map ``i`` in
    place of the marker ``places[i]`` that ``body_html`` holds."""
    js, css = leaflet_assets()
    own_js = (WEB / "dusmap.js").read_text(encoding="utf-8")
    own_css = (WEB / "dusmap.css").read_text(encoding="utf-8")
    blocks = []
    for i, m in enumerate(maps):
        note = f"<div class='dus-note'>{html.escape(m.note)}</div>" if m.note else ""
        blocks.append(f"<div class='dus-map-title'>{html.escape(m.title)}</div>{note}"
                      f"<div class='dus-map' id='dus-map-{i}'></div>"
                      f"<script type='application/json' class='dus-map-data' data-for='dus-map-{i}'>"
                      f"{_script(json.dumps(m.to_dict(), allow_nan=False, separators=(',', ':')))}</script>")
    body = body_html
    for i, marker in (places or {}).items():
        body = body.replace(marker, blocks[i], 1)
    rest = "".join(b for i, b in enumerate(blocks) if i not in (places or {}))
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            "<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>{html.escape(title)}</title><style>{css}</style><style>{own_css}</style>"
            f"<script>{_script(js)}</script></head>\n<body>{body}{rest}"
            f"<script>{_script(own_js)}</script></body></html>\n")


def write_page(path: str | Path, title: str, maps: list[MapView], **kw) -> Path:
    """Write :func:`page_html` to ``path`` atomically."""
    atomic_write_text(Path(path), page_html(title, maps, **kw))
    return Path(path)


# -- imagery ----------------------------------------------------------------------------------------

def map_overlay(path: str | Path, name: str, max_px: int = 640) -> dict:
    """A downsampled overlay of a district map, warped to Web Mercator (EPSG:3857: Leaflet's own
    plane, so the picture lies where the map does; :meth:`geotiles.maps.DistrictMap.mercator`):
    an image dict for an ``image`` layer, JPEG where every pixel is valid, PNG with transparency
    where some are not."""
    from PIL import Image
    from rasterio.warp import transform_bounds

    from geotiles.maps import DistrictMap

    with DistrictMap(path) as m:
        bounds = m.mercator_bounds()
        w_m, h_m = bounds[2] - bounds[0], bounds[3] - bounds[1]
        k = max(w_m, h_m) / max_px
        w, h = max(1, round(w_m / k)), max(1, round(h_m / k))
        rgb, valid = m.mercator(bounds, w, h)
    west, south, east, north = transform_bounds("EPSG:3857", "EPSG:4326", *bounds)
    img = np.moveaxis(rgb, 0, -1)
    buf = io.BytesIO()
    if valid.all():
        Image.fromarray(img).save(buf, format="JPEG", quality=80)
        mime = "image/jpeg"
    else:
        Image.fromarray(np.dstack([img, valid.astype(np.uint8) * 255])).save(buf, format="PNG", optimize=True)
        mime = "image/png"
    return {"url": f"data:{mime};base64,{base64.b64encode(buf.getvalue()).decode()}",
            "bounds": [[south, west], [north, east]], "name": name}
