"""Every result the project writes, as the layers of a map page (:mod:`catalog.webmap`).

:func:`open_result` tells what a path is (:data:`KINDS`) and reads it into a :class:`Result`:
its :class:`~catalog.webmap.MapView` and the positions it holds (lon/lat degrees, to check them
against a catalog). The kinds: ``positions`` (``dus locate``'s output, or any positions.geojson),
``evaluation`` (a ``dus evaluate-retrieval`` folder), ``track`` (``dus track``'s .geojson),
``flight`` (a ``dus fly`` folder), ``catalog`` (a catalog folder), ``messages`` (the loop's
message log, .geojsons or .csv). Errors are the geodesic metres the result itself recorded.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geotiles.geodesy import GEOD

from .errors import CatalogError, ViewError
from .webmap import ERROR_CLASSES, Layer, MapView, error_colour, error_legend, feature, line, map_overlay, point

KINDS = ("positions", "evaluation", "track", "flight", "catalog", "messages")
#: A result's positions must lie within this distance of a catalog's district to be drawn over it.
NEAR_DISTRICT_M = 1000.0
LOG_SUFFIXES = (".geojsons", ".geojsonl", ".jsonl")

TRUTH = "#222222"
TRACK = "#2166ac"
LOST = "#d73027"
FOOTPRINT = "#984ea3"
DISTRICT = "#ff7f00"


@dataclass
class Result:
    """A result read for the page: its kind, its map, and every position it holds (lon, lat)."""

    kind: str
    path: Path
    view: MapView
    positions: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))


def _not_ours(path: Path, why: str) -> ViewError:
    return ViewError(f"{path} is not a result dus writes ({why}): give a locate or evaluate-retrieval output, "
                     "a track, a flight folder, a catalog or a message log")


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise _not_ours(path, f"not JSON: {str(exc).splitlines()[0]}") from None


def result_kind(path: str | Path) -> str:
    """Which of :data:`KINDS` ``path`` is (raises :class:`ViewError` for none)."""
    path = Path(path)
    if path.is_dir():
        if (path / "catalog.json").is_file():
            return "catalog"
        if (path / "cameras.csv").is_file():
            return "flight"
        if (path / "retrieval.json").is_file() and (path / "positions.geojson").is_file():
            return "evaluation"
        raise _not_ours(path, "a folder with no catalog.json, cameras.csv or retrieval.json")
    if not path.is_file():
        raise ViewError(f"no such file or folder: {path}")
    suffix = path.suffix.lower()
    if suffix in LOG_SUFFIXES:
        return "messages"
    if suffix == ".csv":
        from localize.links import LOG_COLUMNS

        with open(path, newline="", encoding="utf-8", errors="replace") as fh:
            head = next(csv.reader(fh), [])
        if tuple(head) == LOG_COLUMNS:
            return "messages"
        raise _not_ours(path, "a CSV that is not a message log")
    doc = _read_json(path)
    if isinstance(doc, dict) and doc.get("type") == "Catalog" and "stac_version" in doc:
        return "catalog"
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection" or not isinstance(doc.get("features"), list):
        raise _not_ours(path, "not a GeoJSON FeatureCollection")
    props = [f.get("properties") or {} for f in doc["features"] if isinstance(f, dict)]
    if not props:
        raise ViewError(f"{path} holds no feature: nothing to show")
    if any({"state", "mode", "frame"} <= p.keys() for p in props):
        return "track"
    if any({"district", "score", "refined"} <= p.keys() for p in props) or any("error" in p for p in props):
        return "positions"
    if any(p.get("role") == "path" for p in props):
        return "flight"
    raise _not_ours(path, "a FeatureCollection with none of the properties of positions, a track or a flight")


def open_result(path: str | Path, catalog=None, *, overlay_px: int = 640) -> Result:
    """Read ``path`` (any of :data:`KINDS`) into a :class:`Result`; with ``catalog`` (a
    :class:`~catalog.store.DistrictCatalog`), its districts and reference maps are layers under
    the result's, and a result whose positions lie off every district is refused."""
    path = Path(path)
    kind = result_kind(path)
    res = {"positions": _positions, "evaluation": _evaluation, "track": _track, "flight": _flight,
           "catalog": _catalog_result, "messages": _messages}[kind](path, overlay_px)
    pts = res.positions
    if len(pts) and not (np.all(np.abs(pts[:, 0]) <= 180) and np.all(np.abs(pts[:, 1]) <= 90)):
        raise ViewError(f"{path}: coordinates out of lon/lat range (RFC 7946 GeoJSON is lon, lat degrees)")
    if catalog is not None and kind != "catalog":
        check_on_districts(res, catalog)
        res.view.focus = res.view.bounds()  # the result's own extent, not the whole catalog's
        res.view.layers[:0] = catalog_layers(catalog, overlay_px)
        res.view.legend += [{"label": "district", "colour": DISTRICT, "shape": "area"}]
    return res


def check_on_districts(res: Result, catalog) -> None:
    """Refuse a result none of whose positions lies within :data:`NEAR_DISTRICT_M` of a district."""
    pts = res.positions
    if not len(pts):
        return
    for d in catalog.districts():
        w, s, e, n = d.bbox
        lat0 = math.radians(0.5 * (s + n))
        dlat, dlon = NEAR_DISTRICT_M / 111_320.0, NEAR_DISTRICT_M / (111_320.0 * max(math.cos(lat0), 1e-6))
        inside = ((pts[:, 0] >= w - dlon) & (pts[:, 0] <= e + dlon) & (pts[:, 1] >= s - dlat) & (pts[:, 1] <= n + dlat))
        if inside.any():
            return
    raise ViewError(f"none of the {len(pts)} positions in {res.path} lies on the districts of the catalog at "
                    f"{catalog.root}: give the catalog the result was made with")


# -- the catalog ------------------------------------------------------------------------------------

def catalog_layers(catalog, overlay_px: int = 640) -> list[Layer]:
    """The reference maps (downsampled overlays; ``overlay_px`` 0: none) and the district outlines."""
    layers = []
    if overlay_px > 0:
        images = []
        for d in catalog.districts():
            a = d.artefacts.get("reference-map")
            if a is not None and a.path.is_file():
                images.append(map_overlay(a.path, f"{d.name} reference map", overlay_px))
        if images:
            layers.append(Layer("reference maps", "image", images=images))
    feats = []
    for d in catalog.districts():
        rows = [("slug", d.slug), ("style", d.style), ("zoom", d.zoom),
                ("providers", ", ".join(f"{k}: {v}" for k, v in d.providers.items())),
                ("store windows", ", ".join(f"{w:.0f} m" for w in d.windows_m) or None)]
        style = {"color": DISTRICT, "weight": 2, "fillOpacity": 0.03, "className": "dus-district"}
        feats.append(feature(d.geometry, style, rows, title=d.name))
    layers.append(Layer("districts", features=feats))
    areas = [feature(d.flight_area, {"color": DISTRICT, "weight": 1, "dashArray": "4 4", "fill": False},
                     [("district", d.name)], title="where both maps have valid pixels")
             for d in catalog.districts() if d.flight_area]
    if areas:
        layers.append(Layer("flight area", features=areas, visible=False))
    return layers


def _catalog_result(path: Path, overlay_px: int) -> Result:
    from .store import DistrictCatalog

    root = path if path.is_dir() else path.parent
    try:
        cat = DistrictCatalog.open(root)
    except CatalogError as exc:
        raise ViewError(f"cannot read the catalog at {root}: {str(exc).splitlines()[0]}") from None
    if not cat.districts():
        raise ViewError(f"the catalog at {root} has no district: nothing to show")
    view = MapView(f"catalog {root.name}: {len(cat.districts())} districts", catalog_layers(cat, overlay_px),
                   [{"label": "district", "colour": DISTRICT, "shape": "area"}])
    return Result("catalog", path, view)


# -- positions --------------------------------------------------------------------------------------

def positions_view(features: list[dict], title: str, note: str = "") -> tuple[MapView, np.ndarray]:
    """Predicted positions (coloured by their error), the truth joined to each by an error line,
    the retrieval's own answers (hidden) and the footprints ``dus locate --footprint`` adds."""
    pred, truth, errs, retr, foot, pts = [], [], [], [], [], []
    for f in features:
        g, p = f.get("geometry") or {}, f.get("properties") or {}
        if g.get("type") == "Polygon":
            foot.append(feature(g, {"color": FOOTPRINT, "weight": 1, "fillOpacity": 0.08, "className": "dus-footprint"},
                                [("image", p.get("image"))], title="footprint"))
            continue
        if g.get("type") != "Point":
            continue
        lon, lat = g["coordinates"][:2]
        pts.append((lon, lat))
        e = p.get("error_m")
        colour = error_colour(e)
        rows = [("error", _m(e)), ("paper's error (upper left)", _m(p.get("upper_left_error_m"))),
                ("retrieval error", _m(p.get("retrieval_error_m"))), ("confidence", p.get("confidence")),
                ("score", p.get("score")), ("heading", _deg(p.get("heading_deg"))),
                ("true heading", _deg(p.get("true_heading_deg"))), ("scale", p.get("scale")),
                ("district", p.get("district")), ("true district", p.get("true_district")),
                ("refined", p.get("refined")), ("source", p.get("source")), ("lon, lat", f"{lon:.6f}, {lat:.6f}")]
        name = p.get("image") or p.get("query")
        pred.append(feature(point(lon, lat), {"radius": 6, "color": "#fff", "weight": 1.5, "fillColor": colour,
                                              "fillOpacity": 0.95, "className": "dus-predicted"}, rows, title=name))
        if p.get("true_lon") is not None:
            tl, tt = p["true_lon"], p["true_lat"]
            pts.append((tl, tt))
            truth.append(feature(point(tl, tt), {"radius": 4, "color": TRUTH, "weight": 1.5, "fillColor": "#fff",
                                                 "fillOpacity": 1, "className": "dus-truth"},
                                 [("query", name), ("lon, lat", f"{tl:.6f}, {tt:.6f}")], title="truth"))
            errs.append(feature(line([(tl, tt), (lon, lat)]),
                                {"color": colour, "weight": 2.5, "className": "dus-error"},
                                [("error", _m(e)), ("query", name)], title="error"))
        if p.get("retrieved_lon") is not None:
            retr.append(feature(point(p["retrieved_lon"], p["retrieved_lat"]),
                                {"radius": 3, "color": "#555", "weight": 1, "fillColor": "#bbb", "fillOpacity": 1},
                                [("query", name), ("retrieval error", _m(p.get("retrieval_error_m")))],
                                title="retrieval's answer"))
    if not pred:
        raise ViewError(f"{title}: no position to show (every feature is an error or has no point)")
    layers = [Layer("footprints", features=foot)] if foot else []
    layers += [Layer("error lines", features=errs), Layer("truth", features=truth)] if truth else []
    if retr:
        layers.append(Layer("retrieval's answers", features=retr, visible=False))
    layers.append(Layer("predicted positions", features=pred))
    legend = [{"label": "predicted position", "colour": TRACK, "shape": "point"}]
    if truth:
        legend += [{"label": "true position", "colour": TRUTH, "shape": "circle"}] + error_legend()
    if foot:
        legend.append({"label": "footprint", "colour": FOOTPRINT, "shape": "area"})
    failed = sum(1 for f in features if (f.get("properties") or {}).get("error") and not f.get("geometry"))
    note = note + (f" {failed} images could not be localized (their reasons are in the file)." if failed else "")
    return MapView(title, layers, legend, note.strip()), np.asarray(pts, np.float64).reshape(-1, 2)


def _features(path: Path) -> list[dict]:
    doc = _read_json(path)
    feats = doc.get("features") if isinstance(doc, dict) else None
    if not isinstance(feats, list):
        raise _not_ours(path, "not a GeoJSON FeatureCollection")
    if not feats:
        raise ViewError(f"{path} holds no feature: nothing to show")
    return [f for f in feats if isinstance(f, dict)]


def _positions(path: Path, overlay_px: int) -> Result:
    feats = _features(path)
    errors = [f["properties"]["error_m"] for f in feats if (f.get("properties") or {}).get("error_m") is not None]
    note = _error_note(errors)
    view, pts = positions_view(feats, f"{path.name}: {sum(1 for f in feats if _is_point(f))} positions", note)
    return Result("positions", path, view, pts)


def _evaluation(path: Path, overlay_px: int) -> Result:
    res = _read_json(path / "retrieval.json")
    feats = _features(path / "positions.geojson")
    store = res.get("store", {}) if isinstance(res, dict) else {}
    errors = [q.get("error_m") for q in res.get("queries", [])] if isinstance(res, dict) else []
    note = (f"dus evaluate-retrieval, seed {res.get('seed')}, {res.get('per_district')} queries a district, "
            f"{store.get('tap')} store of {store.get('window_px')} px windows. " + _error_note(errors))
    view, pts = positions_view(feats, f"{path.name}: {len(errors)} query windows", note)
    return Result("evaluation", path, view, pts)


def _is_point(f: dict) -> bool:
    return (f.get("geometry") or {}).get("type") == "Point"


def _error_note(errors: list) -> str:
    e = np.asarray([v for v in errors if v is not None], np.float64)
    if not len(e):
        return ""
    return (f"Error: median {np.median(e):.1f} m, p90 {np.percentile(e, 90):.1f} m, "
            f"{np.mean(e <= 10):.0%} within 10 m, {np.mean(e <= 25):.0%} within 25 m, "
            f"{np.mean(e <= 100):.0%} within 100 m ({len(e)} positions).")


def _m(v) -> str | None:
    return None if v is None else f"{v:.1f} m"


def _deg(v) -> str | None:
    return None if v is None else f"{v:.1f}°"


# -- a track ----------------------------------------------------------------------------------------

def track_view(frames: list[dict], title: str) -> tuple[MapView, np.ndarray]:
    """A tracked flight (``dus track``'s per-frame records): the true path, the tracked path,
    the stretches not tracked, errors, the 95 % accuracy circles, and where the district changes."""
    frames = sorted(frames, key=lambda f: f.get("frame", 0))
    true_path = [(f["true_lon"], f["true_lat"]) for f in frames if f.get("true_lon") is not None]
    pos, circles, errs, changes, tracked, lost, pts = [], [], [], [], [], [], []
    seg: list = []
    gap: list = []
    prev_district = None
    for f in frames:
        has_truth = f.get("true_lon") is not None
        if has_truth:
            pts.append((f["true_lon"], f["true_lat"]))
        if f.get("lon") is None:
            if len(seg) >= 2:
                tracked.append(seg)
            seg = []
            if has_truth:
                gap.append((f["true_lon"], f["true_lat"]))
            continue
        if len(gap) >= 1:
            lost.append(gap)
        gap = []
        lon, lat = f["lon"], f["lat"]
        pts.append((lon, lat))
        seg.append((lon, lat))
        e = f.get("error_m")
        colour = error_colour(e)
        rows = [("frame", f.get("frame")), ("time", _s(f.get("time_s"))), ("state", f.get("state")),
                ("mode", f.get("mode")), ("fix", f.get("fix")), ("error", _m(e)), ("sigma", _m(f.get("sigma_m"))),
                ("95 % radius", _m(f.get("radius95_m"))), ("confidence", f.get("confidence")),
                ("heading", _deg(f.get("heading_deg"))), ("district", f.get("district")),
                ("true district", f.get("true_district")), ("seconds", f.get("seconds"))]
        pos.append(feature(point(lon, lat), {"radius": 5, "color": "#fff", "weight": 1.5, "fillColor": colour,
                                             "fillOpacity": 0.95, "className": "dus-position"}, rows,
                           title=f"frame {f.get('frame')}"))
        if f.get("radius95_m"):
            circles.append(feature(point(lon, lat), {"color": TRACK, "weight": 1, "fillOpacity": 0.06,
                                                     "className": "dus-accuracy"}, radius_m=f["radius95_m"]))
        if has_truth:
            errs.append(feature(line([(f["true_lon"], f["true_lat"]), (lon, lat)]),
                                {"color": colour, "weight": 2, "className": "dus-error"},
                                [("frame", f.get("frame")), ("error", _m(e))], title="error"))
        d = f.get("district")
        if prev_district is not None and d != prev_district:
            changes.append(feature(point(lon, lat), {"radius": 9, "color": DISTRICT, "weight": 3, "fill": False,
                                                     "className": "dus-district-change"},
                                   [("frame", f.get("frame")), ("from", prev_district), ("to", d)],
                                   title="district change"))
        prev_district = d
    if len(seg) >= 2:
        tracked.append(seg)
    if gap:
        lost.append(gap)
    if not frames:
        raise ViewError(f"{title}: no frame in the track")
    layers = []
    if len(true_path) >= 2:
        layers.append(Layer("true path", features=[feature(line(true_path), {"color": TRUTH, "weight": 2,
                                                                            "dashArray": "5 5",
                                                                            "className": "dus-true-path"})]))
    if lost:
        layers.append(Layer("not tracked (lost or tentative)", features=[
            feature(line(g) if len(g) > 1 else point(*g[0]),
                    {"color": LOST, "weight": 6, "opacity": 0.5, "radius": 5, "className": "dus-lost"},
                    [("frames", len(g))], title="no position") for g in lost]))
    layers += [Layer("accuracy (95 %)", features=circles), Layer("error lines", features=errs),
               Layer("tracked path", features=[feature(line(s), {"color": TRACK, "weight": 3,
                                                                 "className": "dus-tracked-path"}) for s in tracked])]
    if changes:
        layers.append(Layer("district changes", features=changes))
    layers.append(Layer("tracked positions", features=pos))
    legend = ([{"label": "true path", "colour": TRUTH, "shape": "dash"}] if true_path else []) + [
        {"label": "tracked path", "colour": TRACK, "shape": "line"},
        {"label": "accuracy circle (95 %)", "colour": TRACK, "shape": "circle"}]
    legend += [{"label": "not tracked", "colour": LOST, "shape": "line"}] if lost else []
    legend += [{"label": "district change", "colour": DISTRICT, "shape": "circle"}] if changes else []
    legend += error_legend() if errs else []
    e = [f.get("error_m") for f in frames if f.get("lon") is not None]
    note = (f"{len(frames)} frames, {len(pos)} with a position, {sum(bool(f.get('fix')) for f in frames)} fixes. "
            + _error_note(e))
    return MapView(title, layers, legend, note), np.asarray(pts, np.float64).reshape(-1, 2)


def _s(v) -> str | None:
    return None if v is None else f"{v:.1f} s"


def _track(path: Path, overlay_px: int) -> Result:
    frames = [f.get("properties") or {} for f in _features(path)]
    frames = [p for p in frames if "state" in p and "frame" in p]
    view, pts = track_view(frames, f"{path.name}: a tracked flight")
    return Result("track", path, view, pts)


# -- a flight folder --------------------------------------------------------------------------------

def footprint_polygon(lon: float, lat: float, side_m: float, heading_deg: float) -> dict:
    """The ground square (``side_m`` metres, its top towards ``heading_deg``) centred on (lon, lat)."""
    az = [heading_deg + a for a in (-45.0, 45.0, 135.0, 225.0, -45.0)]
    lons, lats, _ = GEOD.fwd([lon] * 5, [lat] * 5, az, [side_m / math.sqrt(2)] * 5)
    return {"type": "Polygon", "coordinates": [[[float(a), float(b)] for a, b in zip(lons, lats)][::-1]]}


def _flight(path: Path, overlay_px: int) -> Result:
    from localize.errors import FlightError
    from localize.flight import read_flight
    from localize.queries import gsd_from_camera

    root = path if path.is_dir() else path.parent
    try:
        fl = read_flight(root)
    except FlightError as exc:
        raise ViewError(f"cannot read the flight at {root}: {str(exc).splitlines()[0]}") from None
    planned = []
    poses = root / "poses.geojson"
    if poses.is_file():
        planned = [f for f in _features(poses) if (f.get("properties") or {}).get("role") == "path"]
    frames, foot, pts = [], [], []
    for r, t in zip(fl.readings, fl.truth or []):
        pts.append((t.lon, t.lat))
        side = gsd_from_camera(r.altitude_m, r.fov_deg, 1)  # the frame's width on the ground
        head = t.heading_deg if t.heading_deg is not None else 0.0
        frames.append(feature(point(t.lon, t.lat), {"radius": 4, "color": "#fff", "weight": 1, "fillColor": TRUTH,
                                                    "fillOpacity": 0.9, "className": "dus-frame"},
                              [("frame", t.index), ("image", r.image), ("time", _s(r.time_s)),
                               ("heading", _deg(t.heading_deg)), ("altitude", _m(r.altitude_m)),
                               ("footprint", _m(side)), ("pitch", _deg(t.pitch_deg)), ("district", t.district),
                               ("outside the maps", t.outside)], title=f"frame {t.index}"))
        foot.append(feature(footprint_polygon(t.lon, t.lat, side, head),
                            {"color": FOOTPRINT, "weight": 1, "fillOpacity": 0.04, "className": "dus-footprint"},
                            [("frame", t.index)], title="footprint"))
    if not frames:
        raise ViewError(f"the flight at {root} has no poses.geojson: no true position to show")
    layers = [Layer("footprints", features=foot, visible=len(foot) <= 200)]
    if planned:
        layers.append(Layer("planned path", features=[
            feature(f["geometry"], {"color": TRUTH, "weight": 2, "dashArray": "5 5", "className": "dus-true-path"})
            for f in planned]))
    layers.append(Layer("frames (true positions)", features=frames))
    legend = [{"label": "frame (true position)", "colour": TRUTH, "shape": "point"},
              {"label": "planned path", "colour": TRUTH, "shape": "dash"},
              {"label": "footprint", "colour": FOOTPRINT, "shape": "area"}]
    return Result("flight", path, MapView(f"flight {root.name}: {len(frames)} frames", layers, legend),
                  np.asarray(pts, np.float64).reshape(-1, 2))


# -- the loop's messages ----------------------------------------------------------------------------

def messages_view(records: list[dict], title: str) -> tuple[MapView, np.ndarray]:
    """The fixes sent (coloured by their accuracy, with its circle), joined where consecutive."""
    fixes, circles, paths, pts = [], [], [], []
    seg: list = []
    for r in records:
        if not r.get("fix_type") or r["fix_type"] < 2 or r.get("lat") is None:
            if len(seg) >= 2:
                paths.append(seg)
            seg = []
            continue
        lon, lat = float(r["lon"]), float(r["lat"])
        pts.append((lon, lat))
        seg.append((lon, lat))
        acc = r.get("horiz_accuracy_m")
        fixes.append(feature(point(lon, lat), {"radius": 3, "color": TRACK, "weight": 1, "fillColor": error_colour(acc),
                                               "fillOpacity": 0.9, "className": "dus-fix"},
                             [("flight time", _s(r.get("flight_s"))), ("fix type", int(r["fix_type"])),
                              ("horizontal accuracy", _m(acc)), ("sigma", _m(r.get("sigma_m"))),
                              ("hdop", r.get("hdop")),
                              ("velocity north, east", f"{r.get('v_north') or 0:.1f}, {r.get('v_east') or 0:.1f} m/s"),
                              ("frame", None if r.get("frame") is None else int(r["frame"])),
                              ("latency", None if r.get("latency_s") is None else f"{r['latency_s']:.2f} s")],
                             title="fix sent"))
        if acc:
            circles.append(feature(point(lon, lat), {"color": TRACK, "weight": 0.5, "fillOpacity": 0.03,
                                                     "className": "dus-accuracy"}, radius_m=acc))
    if len(seg) >= 2:
        paths.append(seg)
    if not records:
        raise ViewError(f"{title}: the log holds no message")
    layers = [Layer("accuracy", features=circles, visible=len(circles) <= 500),
              Layer("fixes joined", features=[feature(line(s), {"color": TRACK, "weight": 2}) for s in paths]),
              Layer("fixes sent", features=fixes)]
    legend = [{"label": f"accuracy {label}", "colour": c, "shape": "point"} for _, c, label in ERROR_CLASSES]
    note = (f"{len(records)} messages, {len(fixes)} fixes, {len(records) - len(fixes)} with no fix "
            "(lost, tentative, or coasted too long).")
    return MapView(title, layers, legend, note), np.asarray(pts, np.float64).reshape(-1, 2)


def _messages(path: Path, overlay_px: int) -> Result:
    from localize.links import LOG_COLUMNS, read_log

    try:
        records = read_log(path)
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise _not_ours(path, f"not a message log: {str(exc).splitlines()[0]}") from None
    if records and not set(LOG_COLUMNS) <= set(records[0]):
        raise _not_ours(path, "records without the message log's columns")
    view, pts = messages_view(records, f"{path.name}: messages sent")
    return Result("messages", path, view, pts)
