"""A tracked flight's files: the track as GeoJSON, a CSV per frame, an error plot and a map.

``TRACK.geojson`` holds the estimated track as a LineString (the tracking frames) and one
feature per frame with its figures (``error_m`` when the truth is known): a Point at the
track's position for a tracking frame, no geometry for any other (its answer, if any, stays
in the properties as ``answer_lon``/``answer_lat``: it is no position);
``TRACK.csv`` the same per frame; ``TRACK-errors.png`` the error (and confidence) over
time, single-frame answers beside the fused ones; ``TRACK-map.png`` the true and estimated
tracks over the reference maps, with each district's outline; ``TRACK-summary.json`` the
figures (:class:`localize.track.TrackSummary`).
"""

from __future__ import annotations

import csv
import io
from dataclasses import fields
from pathlib import Path

import numpy as np

from geotiles.files import atomic_output, atomic_write_text, dumps_json
from geotiles.geodesy import feature_collection, from_lonlat, point_feature
from geotiles.maps import DistrictMap

from .track import FrameTrack, TrackSummary


def track_geojson(frames: list[FrameTrack]) -> dict:
    """The track (LineString of the tracking frames' positions) and one feature per frame (RFC
    7946): a Point where the frame has a position, else no geometry."""
    line = [[f.lon, f.lat] for f in frames if f.lon is not None]
    feats = []
    if len(line) >= 2:
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": line},
                      "properties": {"role": "track", "frames": len(line)}})
    for f in frames:
        if f.lon is None:
            feats.append({"type": "Feature", "geometry": None, "properties": f.to_dict()})
        else:
            feats.append(point_feature(f.lon, f.lat, f.to_dict()))
    return feature_collection(feats)


#: Decimal places of a degree in ``TRACK.csv``: 1e-7 degree is at most 1.1 cm on the ground
#: (MAVLink's degE7). Seven significant digits, as the other numbers are written, would keep
#: five places of a longitude under 100 degrees (up to 1.1 m) and four beyond (up to 11 m).
DEGREE_DECIMALS = 7


def _cell(name: str, value: object) -> object:
    """A field's CSV cell (the writer turns what is not a string into one)."""
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.{DEGREE_DECIMALS}f}" if name.endswith(("lon", "lat")) else f"{value:.7g}"
    return value


def track_csv(frames: list[FrameTrack]) -> str:
    """One CSV row a frame, every :class:`~localize.track.FrameTrack` field (degrees to
    :data:`DEGREE_DECIMALS` places, other numbers to 7 significant digits)."""
    names = [x.name for x in fields(FrameTrack)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for f in frames:
        w.writerow([_cell(n, getattr(f, n)) for n in names])
    return buf.getvalue()


def read_track_csv(path: str | Path) -> list[FrameTrack]:
    """The frames of a ``track.csv`` that :func:`write_track` wrote (numbers, flags and empty
    cells read back as float, bool and None)."""
    types = {x.name: x.type for x in fields(FrameTrack)}
    frames = []
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            vals = {}
            for k, v in row.items():
                t = str(types.get(k, "str"))
                if v == "":
                    vals[k] = None
                elif t.startswith("bool"):
                    vals[k] = v == "True"
                elif t.startswith("int"):
                    vals[k] = int(v)
                elif t.startswith("float"):
                    vals[k] = float(v)
                else:
                    vals[k] = v
            frames.append(FrameTrack(**{k: v for k, v in vals.items() if k in types}))
    return frames


def plot_errors(frames: list[FrameTrack], path: Path, title: str) -> None:
    """Error over time (fused and single-frame) and confidence, as PNG."""
    from geotiles.imaging import pyplot

    plt = pyplot()

    t = np.array([f.time_s for f in frames])
    fig, ax = plt.subplots(figsize=(9, 4), dpi=110)
    e = np.array([np.nan if f.error_m is None else f.error_m for f in frames])
    s = np.array([np.nan if f.single_error_m is None else f.single_error_m for f in frames])
    if np.isfinite(s).any():
        ax.plot(t, s, ".", color="0.6", ms=4, label="single frame")
    ax.plot(t, e, "-", color="tab:blue", lw=1.5, label="track")
    fixes = np.array([f.fix for f in frames])
    if fixes.any():
        ax.plot(t[fixes], e[fixes], "o", color="tab:blue", ms=2.5, label="fix")
    ax.set_yscale("symlog", linthresh=10)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error (m, geodesic)")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    c = np.array([np.nan if f.confidence is None else f.confidence for f in frames])
    ax2.plot(t, c, "-", color="tab:orange", lw=0.8, alpha=0.6, label="confidence")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("confidence")
    lines = ax.get_legend_handles_labels()
    more = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + more[0], lines[1] + more[1], loc="upper right", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_reliability(frames: list[FrameTrack], path: Path, title: str) -> None:
    """Whether the accuracy means what it says, as PNG: each position's error against its 95 %
    radius (points below the diagonal are held), and, by the frame's answer confidence, the
    share of positions held and the share of answers within 25 m."""
    from geotiles.imaging import pyplot

    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4), dpi=110, layout="constrained")
    held = [f for f in frames if f.error_m is not None and f.radius95_m is not None]
    if held:
        r = np.array([f.radius95_m for f in held])
        e = np.array([f.error_m for f in held])
        a.loglog(r, np.maximum(e, 0.1), ".", ms=4, color="tab:blue")
        lim = [max(0.1, min(r.min(), e.min()) / 2), max(r.max(), e.max()) * 2]
        a.plot(lim, lim, "-", color="0.5", lw=1)
        a.set_xlim(lim)  # else one position's log axes autoscale to nothing and the layout collapses
        a.set_ylim(lim)
        a.set_title(f"{np.mean(e <= r):.0%} of {len(held)} positions within their 95 % radius", fontsize=9)
    a.set_xlabel("95 % radius (m)")
    a.set_ylabel("error (m, geodesic)")
    a.grid(alpha=0.3)
    answered = [f for f in frames if f.confidence is not None and f.answer_error_m is not None]
    if answered:
        c = np.array([f.confidence for f in answered])
        ok = np.array([f.answer_error_m <= 25 for f in answered])
        edges = np.linspace(0, 1, 6)
        k = np.clip(np.digitize(c, edges) - 1, 0, len(edges) - 2)
        mids = (edges[:-1] + edges[1:]) / 2
        share = [ok[k == i].mean() if (k == i).any() else np.nan for i in range(len(mids))]
        b.bar(mids, share, width=0.18, color="tab:orange")
        for x, i in zip(mids, range(len(mids))):
            b.text(x, 0.02, str(int((k == i).sum())), ha="center", fontsize=8)
    b.set_xlim(0, 1)
    b.set_ylim(0, 1.05)
    b.set_xlabel("answer confidence")
    b.set_ylabel("answers within 25 m (count at the foot)")
    b.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    _save(fig, path)
    plt.close(fig)


def plot_map(frames: list[FrameTrack], maps: dict[str, str | Path], path: Path, title: str,
             max_px: int = 400) -> None:
    """The true and estimated tracks over the reference maps (Web Mercator metres), with
    each district's outline and name."""
    from geotiles.imaging import pyplot

    plt = pyplot()

    boxes = []
    for p in maps.values():
        with DistrictMap(p) as m:
            ring = np.array(m.outline()["coordinates"][0])
        boxes.append(np.array(from_lonlat("EPSG:3857", ring[:, 0], ring[:, 1])))
    lo = np.min([b.min(1) for b in boxes], 0)
    hi = np.max([b.max(1) for b in boxes], 0)
    aspect = float(np.clip((hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-9), 0.25, 4))
    fig, ax = plt.subplots(figsize=(9, 9 * aspect + 1.2) if aspect < 1 else (9 / aspect + 1.2, 9), dpi=110)
    for name, p in sorted(maps.items()):
        with DistrictMap(p) as m:
            thumb = m.thumbnail(max_px)
            ring = np.array(m.outline()["coordinates"][0])
        x, y = from_lonlat("EPSG:3857", ring[:, 0], ring[:, 1])
        ax.imshow(thumb, extent=(x.min(), x.max(), y.min(), y.max()), zorder=0)
        ax.plot(x, y, "-", color="white", lw=1.0, zorder=1)
        ax.text(x.mean(), y.max(), name, color="white", fontsize=8, ha="center", va="top", zorder=4,
                bbox={"facecolor": "black", "alpha": 0.4, "pad": 1, "lw": 0})
    truth = [(f.true_lon, f.true_lat) for f in frames if f.true_lon is not None]
    if truth:
        x, y = from_lonlat("EPSG:3857", *np.array(truth).T)
        ax.plot(x, y, "-", color="lime", lw=2, label="true", zorder=2)
    est = [(f.lon, f.lat) for f in frames if f.lon is not None]
    if est:
        x, y = from_lonlat("EPSG:3857", *np.array(est).T)
        ax.plot(x, y, ".", color="red", ms=3, label="estimated", zorder=3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, EPSG:3857)")
    ax.set_ylabel("y (m, EPSG:3857)")
    if truth or est:  # a flight with neither (no truth, nothing tracked) has nothing to name
        ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _save(fig, path: Path) -> None:
    with atomic_output(path, ".png") as tmp:
        fig.savefig(tmp, format="png")


def track_outputs(output: str | Path) -> list[Path]:
    """The files :func:`write_track` writes for ``output`` (a ``.geojson`` path): it, and beside it
    ``.csv``, ``-errors.png``, ``-map.png``, ``-summary.json`` and ``-reliability.png``."""
    out = Path(output)
    stem = out.with_suffix("")
    return [out, stem.with_suffix(".csv"), Path(f"{stem}-errors.png"), Path(f"{stem}-map.png"),
            Path(f"{stem}-summary.json"), Path(f"{stem}-reliability.png")]


def write_track(frames: list[FrameTrack], summary: TrackSummary, output: str | Path,
                maps: dict[str, str | Path]) -> list[Path]:
    """Write the track's files (:func:`track_outputs`); returns their paths."""
    paths = track_outputs(output)
    atomic_write_text(paths[0], dumps_json(track_geojson(frames)) + "\n")
    atomic_write_text(paths[1], track_csv(frames))
    e = summary.error_m
    title = (f"{summary.frames} frames, district accuracy {summary.district_accuracy:.1%}, median "
             f"{e['median']:.1f} m" if e and summary.district_accuracy is not None else f"{summary.frames} frames")
    plot_errors(frames, paths[2], title)
    plot_map(frames, maps, paths[3], title)
    atomic_write_text(paths[4], dumps_json(summary.to_dict(), indent=2) + "\n")
    plot_reliability(frames, paths[5], title)
    return paths

