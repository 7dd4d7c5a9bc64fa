"""The figures a user reads, pinned by known values or independent computations: a change to
the core maths that the stage tests would not notice fails here."""

from __future__ import annotations

import json
import math

import mercantile
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geotiles.geodesy import geodesic_m
from geotiles.tilemath import LngLatBbox, gsd_m_at, tile_range
from localize.evaluation import summarize

A, F = 6378137.0, 1 / 298.257223563  # WGS84
E2 = F * (2 - F)


@settings(max_examples=200, deadline=None)
@given(st.floats(-170, 170), st.floats(-75, 75), st.floats(1e-4, 0.5), st.floats(1e-4, 0.5), st.integers(3, 19))
def test_tile_range_is_mercantiles_own_cover(west, south, dx, dy, zoom):
    box = LngLatBbox(west, south, west + dx, min(south + dy, 80.0))
    r = tile_range(box, zoom)
    got = {(x, y) for x in range(r.xmin, r.xmax + 1) for y in range(r.ymin, r.ymax + 1)}
    want = {(t.x, t.y) for t in mercantile.tiles(*box, zooms=zoom)}
    assert got == want


@pytest.mark.parametrize("lat", [0.0, 30.05, 47.0, 60.0, -33.9])
@pytest.mark.parametrize("zoom", [12, 17, 19])
def test_ground_metres_per_pixel_from_the_ellipsoids_radii(lat, zoom):
    """Worked out apart: a Web Mercator pixel spans s = 2 pi a / (256 2^z) mercator metres; east-west
    that is s / a radians of longitude on a parallel of radius N cos(lat), north-south
    s cos(lat) / a radians of latitude on a meridian of radius M. The figure is their mean."""
    s = 2 * math.pi * A / (256 * 2 ** zoom)
    p = math.radians(lat)
    w = 1 - E2 * math.sin(p) ** 2
    n_radius, m_radius = A / math.sqrt(w), A * (1 - E2) / w ** 1.5
    ew = n_radius * math.cos(p) * s / A
    ns = m_radius * s * math.cos(p) / A
    assert gsd_m_at(lat, zoom) == pytest.approx(0.5 * (ew + ns), rel=1e-5)
    assert abs(ew - ns) / ns > 1e-3 or abs(lat) < 5  # the two differ: using one for both is caught
    if lat == 30.05 and zoom == 17:
        assert gsd_m_at(lat, zoom) == pytest.approx(1.03, abs=0.005)  # the README's Cairo figure


def test_summary_figures_by_hand():
    e = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 100.0]
    s = summarize(e)
    # p90 by linear interpolation between order statistics: rank 0.9 x 9 = 8.1 -> 9 + 0.1 x (100 - 9)
    assert s["p90_m"] == pytest.approx(18.1) and s["median_m"] == pytest.approx(5.5)
    assert s["mean_m"] == pytest.approx(14.5) and s["count"] == 10
    assert (s["recall_10m"], s["recall_25m"], s["recall_100m"]) == (0.9, 0.9, 1.0)


def test_track_errors_are_the_geodesic_distance_to_the_truth(demo_flight):
    """Every frame's error_m in track.geojson recomputed from the flight's poses.geojson."""
    out, _ = demo_flight
    truth = {f["properties"]["frame"]: f["geometry"]["coordinates"]
             for f in json.loads((out / "flight" / "poses.geojson").read_text())["features"]
             if f["geometry"]["type"] == "Point"}
    checked = 0
    for f in json.loads((out / "track.geojson").read_text())["features"]:
        p = f["properties"]
        if f["geometry"] is None or f["geometry"]["type"] != "Point" or p.get("error_m") is None:
            continue
        if p.get("lon") is None:
            continue
        tlon, tlat = truth[p["frame"]]
        assert p["error_m"] == pytest.approx(float(geodesic_m(tlon, tlat, p["lon"], p["lat"])), abs=1e-6)
        checked += 1
    assert checked >= 10
    summary = json.loads((out / "track-summary.json").read_text())
    errs = sorted(p["properties"]["error_m"] for p in json.loads((out / "track.geojson").read_text())["features"]
                  if p["geometry"] and p["geometry"]["type"] == "Point" and p["properties"].get("error_m") is not None
                  and p["properties"]["state"] == "tracking" and p["properties"]["frame"] >= summary["converged_at"])
    k = 0.5 * (len(errs) - 1)
    median = errs[int(math.floor(k))] + (k - math.floor(k)) * (errs[int(math.ceil(k))] - errs[int(math.floor(k))])
    assert summary["error_m"]["median"] == pytest.approx(median) and summary["error_m"]["max"] == pytest.approx(errs[-1])
    assert np.isfinite(summary["error_m"]["p90"])


def test_precision_and_recall_by_confidence_by_hand():
    from localize.evaluation import by_confidence

    errors = [5.0, 10.0, 200.0, 30.0, 3.0]  # right within 25 m: the 1st, 2nd and 5th
    conf = [0.9, 0.5, 0.7, None, 0.1]
    rows = {r["threshold"]: r for r in by_confidence(errors, conf)}
    # at 0.4: kept 5 (0.9), 10 (0.5), 200 (0.7): 2 of 3 right; 2 of all 5 queries right and kept
    assert rows[0.4]["kept"] == pytest.approx(0.6) and rows[0.4]["precision"] == pytest.approx(2 / 3)
    assert rows[0.4]["recall"] == pytest.approx(0.4)
    assert rows[0.8]["kept"] == pytest.approx(0.2) and rows[0.8]["precision"] == 1.0
    assert rows[0.0]["kept"] == pytest.approx(0.8)  # an answer with no confidence is never kept
