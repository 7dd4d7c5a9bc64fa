"""Flights: rendering frames along a path, and tracking them across a district boundary."""

from __future__ import annotations

import csv
import json
import math

import cv2
import numpy as np
import pytest
import rasterio
from conftest import leftovers, make_map
from hypothesis import given, settings
from hypothesis import strategies as st
from rasterio.windows import Window

from geotiles.maps import DistrictMap
from localize.errors import FlightError
from localize.flight import (
    Camera,
    Faults,
    FlightPlan,
    FramePose,
    FrameRenderer,
    flown_path,
    fly,
    read_flight,
    read_path,
    turn_radius_m,
)


def _line(tmp_path, coords, name="path.geojson"):
    p = tmp_path / name
    p.write_text(json.dumps({"type": "Feature", "properties": {},
                             "geometry": {"type": "LineString", "coordinates": coords}}))
    return p


def test_bad_paths_are_refused(tmp_path):
    (tmp_path / "point.geojson").write_text(json.dumps({"type": "Point", "coordinates": [31.3, 30.0]}))
    with pytest.raises(FlightError, match="LineString"):
        read_path(tmp_path / "point.geojson")
    with pytest.raises(FlightError, match="two points"):
        read_path(_line(tmp_path, [[31.3, 30.0]]))
    with pytest.raises(FlightError, match="no length"):
        read_path(_line(tmp_path, [[31.3, 30.0], [31.3, 30.0]]))
    with pytest.raises(FlightError, match="lon/lat"):
        read_path(_line(tmp_path, [[31.3, 30.0], [500.0, 30.0]]))
    with pytest.raises(FlightError, match="altitude"):
        Camera(altitude_m=0)
    (tmp_path / "bad.geojson").write_text("{not json")
    with pytest.raises(FlightError, match="cannot read"):
        read_path(tmp_path / "bad.geojson")


def _plane(pts=None):
    """An azimuthal equidistant plane (m) centred at 31.3 E, 30.05 N: the points in it, and its transformer."""
    from pyproj import Transformer

    t = Transformer.from_crs("EPSG:4326", "+proj=aeqd +lat_0=30.05 +lon_0=31.3 +datum=WGS84", always_xy=True)
    return (None if pts is None else np.array(t.transform(*np.array(pts, np.float64).T)).T), t


@settings(max_examples=25, deadline=None)
@given(turn=st.floats(5, 170), heading=st.floats(0, 360), speed=st.floats(15, 60), left=st.booleans())
def test_a_waypoint_is_turned_on_the_arc_the_bank_angle_allows(turn, heading, speed, left):
    """Legs long enough for the turn: the flown path passes the corner at r (1 / cos(turn / 2) - 1), the
    heading turns no faster than a coordinated turn at 30 degrees of bank (g tan(bank) / v), the
    speed stays the same, and the path is flown to its last waypoint."""
    r = turn_radius_m(speed, 30.0)
    leg = 2.5 * r * math.tan(math.radians(turn) / 2) + 200
    h0, h1 = math.radians(heading), math.radians(heading + (-turn if left else turn))
    xy = np.array([[0, 0], [leg * math.sin(h0), leg * math.cos(h0)]])
    xy = np.vstack([xy, xy[1] + [leg * math.sin(h1), leg * math.cos(h1)]])
    _, t = _plane()
    pts = list(zip(*t.transform(*xy.T, direction="INVERSE")))
    fl, _ = _plane(flown_path(pts, r))
    seg_a, seg_b = fl[:-1], fl[1:]
    # the distance from the corner to the flown polyline, against the arc's
    d = seg_b - seg_a
    k = np.clip(np.einsum("ij,ij->i", xy[1] - seg_a, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    gap = float(np.min(np.hypot(*(seg_a + k[:, None] * d - xy[1]).T)))
    assert gap == pytest.approx(r * (1 / math.cos(math.radians(turn) / 2) - 1), abs=0.02 * r + 0.5)
    plan = FlightPlan(path=tuple(pts), frames=2 + int(2 * leg / speed), speed_mps=speed)
    poses = plan.poses()
    step = np.abs((np.diff([p.heading_deg for p in poses]) + 180) % 360 - 180)
    assert step.max() <= math.degrees(9.80665 * math.tan(math.radians(30)) / speed) * 1.02 + 2.0
    assert abs(sum(step) - turn) < 2.5
    xyp, _ = _plane([(p.lon, p.lat) for p in poses])
    hops = np.hypot(*np.diff(xyp, axis=0).T)
    assert np.all(hops <= speed * 1.0005) and np.all(hops >= speed * 0.99)


def test_short_legs_turn_tighter_and_straight_paths_are_flown_as_drawn():
    _, t = _plane()
    xy = np.array([[0, 0], [300, 0], [300, 300], [600, 300]], np.float64)  # two right angles, 300 m legs
    pts = list(zip(*t.transform(*xy.T, direction="INVERSE")))
    fl, _ = _plane(flown_path(pts, 1000.0))  # a 1 km turn does not fit: each arc takes half a leg (150 m)
    assert np.allclose(fl[0], xy[0], atol=0.01) and np.allclose(fl[-1], xy[-1], atol=0.01)
    for corner, ends in (([300, 0], ([150, 0], [300, 150])), ([300, 300], ([300, 150], [450, 300]))):
        assert all(np.hypot(*(fl - e).T).min() < 0.05 for e in ends)  # the arc meets the legs half-way along
        assert np.hypot(*(fl - corner).T).min() == pytest.approx(150 * (2 ** 0.5 - 1), abs=0.5)
    assert fl[:, 1].min() >= -1e-6 and fl[:, 1].max() <= 300 + 1e-6
    line = [(31.30, 30.05), (31.31, 30.05), (31.32, 30.05)]
    assert flown_path(line, 500.0) == line
    plan = FlightPlan(path=tuple(line), frames=20)
    assert len(plan.poses()) == 20 and plan.speed * 19 == pytest.approx(_geodesic_length(line), rel=1e-6)
    with pytest.raises(FlightError, match="bank_deg"):
        FlightPlan(path=tuple(line), frames=20, bank_deg=0)


def _geodesic_length(pts):
    from localize.flight import path_length_m

    return path_length_m(pts)


def test_frames_show_the_map_at_the_pose(tmp_path):
    """With no faults, a frame is the map around the pose, turned so its top points to the heading."""
    path = make_map(tmp_path / "m.tif", 1400, 1400, seed=3)
    with DistrictMap(path) as m:
        cam = Camera(altitude_m=100, fov_deg=60, size_px=256)  # 0.45 m/px: finer than the map's 1.03
        r = FrameRenderer({"m": m}, cam)
        col, row = 700.0, 650.0
        lon, lat = (float(v) for v in m.lonlat(col, row))
        north, _ = r.render(FramePose(0, 0, lon, lat, 100.0, 0.0), Faults.none(), np.random.default_rng(0))
        east, cover = r.render(FramePose(0, 0, lon, lat, 100.0, 90.0), Faults.none(), np.random.default_rng(0))
        assert cover == 1.0
        # the map around the pose, read at the frame's scale
        side = 256 * cam.gsd_m() / m.gsd_m
        rgb, _ = m.read(Window(col - side / 2, row - side / 2, side, side), (256, 256))
        want = rgb.transpose(1, 2, 0).astype(np.float32)

    def shift(a, b):
        """Where ``a`` lies against ``b`` (px) and how alike they are, by phase correlation."""
        ga = cv2.cvtColor(np.ascontiguousarray(a).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float64)
        gb = cv2.cvtColor(np.ascontiguousarray(b).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float64)
        (dx, dy), response = cv2.phaseCorrelate(ga, gb)
        return math.hypot(dx, dy), response

    d, response = shift(north, want)
    assert d < 1.0 and response > 0.2
    # heading 90: the frame's top points east, so turned a quarter clockwise it is north-up again
    d, response = shift(np.rot90(east, -1), want)
    assert d < 1.0 and response > 0.2
    assert shift(east, want)[1] < 0.1


def test_a_geographic_map_renders_the_ground_as_a_projected_one(tmp_path):
    """A frame drawn from the same ground held in degrees (EPSG:4326, square in degrees, so 1.15
    times longer east-west than north-south at 30 N) is the frame drawn from the projected map:
    the renderer steps true metres in each map's own CRS (geotiles.geodesy.ground_jacobian)."""
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    src = make_map(tmp_path / "m.tif", 1000, 1000, seed=5,
                   data=cv2.resize(np.random.default_rng(5).integers(0, 255, (3, 125, 125), np.uint8)
                                   .transpose(1, 2, 0), (1000, 1000), interpolation=cv2.INTER_CUBIC).transpose(2, 0, 1))
    geo = tmp_path / "geo.tif"
    with rasterio.open(src) as ds:
        t, w, h = calculate_default_transform(ds.crs, "EPSG:4326", ds.width, ds.height, *ds.bounds)
        assert abs(t.a) == pytest.approx(abs(t.e))  # square degrees: not square on the ground
        with rasterio.open(geo, "w", driver="GTiff", width=w, height=h, count=3, dtype="uint8", crs="EPSG:4326",
                           transform=t) as out:
            for b in (1, 2, 3):
                reproject(rasterio.band(ds, b), rasterio.band(out, b), resampling=Resampling.bilinear)
    cam = Camera(altitude_m=150, fov_deg=60, size_px=256)
    with DistrictMap(src) as m:
        lon, lat = (float(v) for v in m.lonlat(500, 500))
    frames = []
    for path in (src, geo):
        with DistrictMap(path) as m:
            frames.append(FrameRenderer({"m": m}, cam).render(FramePose(0, 0, lon, lat, 150.0, 35.0), Faults.none(),
                                                              np.random.default_rng(0))[0])
    a, b = (cv2.cvtColor(f, cv2.COLOR_RGB2GRAY).astype(np.float64) for f in frames)
    (dx, dy), response = cv2.phaseCorrelate(a, b)
    assert math.hypot(dx, dy) < 1.0 and response > 0.3
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9


def test_fly_writes_a_flight_folder(tmp_path):
    a = make_map(tmp_path / "a.tif", 900, 900, seed=1)
    with DistrictMap(a) as m:
        w, n = (float(v) for v in m.lonlat(150, 450))
        e, s = (float(v) for v in m.lonlat(750, 450))
        maps = {"a": m}
        plan = FlightPlan(path=((w, n), (e, s)), frames=6, camera=Camera(altitude_m=150, fov_deg=60, size_px=128))
        out = tmp_path / "flight"
        summary = fly(plan, maps, out)
        assert summary.frames == 6 and summary.districts == ["a"]
        with pytest.raises(FlightError, match="exists"):
            fly(plan, maps, out)
        (tmp_path / "mine").mkdir()
        (tmp_path / "mine" / "notes.txt").write_text("keep")
        with pytest.raises(FlightError, match="not empty"):
            fly(plan, maps, tmp_path / "mine")
        fly(plan, maps, tmp_path / "mine", overwrite=True)  # --overwrite replaces the flight's own files only
        assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
    assert leftovers(tmp_path) == []
    f = read_flight(out)
    assert len(f.readings) == 6 and f.truth is not None
    assert all(p.district == "a" for p in f.truth)
    # compass and altimeter readings are off, by seeded faults of the documented size
    err = [abs((r.heading_deg - p.heading_deg + 180) % 360 - 180) for r, p in zip(f.readings, f.truth)]
    assert 0 < max(err) <= 10 + 4 * 1.0
    assert all(abs(r.altitude_m / p.altitude_m - 1) <= 0.05 + 0.03 for r, p in zip(f.readings, f.truth))
    # the camera table is the one dus locate reads
    from localize.queries import read_camera_table

    table = read_camera_table(out / "cameras.csv")
    assert len(table) == 6 and all(c.fov_deg == 60 for c in table.values())
    with rasterio.open(out / f.readings[0].image) as ds:
        assert ds.width == 128 and ds.count == 3


def test_cli_flight_errors(tmp_path, run_dus):
    from catalog.store import DistrictCatalog

    DistrictCatalog.init(tmp_path / "c")
    code, _, err = run_dus(["fly", "-c", tmp_path / "c", "--random", "--frames", "5", "--out-dir", tmp_path / "f"])
    assert code == 2 and "no query maps" in err and len(err.splitlines()) == 1
    code, _, err = run_dus(["fly", "-c", tmp_path / "c", "--frames", "5", "--out-dir", tmp_path / "f"])
    assert code == 2 and "--path" in err
    code, _, err = run_dus(["fly", "-c", tmp_path / "c", "--random", "--frames", "5", "--bank-deg", "0",
                            "--out-dir", tmp_path / "f"])
    assert code == 2 and "--bank-deg" in err and not (tmp_path / "f").exists()
    (tmp_path / "empty").mkdir()
    code, _, err = run_dus(["track", tmp_path / "empty", "-c", tmp_path / "c", "-o", tmp_path / "t.geojson"])
    assert code == 2 and "cameras.csv" in err and len(err.splitlines()) == 1
    (tmp_path / "empty" / "cameras.csv").write_text("image,time,heading,altitude,fov\n")
    code, _, err = run_dus(["track", tmp_path / "empty", "-c", tmp_path / "c", "-o", tmp_path / "t.geojson"])
    assert code == 2 and "no frames" in err


@pytest.mark.slow
def test_flight_across_a_boundary_is_tracked(demo_flight):
    """The filter converges, stays within 50 m, and switches district within a few frames of
    the boundary (the stores hold the windows across it: halo maps)."""
    from catalog.demoreport import flight_markdown

    out, r = demo_flight
    rows = list(csv.DictReader((out / "track.csv").read_text().splitlines()))
    assert len(rows) == r["frames"] == 36 and r["districts"] == ["nasr-city", "sheikh-zayed"]
    assert (out / "track-map.png").stat().st_size > 10_000 and (out / "track-errors.png").is_file()
    start = r["converged_at"]  # the first frame of a confirmed filter
    assert start is not None and start <= 12
    tracked = [x for x in rows[start:] if x["state"] == "tracking"]
    assert len(tracked) >= 0.8 * len(rows[start:])
    err_m = [float(x["error_m"]) for x in tracked]
    assert max(err_m) <= 50 and np.median(err_m) <= 8, err_m
    truth = [x["true_district"] for x in rows]
    est = [x["district"] for x in rows]
    switch = truth.index("nasr-city")
    assert est[switch + 3:] == truth[switch + 3:]
    assert set(est[start:switch - 3]) == {"sheikh-zayed"}
    doc = json.loads((out / "track.geojson").read_text())
    line = [f for f in doc["features"] if f["geometry"] and f["geometry"]["type"] == "LineString"]
    assert len(line) == 1 and len(line[0]["geometry"]["coordinates"]) == r["tracked"]
    assert "| tracked |" in flight_markdown(r)


def test_featureless_frames_do_not_derail_the_track(demo_flight, tmp_path, run_dus):
    """Three frames over featureless ground (water, glare) in the first district, once the track
    has shown itself (two frames after it converged): no fix from them, and fixes again right
    after; tracked with the CLI."""
    import shutil

    out, r = demo_flight
    flight = tmp_path / "flight"
    shutil.copytree(out / "flight", flight)
    k0 = r["converged_at"] + 2
    truth = [x["true_district"] for x in csv.DictReader((out / "track.csv").read_text().splitlines())]
    assert len(set(truth[:k0 + 3])) == 1  # all in the first district
    for k in range(k0, k0 + 3):
        cv2.imwrite(str(flight / "frames" / f"{k:06d}.png"), np.full((640, 640, 3), (60, 90, 120), np.uint8))
    track = tmp_path / "track.geojson"
    code, res, err = run_dus(["track", flight, "-c", out / "flight-catalog", "-o", track, "-q"])
    assert code == 0, err
    summary = json.loads(res)
    rows = list(csv.DictReader((tmp_path / "track.csv").read_text().splitlines()))
    assert not any(x["fix"] == "True" for x in rows[k0:k0 + 3])
    assert any(x["fix"] == "True" for x in rows[k0 + 3:k0 + 8])
    err_m = [float(x["error_m"]) for x in rows[summary["converged_at"]:] if x["state"] == "tracking"]
    assert err_m and max(err_m) <= 50, err_m


def test_cli_refuses_bad_flights(demo_flight, tmp_path, run_dus):
    """Bad paths and cameras: one line, exit code 2, nothing written."""
    out, _ = demo_flight
    cat = out / "flight-catalog"
    point = tmp_path / "point.geojson"
    point.write_text(json.dumps({"type": "Point", "coordinates": [31.3, 30.06]}))
    cases = {
        "LineString": ["--path", point],
        "two points": ["--path", _line(tmp_path, [[31.3, 30.06]], "one.geojson")],
        "no district": ["--path", _line(tmp_path, [[10.0, 50.0], [10.01, 50.0]], "far.geojson")],
        "altitude": ["--random", "--altitude", "0"],
        "fov": ["--random", "--fov", "180"],
        "sees the horizon": ["--random", "--pitch-deg", "25", "--pitch-jitter-deg", "10"],
    }
    for needle, args in cases.items():
        code, _, err = run_dus(["fly", "-c", cat, *args, "--frames", "5", "--out-dir", tmp_path / "f"])
        assert code == 2 and needle in err and len(err.splitlines()) == 1, (needle, err)
        assert not (tmp_path / "f").exists()
    assert leftovers(tmp_path) == []
