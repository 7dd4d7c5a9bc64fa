"""The track: frame-to-frame motion, positions only where the track vouches for them, its
errors checked independently, the stores a flight's frames fit, and a real flight that never
reports a wrong fix."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from pyproj import Geod

from localize.motion import MotionEstimator, SteadyCompass


def _texture(seed: int, size: int = 900) -> np.ndarray:
    rng = np.random.default_rng(seed)
    low = cv2.resize(rng.uniform(0, 255, (60, 60)).astype(np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    return np.repeat(np.clip(low, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _frame(ground: np.ndarray, east_px: float, north_px: float, heading_deg: float, size: int = 320) -> np.ndarray:
    """A frame of ``ground`` (north-up, 1 m a pixel) centred ``east_px``/``north_px`` from its
    middle, its top pointing to ``heading_deg``."""
    c = (ground.shape[1] - 1) / 2
    m = cv2.getRotationMatrix2D((c + east_px, c - north_px), heading_deg, 1.0)
    m[:, 2] += (size - 1) / 2 - np.array([c + east_px, c - north_px])
    return cv2.warpAffine(ground, m, (size, size), flags=cv2.INTER_LINEAR)


@pytest.mark.parametrize("heading_deg", [0.0, 37.0, 200.0])
def test_motion_measures_the_ground_shift_in_metres(heading_deg):
    """Two frames 12 m east and 7 m north apart, at a heading: the motion says so within 0.5 m,
    whatever the heading; featureless ground gives none."""
    ground = _texture(0)
    est = MotionEstimator()
    assert est.step(_frame(ground, 0, 0, heading_deg), heading_deg, 1.0, 2.0, 0.02) is None  # first frame
    m = est.step(_frame(ground, 12, 7, heading_deg), heading_deg, 1.0, 2.0, 0.02)
    assert m is not None and abs(m.east_m - 12) < 0.5 and abs(m.north_m - 7) < 0.5, m
    assert m.cov_m2.shape == (2, 2) and np.all(np.linalg.eigvalsh(m.cov_m2) > 0)
    flat = np.full((320, 320, 3), 128, np.uint8)
    est.reset()
    est.step(flat, heading_deg, 1.0, 2.0, 0.02)
    assert est.step(flat, heading_deg, 1.0, 2.0, 0.02) is None


def test_motion_holds_when_the_heading_correction_changes():
    """The compass reads 6 degrees off; between two frames the tracker's correction for it moves
    from 0 to the truth (a calibration fitted afresh). The views are turned alike (the last one by
    the correction's change), so the motion is still the true 12 m east and 7 m north; turned by
    the two corrections each, the views would differ by 6 degrees and the motion be lost or wrong."""
    ground, bias = _texture(0), 6.0
    frames = [_frame(ground, 0, 0, 40.0), _frame(ground, 12, 7, 40.0)]
    est = MotionEstimator()
    est.step(frames[0], 40.0 + bias, 1.0, 2.0, 0.02, turn_deg=0.0)
    m = est.step(frames[1], 40.0, 1.0, 2.0, 0.02, turn_deg=bias)
    assert m is not None and abs(m.east_m - 12) < 0.5 and abs(m.north_m - 7) < 0.5, m
    est.reset()
    est.step(frames[0], 40.0 + bias, 1.0, 2.0, 0.02)  # no correction given: the two views turned 6 degrees apart
    m = est.step(frames[1], 40.0, 1.0, 2.0, 0.02)
    assert m is None or math.hypot(m.east_m - 12, m.north_m - 7) > 0.5


@pytest.mark.parametrize("errors_deg", [(1.3, -0.8), (-2.0, 1.5)])
def test_motion_measures_the_change_of_the_compass_error(errors_deg):
    """The drone turns from 40 to 43 degrees between two frames 12 m east and 7 m north apart, and
    its compass reads each heading off by ``errors_deg``: the views' rotation is the second error
    less the first within 0.1 degrees, and the motion, measured with it taken off, is still the
    truth within 0.5 m; without the alignment there is no rotation."""
    ground = _texture(1)
    frames = [_frame(ground, 0, 0, 40.0), _frame(ground, 12, 7, 43.0)]
    est = MotionEstimator()
    est.step(frames[0], 40.0 + errors_deg[0], 1.0, 2.0, 0.02)
    m = est.step(frames[1], 43.0 + errors_deg[1], 1.0, 2.0, 0.02)
    assert m is not None and m.rotation_deg is not None, m
    assert abs(m.rotation_deg - (errors_deg[1] - errors_deg[0])) < 0.1, m.rotation_deg
    assert abs(m.east_m - 12) < 0.5 and abs(m.north_m - 7) < 0.5, m
    plain = MotionEstimator(align=False)
    plain.step(frames[0], 40.0 + errors_deg[0], 1.0, 2.0, 0.02)
    m = plain.step(frames[1], 43.0 + errors_deg[1], 1.0, 2.0, 0.02)
    assert m is None or m.rotation_deg is None


def test_the_compass_steadied_by_the_imagery_keeps_the_readings_mean_error():
    """A drone flies 25 frames straight and then turns at 4 degrees a second, its compass's bias
    wandering from 0 to 8 degrees with 1 degree of noise: steadied by the views' rotations, the
    reading's error is the mean error of the readings so far within 0.3 degrees, and moves by
    less than 0.5 degrees a frame where the raw one jumps by more than 2; the motion holds."""
    ground, rng = _texture(2, 1400), np.random.default_rng(0)
    est, compass = MotionEstimator(), SteadyCompass()
    raw, steady = [], []
    for k in range(40):
        true = 40.0 + max(0, k - 25) * 4.0
        reading = true + 8.0 * k / 39 + rng.normal(0.0, 1.0)
        heading = compass.read(reading, 1.0)
        m = est.step(_frame(ground, 6.0 * k, 3.0 * k, true), heading, 1.0, 2.0, 0.02, turn_deg=-compass.offset_deg)
        if k:
            assert m is not None and m.rotation_deg is not None, k
            assert abs(m.east_m - 6) < 0.5 and abs(m.north_m - 3) < 0.5, (k, m)
            compass.rotated(m.rotation_deg)
            heading -= m.rotation_deg
        raw.append(reading - true)
        steady.append((heading - true + 180) % 360 - 180)
    # the steadied reading at frame k carries the mean of the errors up to frame k - 1 (the
    # rotation measured at k takes off this reading's own)
    means = [raw[0]] + [float(np.mean(raw[:k])) for k in range(1, 40)]
    assert max(abs(e - m) for e, m in zip(steady, means)) < 0.3, (steady, means)
    assert max(abs(np.diff(steady))) < 0.5 and max(abs(np.diff(raw))) > 2.0
    from localize.errors import QueryError
    from localize.track import TrackOptions

    for memory in (0.0, -5.0, float("nan")):  # a memory that is no length of time is refused up front
        with pytest.raises(QueryError, match="compass_memory_s must be positive"):
            TrackOptions(compass_memory_s=memory)


def test_lost_frames_have_no_position_and_errors_are_geodesic(demo_flight):
    """Only a tracking frame has a Point; every other frame's feature has no geometry, its answer
    in the properties. Each error_m is the geodesic distance, computed here with pyproj from
    poses.geojson, between the truth and the track's position."""
    out, _ = demo_flight
    doc = json.loads((out / "track.geojson").read_text())
    frames = [f for f in doc["features"] if f["properties"].get("role") != "track"]
    assert frames and any(f["properties"]["state"] != "tracking" for f in frames)
    for f in frames:
        p = f["properties"]
        if p["state"] == "tracking":
            assert f["geometry"]["type"] == "Point" and f["geometry"]["coordinates"] == [p["lon"], p["lat"]]
        else:
            assert f["geometry"] is None and p["lon"] is None and not p["fix"], p
    truth = {f["properties"]["frame"]: f["geometry"]["coordinates"]
             for f in json.loads((out / "flight" / "poses.geojson").read_text())["features"]
             if f["geometry"]["type"] == "Point"}
    geod = Geod(ellps="WGS84")
    checked = 0
    for f in frames:
        p = f["properties"]
        if p["lon"] is not None:
            lon, lat = truth[p["frame"]]
            assert p["error_m"] == pytest.approx(geod.inv(lon, lat, p["lon"], p["lat"])[2], abs=1e-6)
            checked += 1
    assert checked >= 10


def test_each_frame_picks_the_store_it_fits(demo_flight, tmp_path, run_dus):
    """A frame's footprint picks each district's store; frames too small for any window are
    refused, up front on the CLI (one line, exit 2, the --window-m to add)."""
    from catalog.flights import (
        FlightLocators,
        FootprintTooSmall,
        choose_stores,
        store_windows,
    )
    from catalog.store import DistrictCatalog
    from localize.errors import QueryError

    out, _ = demo_flight
    windows = store_windows(DistrictCatalog.open(out / "flight-catalog"))
    assert len(choose_stores(windows, 714.0)) == 2
    with pytest.raises(FootprintTooSmall, match="--window-m 67"):
        choose_stores(windows, 100.0)
    locators = FlightLocators(windows, None)
    with pytest.raises(QueryError, match="cover 100 m across"):
        locators(100.0)
    low = tmp_path / "low"
    code, _, err = run_dus(["fly", "-c", out / "flight-catalog", "--random", "--frames", "3", "--altitude", "50",
                            "--out-dir", low, "-q"])
    assert code == 0, err
    code, _, err = run_dus(["track", low, "-c", out / "flight-catalog", "-o", tmp_path / "t.geojson", "-q"])
    assert code == 2 and "--window-m" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "t.geojson").exists()


def test_a_random_flight_keeps_to_where_both_maps_are(shared_data, tmp_path):
    """Joplin's two maps half overlap: a district of their common part records it, and a random
    path's points lie in it."""
    from shapely.geometry import Point, shape

    from catalog.flights import query_maps
    from catalog.store import DistrictCatalog
    from localize.flight import random_path

    d = shared_data / "joplin"
    cat = DistrictCatalog.init(tmp_path / "cat")
    dist = cat.add_maps("joplin", "Joplin", {"reference": d / "joplin_pre_tile_337-9136.tif",
                                              "query": d / "joplin_post_tile_31500-5137.tif"},
                        common=True, windows_m=[145])
    area = cat.flight_area()
    assert dist.windows_m == (145.0,) and shape(dist.geometry).equals_exact(area, 1e-9)
    maps = query_maps(cat)
    try:
        for seed in range(5):
            pts = random_path(maps, np.random.default_rng([seed, 0]), area=area)
            assert all(area.contains(Point(p)) for p in pts)
    finally:
        for m in maps.values():
            m.close()


def test_a_real_flight_reports_no_wrong_fix(shared_data, tmp_path, run_dus):
    """A short random flight over the NAIP pair (2010 map, 2020 frames), tracked with the CLI:
    it converges, and no frame reports a position or takes a fix more than 50 m off."""
    d = shared_data / "naip"
    cat, fl, tr = tmp_path / "cat", tmp_path / "fl", tmp_path / "tr.geojson"
    steps = [["catalog", "init", "-c", cat],
             ["catalog", "add", "naip", "-c", cat, "--reference", d / "m_4709963_se_14_1_20100629.tif",
              "--query", d / "m_4709963_se_14_1_20200831.tif"],
             ["build", "-c", cat, "--stage", "index", "-q"],
             ["fly", "-c", cat, "--random", "--frames", "20", "--speed", "20", "--seed", "1", "--out-dir", fl, "-q"],
             ["track", fl, "-c", cat, "--refine", "-o", tr, "-q"]]
    for args in steps:
        code, res, err = run_dus(args)
        assert code == 0, (args, err)
    summary = json.loads(res)
    assert summary["converged_at"] is not None and summary["wrong"] == 0, summary
    frames = [f["properties"] for f in json.loads(tr.read_text())["features"] if "frame" in f["properties"]]
    for p in frames:
        assert p["error_m"] is None or p["error_m"] <= 50, p
        assert not p["fix"] or p["answer_error_m"] <= 50, p
    assert sum(p["error_m"] is not None for p in frames) >= 8
    assert math.isfinite(summary["error_m"]["median"])


def test_store_windows_are_recorded_and_checked(tmp_path, run_dus):
    """`dus catalog init --window-m` sizes a preset's stores; bad sizes, sizes with no preset, and
    --common or --window-m for a district from providers are one line and exit 2."""
    from catalog.build import store_keys
    from catalog.store import DistrictCatalog

    code, _, err = run_dus(["catalog", "init", "-c", tmp_path / "a", "--preset", "synthetic7", "--window-m", "480",
                            "--window-m", "200"])
    assert code == 0, err
    d = DistrictCatalog.open(tmp_path / "a").districts()[0]
    assert d.windows_m == (480.0, 200.0) and store_keys(d) == ["store-block4_pool-480m", "store-block4_pool-200m"]
    for args, needle in ((["--window-m", "480"], "preset"), (["--preset", "synthetic7", "--window-m", "5"], "5")):
        code, _, err = run_dus(["catalog", "init", "-c", tmp_path / "b", *args])
        assert code == 2 and needle in err and len(err.splitlines()) == 1, err
        assert not (tmp_path / "b").exists()
    for flag in (["--common"], ["--window-m", "145"]):  # both are for local maps only
        code, _, err = run_dus(["catalog", "add", "giza", "-c", tmp_path / "a", "--bbox", "31.10", "29.97", "31.14",
                                "30.00", "--reference", "esri", "--query", "bing", *flag])
        assert code == 2 and "local GeoTIFFs" in err and len(err.splitlines()) == 1, err
    assert "giza" not in DistrictCatalog.open(tmp_path / "a").slugs()


def test_lost_frames_search_every_district_in_turn():
    """A lost frame searches the best ``search_districts`` by the votes that this turn has not
    searched yet, so a classifier that is sure and wrong cannot keep a district unsearched."""
    from localize.track import Tracker, TrackOptions

    tracker = Tracker(lambda footprint_m: None, TrackOptions(search_districts=2))
    ranked = ["a", "b", "c", "d", "e"]
    turns = [tracker._turn(ranked) for _ in range(4)]
    assert turns == [["a", "b"], ["c", "d"], ["e"], ["a", "b"]]
    assert tracker._turn(["e", "d", "c", "b", "a"]) == ["e", "d"]  # the votes order what is left


def test_hypotheses_at_one_place_are_merged_and_rivals_kept():
    """Two hypotheses a few metres apart are one place (a frame's best answer fed one, its second
    the other): merged, so they do not block each other's confirmation as rivals; a look-alike
    400 m away stays a rival."""
    from types import SimpleNamespace

    from localize.track import _Filter, _Hypothesis, _merged

    def hyp(x, y, sigma, score, last_s):
        return _Hypothesis(_Filter(np.array([x, y]), np.zeros(2), sigma, 30.0), score, last_s,
                           SimpleNamespace(name=f"{x},{y}"))

    a, b, far = hyp(0, 0, 6.0, 2.1, 6.0), hyp(9, -4, 5.0, 1.2, 7.0), hyp(400, 0, 5.0, 0.3, 7.0)
    kept = _merged([a, b, far])
    assert kept == [a, far] and a.score == 2.1  # the better one's score: no frame counted twice
    assert a.last_s == 7.0 and a.last.name == "9,-4"  # its latest answer is the merged one's
    assert 0 < a.filter.x[0] < 9 and -4 < a.filter.x[1] < 0 and a.filter.sigma_m < 5.0
    # hypotheses apart by more than their uncertainty stay apart
    assert len(_merged([hyp(0, 0, 3.0, 2.0, 1.0), hyp(30, 0, 3.0, 1.0, 1.0)])) == 2


def test_a_frame_sure_of_one_place_says_little_for_another():
    """A lost frame's best answer scores its confidence for its hypothesis, the others half theirs
    times the doubt in the best (Joplin seed 4: a rival fed by second answers beside sure right
    ones held off the confirmation for five frames); a tie scores nothing."""
    from types import SimpleNamespace

    from localize.track import answer_weights

    best, second, third = (SimpleNamespace(confidence=c) for c in (0.9, 0.6, 0.5))
    w = answer_weights([best, second, third], best, 0.05)
    assert w[0] == pytest.approx(0.9) and w[1] == pytest.approx(0.5 * 0.6 * 0.1) and w[2] == pytest.approx(0.025)
    unsure = SimpleNamespace(confidence=0.2)  # the best by support, too unsure to count itself
    assert answer_weights([second], unsure, 0.05) == [pytest.approx(0.5 * 0.6 * 0.8)]
    assert answer_weights([second, SimpleNamespace(confidence=0.58)], second, 0.05) == [0.0, 0.0]


def test_a_place_searched_and_not_found_fades():
    """A hypothesis whose district a lost frame searched, and whose place none of the frame's
    counted answers agreed with, loses a share of its score (a missed detection); the one
    answered, and one in a district the frame did not search, keep theirs."""
    from types import SimpleNamespace

    from localize.track import _Filter, _Hypothesis, fade_missed

    def hyp(x, district, score):
        return _Hypothesis(_Filter(np.array([x, 0.0]), np.zeros(2), 5.0, 30.0), score, 0.0,
                           SimpleNamespace(district=district))

    answered, missed, elsewhere = hyp(0, "a", 2.0), hyp(290, "a", 1.7), hyp(900, "b", 1.0)
    hyps = [answered, missed, elsewhere]
    for _ in range(3):
        fade_missed(hyps, {0}, ["a"], 0.8)
    assert answered.score == 2.0 and elsewhere.score == 1.0
    assert missed.score == pytest.approx(1.7 * 0.8 ** 3)
    from localize.errors import QueryError
    from localize.track import TrackOptions

    for bad in (0.0, 1.2, -0.5):
        with pytest.raises(QueryError, match=r"miss_decay must lie in \(0, 1\]"):
            TrackOptions(miss_decay=bad)
    assert TrackOptions(miss_decay=1.0).miss_decay == 1.0  # no fading is allowed


def test_the_velocity_averages_out_the_frames_jitter_and_follows_a_turn():
    """Each motion is the difference of two frames' jitter (a gimbal's tilt moves each frame's
    ground by metres): the filter's velocity, what the loop sends and extrapolates between
    frames, is far closer to the next second's than the last motion alone on a straight leg, and
    in a coordinated turn (30 degrees of bank at 13 m/s) it keeps up about as well."""
    from localize.motion import Motion
    from localize.track import _Filter

    rng = np.random.default_rng(0)
    t = np.arange(0, 40.001, 0.01)
    omega = np.where((t > 25) & (t < 32), 9.81 * math.tan(math.radians(30)) / 13.0, 0.0)  # rad/s
    course = np.cumsum(omega) * 0.01
    path = np.cumsum(13.0 * np.stack([np.cos(course), np.sin(course)], 1), 0) * 0.01
    p = path[::100]  # one frame a second
    seen = p + rng.normal(0, 1.2, p.shape)  # metres per axis, each frame its own
    f, cov = _Filter(np.zeros(2), np.zeros(2), 5.0, 30.0), np.eye(2) * 1.7 ** 2
    ours, single = {"straight": [], "turn": []}, {"straight": [], "turn": []}
    for k in range(1, len(p) - 1):
        step = seen[k] - seen[k - 1]
        f.move(Motion(float(step[0]), float(step[1]), cov, 0.5), 1.0, 0.5)
        part = "turn" if 25 <= k <= 33 else "straight"
        if k > 10:
            ours[part].append(np.hypot(*(f.x[2:] - (p[k + 1] - p[k]))))
            single[part].append(np.hypot(*(step - (p[k + 1] - p[k]))))
    assert np.median(ours["straight"]) < 0.6 * np.median(single["straight"])
    assert np.median(ours["turn"]) < 1.3 * np.median(single["turn"])
    assert np.allclose(f.x[:2], seen[len(p) - 2] - seen[0])  # the position: every motion in full
    straight = _Filter(np.zeros(2), np.zeros(2), 5.0, 30.0)
    for k in range(1, 20):
        step = seen[k] - seen[k - 1]
        straight.move(Motion(float(step[0]), float(step[1]), cov, 0.5), 1.0, 0.5)
    assert np.sqrt(np.trace(straight.p[2:, 2:]) / 2) < 1.7  # surer than one motion, as it is


def test_a_turn_of_the_compass_lets_the_velocity_turn_and_the_gate_hold_the_truth():
    """A drone (34 m/s) that turns at 30 degrees of bank right after a gap in the motions: with
    the compass's turn as the velocity's process noise (as the tracker moves its filters) the
    velocity keeps up, and a frame without a motion two seconds on (a dropped frame) is
    predicted half as far off, the true place inside the gate; with the unmodelled acceleration
    alone the velocity lags and the true place falls outside the gate, where a right answer
    would be taken for a contradiction."""
    from localize.motion import Motion
    from localize.track import GATE, Tracker, _Filter

    v, dt = 34.0, 1.0
    omega = 9.81 * math.tan(math.radians(30)) / v  # rad/s
    course = np.concatenate([np.zeros(13), np.arange(1, 6) * omega * dt])  # east of north, rad
    step = v * dt * np.stack([np.sin(course), np.cos(course)], 1)
    truth = np.cumsum(step, 0)
    tracker = Tracker(lambda footprint_m: None)
    headings = [tracker._turn_rad(float(np.degrees(c))) for c in course]
    assert headings[0] == 0.0 and np.allclose(headings[13:], omega * dt)
    assert math.isclose(tracker._turn_rad(float(np.degrees(course[-1])) + 360.0), 0.0, abs_tol=1e-9)
    cov = np.eye(2) * 1.5 ** 2
    errors, gates = {}, {}
    for name, turning in (("compass", True), ("accel only", False)):
        f = _Filter(truth[0], step[0] / dt, 2.0, 1.0)
        for k in range(1, len(course) - 2):
            accel = max(0.5, f.turn_mps2(headings[k], dt)) if turning else 0.5
            if k == 12:  # a gap in the motions just before the turn: its manoeuvre starts afresh
                f.predict(dt, accel)
            else:
                f.move(Motion(float(step[k][0]), float(step[k][1]), cov, 0.5), dt, accel)
        # the next frame dropped, the one after without a motion: two seconds on the velocity
        k = len(course) - 1
        turn = headings[k - 1] + headings[k]
        f.predict(2 * dt, max(0.5, f.turn_mps2(turn, 2 * dt)) if turning else 0.5)
        errors[name] = float(np.hypot(*(f.x[:2] - truth[k])))
        gates[name] = f.gate(truth[k], 3.0)
    assert errors["compass"] < 0.6 * errors["accel only"]
    assert gates["compass"] <= GATE < gates["accel only"]

@pytest.mark.parametrize("step_m, learnt", [(10.0, True), (1.0, False)])
def test_the_motion_is_calibrated_by_fixes_spread_enough(step_m, learnt):
    """The turn and scale that map the odometry onto the fixes are learnt from fixes spread along
    the flight (300 m: the true 4 degrees and 4 %, to within 2 degrees), while fixes along 30 m,
    whose shared errors would swing them, leave them near the prior (no turn, no scale) and
    unsure. The scale learnt is the searches' too (the altimeter's bias) once it is that sure,
    whatever a fix's own scale says."""
    from types import SimpleNamespace

    from localize.track import Tracker

    tracker = Tracker(lambda footprint_m: None)
    tracker._xy(-99.14, 47.02)  # the local plane's origin
    true = 1.04 * np.exp(1j * math.radians(4.0))
    for k in range(30):
        ground = complex(step_m * k, 0.3 * step_m * k)
        tracker.odometry = ground / true  # as the uncorrected compass and altimeter measure it
        lon, lat = tracker._lonlat(np.array([ground.real, ground.imag]))
        tracker._calibrate(SimpleNamespace(lon=lon, lat=lat))
    c = tracker.correction
    if learnt:
        assert abs(c - true) < 0.01 and tracker.correction_sigma[0] < math.radians(2.0)
    else:
        # barely moved, and still unsure: the motion keeps most of its uncalibrated errors
        assert abs(c - 1) < 0.04 and tracker.correction_sigma[0] > math.radians(5.0)
        assert tracker.correction_sigma[1] > 0.04
    # the searches' GSD is scaled by that same calibration once it is sure (else the altimeter's
    # reading stands), never by a fix's own (quadrant-fit) scale
    searched = abs(c) if learnt else 1.0
    assert tracker.altitude_scale == pytest.approx(searched)
    tracker._learn(SimpleNamespace(heading_deg=None, scale=1.06), None, 0.0)
    assert tracker.altitude_scale == pytest.approx(searched)


def _fix(heading_deg, sigma_deg):
    from types import SimpleNamespace

    return SimpleNamespace(heading_deg=heading_deg, heading_sigma_deg=sigma_deg)


@pytest.mark.parametrize("sharp", [True, False])
def test_the_compass_bias_is_learnt_by_the_fits_standard_errors(sharp):
    """A sharp map's quadrant fit (0.15 degrees, as on the synthetic city) sets the compass bias at
    its first fix; a coarse one's (1.2 degrees, as on NAIP) less, and once learnt a fix a second
    moves it by about 0.3 of its difference, as the fixed share did. A fix at a heading tried off
    the reading, without a fit, counts with that turn as its error; one at the search's own
    heading, without a fit, changes nothing; without weigh_fits each fix moves it by 0.3."""
    from localize.track import Tracker, TrackOptions

    tracker = Tracker(lambda footprint_m: None)
    bias, sigma = 3.0, 0.15 if sharp else 1.2  # the compass reads 3 degrees over
    tracker._learn(_fix(100.0 - bias, sigma), 100.0, 0.0)
    if sharp:
        assert tracker.compass_bias == pytest.approx(bias, abs=0.01)
    else:
        assert 0.8 * bias < tracker.compass_bias < bias  # the compass's 10 degrees outweigh it a little
        for k in range(1, 20):
            tracker._learn(_fix(100.0 - bias, sigma), 100.0, float(k))
        assert tracker.compass_bias == pytest.approx(bias, abs=0.01)
        tracker._learn(_fix(100.0 - bias - 1.0, sigma), 100.0, 20.0)
        assert 0.2 < tracker.compass_bias - bias < 0.4  # one degree more: about a third of it learnt
    before = tracker.compass_bias
    tracker._learn(_fix(100.0 - before, None), 100.0, 21.0)  # the search's own heading: no news
    assert tracker.compass_bias == pytest.approx(before, abs=1e-9)
    tracker._learn(_fix(100.0 - before - 4.0, None), 100.0, 22.0)  # a turn tried 4 degrees off, weighed so
    assert before + 0.5 < tracker.compass_bias < before + 3.0  # part of the way, not all 4 degrees
    fixed = Tracker(lambda footprint_m: None, TrackOptions(weigh_fits=False))
    fixed._learn(_fix(100.0 - bias, 0.15), 100.0, 0.0)
    assert fixed.compass_bias == pytest.approx(0.3 * bias)


def _first_frame_locator(out):
    """The demo flight's first frame (image, gsd m, reading, truth), a locator over its catalog's
    stores with the real VGG16 (a context manager) and the list every forward pass's pixels are
    appended to."""
    from catalog.build import INDEX_PARAMS
    from catalog.flights import FlightLocators, store_windows
    from catalog.store import DistrictCatalog
    from localize.backbones import load_backbone
    from localize.flight import read_flight
    from localize.queries import gsd_from_camera, read_image

    flight = read_flight(out / "flight")
    r = flight.readings[0]
    image = read_image(flight.image_path(0))
    gsd = gsd_from_camera(r.altitude_m, r.fov_deg, image.shape[1])
    backbone = load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"])
    pixels: list[int] = []
    forward = backbone.multi_features

    def counted(x, taps):
        pixels.append(x.shape[0] * x.shape[2] * x.shape[3])
        return forward(x, taps)

    backbone.multi_features = counted
    locators = FlightLocators(store_windows(DistrictCatalog.open(out / "flight-catalog")), backbone, None,
                              refine=True, fine=True)
    return (image, gsd, r, flight.truth[0]), locators, pixels


def test_a_lost_frame_ends_with_the_fine_stage_at_the_stores_scale(demo_flight):
    """A lost frame's search takes the fine stage's query maps from its own pass (the store's
    scale): about a third fewer network pixels than a single query's twice finer stage, and the
    same place. A scale the fine stage has no tap for is refused when the options are made."""
    from localize.errors import QueryError
    from localize.track import Tracker, TrackOptions

    (image, gsd, r, truth), locators, pixels = _first_frame_locator(demo_flight[0])
    geod = Geod(ellps="WGS84")
    found = {}
    with locators:
        loc = locators(gsd * image.shape[1])
        for scale in (1.0, None):
            pixels.clear()
            best = Tracker(loc, TrackOptions(search_fine_scale=scale)).search(image, gsd, r.heading_deg,
                                                                             [truth.district])[0]
            found[scale] = (sum(pixels), geod.inv(truth.lon, truth.lat, best.lon, best.lat)[2])
    assert found[1.0][0] < 0.8 * found[None][0], found
    assert found[1.0][1] < 10 and found[None][1] < 10, found
    with pytest.raises(QueryError, match="fine stage"):
        TrackOptions(search_fine_scale=0.5)


def test_a_warm_up_searches_and_leaves_the_tracker_as_it_was(demo_flight):
    """The loop's warm-up (before a real-time clock starts) runs the network on the first frame,
    and the tracker then tracks that frame as a fresh one does: the same state, answer and
    compass."""
    from localize.track import Tracker

    (image, gsd, r, truth), locators, pixels = _first_frame_locator(demo_flight[0])
    with locators:
        warmed, fresh = Tracker(locators), Tracker(locators)
        warmed.warm_up(image, r.heading_deg, r.altitude_m, r.fov_deg)
        assert pixels, "no network pass in the warm-up"
        assert warmed.track is None and not warmed.hypotheses and warmed.compass.readings == 0
        a = warmed.step(image, r.time_s, r.heading_deg, r.altitude_m, r.fov_deg)
        b = fresh.step(image, r.time_s, r.heading_deg, r.altitude_m, r.fov_deg)
    assert (a.state, a.answer_lon, a.answer_lat, a.heading_deg) == (b.state, b.answer_lon, b.answer_lat, b.heading_deg)
    assert len(warmed.hypotheses) == len(fresh.hypotheses)


def test_districts_searched_for_one_frame_share_its_network_pass(demo_flight):
    """The districts a frame is searched in share the query's pass at its poses (their windows span
    the same ground): one pass fewer for two districts, and the same answers as each alone."""
    (image, gsd, r, _), locators, pixels = _first_frame_locator(demo_flight[0])
    geod = Geod(ellps="WGS84")
    with locators:
        loc = locators(gsd * image.shape[1])
        names = sorted(loc.stores)[:2]
        assert len(names) == 2
        alone, spent = {}, 0
        for d in names:
            pixels.clear()
            alone[d] = loc.locate(image, gsd, r.heading_deg, heading_tolerance_deg=10.0, districts=[d], fine_scale=1.0)
            spent += sum(pixels)
        pixels.clear()
        both = loc.locate(image, gsd, r.heading_deg, heading_tolerance_deg=10.0, districts=names, fine_scale=1.0)
    poses_px = 5 * 224 * 224  # the compass heading +-10 degrees, every 5
    assert sum(pixels) <= spent - 0.9 * poses_px, (sum(pixels), spent)
    found = [c for c in both if c.refined]
    assert found
    for b in found:  # each answer as its district's search alone gave it
        assert min(geod.inv(a.lon, a.lat, b.lon, b.lat)[2] for a in alone[b.district]) < 0.5, b


def test_track_csv_keeps_positions_to_the_centimetre(tmp_path):
    """A position written to track.csv and read back lies within 2 cm of where it was, west of
    100 degrees too (seven significant digits kept four places there: up to 11 m)."""
    from localize.track import FrameTrack
    from localize.trackreport import read_track_csv, track_csv

    geod = Geod(ellps="WGS84")
    here = [(-101.234567891, 47.123456789), (31.291081250, 30.048132370), (-94.51234567, 37.0845678)]
    frames = [FrameTrack(frame=k, image=f"frames/{k:06d}.png", time_s=float(k), state="tracking", mode="near",
                         fix=True, lon=lon, lat=lat, sigma_m=2.123456789, district="d", confidence=0.9,
                         heading_deg=12.3, seconds=0.1, true_lon=lon + 1e-5, true_lat=lat)
              for k, (lon, lat) in enumerate(here)]
    path = tmp_path / "track.csv"
    path.write_text(track_csv(frames))
    back = read_track_csv(path)
    for f, g in zip(frames, back):
        assert geod.inv(f.lon, f.lat, g.lon, g.lat)[2] < 0.02
        assert geod.inv(f.true_lon, f.true_lat, g.true_lon, g.true_lat)[2] < 0.02
        assert g.sigma_m == pytest.approx(f.sigma_m, rel=1e-6)
