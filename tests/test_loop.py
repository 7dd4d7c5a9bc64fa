"""The drone's loop, with real parts on loopback: a video and its DJI-style SRT from ``dus fly``,
a MAVLink peer (pymavlink on 127.0.0.1) playing the autopilot, NMEA through a pseudo-terminal
read back and parsed with pynmea2, and the message log. No autopilot binary runs here."""

from __future__ import annotations

import json
import math
import os
import select
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pyproj import Geod

from localize.footage import VideoFootage, write_video
from localize.gnss import TrackState
from localize.perspective import ground_homography, nadir_view
from localize.telemetry import TelemetryRecord, match_times, read_srt, write_srt

GEOD = Geod(ellps="WGS84")


def _clip(flight: Path, out: Path, frames: int) -> Path:
    """The first ``frames`` frames of a flight folder, as a flight folder of their own."""
    (out / "frames").mkdir(parents=True)
    rows = (flight / "cameras.csv").read_text().splitlines()[:frames + 1]
    (out / "cameras.csv").write_text("\n".join(rows) + "\n")
    for row in rows[1:]:
        shutil.copy(flight / row.split(",")[0], out / row.split(",")[0])
    for name in ("poses.geojson", "flight.json"):
        shutil.copy(flight / name, out / name)
    return out


def _truth(flight: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    feats = json.loads((flight / "poses.geojson").read_text())["features"]
    pts = [f for f in feats if f["geometry"]["type"] == "Point"]
    lon, lat = (np.array([f["geometry"]["coordinates"][i] for f in pts]) for i in (0, 1))
    return np.array([f["properties"]["time_s"] for f in pts]), lon, lat


def test_srt_round_trip_and_times_that_do_not_match(tmp_path):
    """What write_srt writes, read_srt reads back (DJI's field names); telemetry of a shorter or
    a longer flight is refused with the reason, not paired with the wrong frames."""
    recs = [TelemetryRecord(index=k + 1, start_s=k * 0.5, end_s=(k + 1) * 0.5, frame=k + 1, rel_alt_m=120.0 + k,
                            abs_alt_m=300.5, yaw_deg=(350.0 + 7 * k) % 360, pitch_deg=-75.0 - k, roll_deg=1.5,
                            focal_35mm=24.0, lat=30.05 + 1e-5 * k, lon=31.25, stamp="2026-01-01 00:00:00.000")
            for k in range(6)]
    path = tmp_path / "DJI_0001.SRT"
    write_srt(path, recs)
    back = read_srt(path)
    assert [r.frame for r in back] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(recs, back):
        assert b.start_s == pytest.approx(a.start_s) and b.rel_alt_m == pytest.approx(a.rel_alt_m)
        assert b.yaw_deg == pytest.approx(a.yaw_deg, abs=1e-3) and b.lat == pytest.approx(a.lat, abs=1e-7)
        assert b.off_nadir_deg == pytest.approx((15.0 - (a.frame - 1), 1.5), abs=1e-3)
        assert b.fov_deg(4, 3) == pytest.approx(math.degrees(2 * math.atan(34.6 / 48)), abs=0.05)
    times = [k * 0.5 for k in range(6)]
    assert match_times(back, times, "v.mp4") == back
    with pytest.raises(ValueError, match="frame 6 at 3.00 s has no subtitle"):
        match_times(back, times + [3.0], "v.mp4")
    with pytest.raises(ValueError, match="run to 3.00 s"):
        match_times(back, times[:2], "v.mp4")


def test_a_pitched_camera_is_warped_to_its_nadir_view(demo_flight):
    """The ground homography puts the optical axis H tan(pitch) ahead along the heading (ray
    geometry, worked here by hand), and a frame rendered 20 degrees off nadir, warped back,
    matches the nadir frame of the same pose (the wrong way round does not)."""
    from dataclasses import replace

    from catalog.flights import query_maps
    from catalog.store import DistrictCatalog
    from localize.flight import Camera, Faults, FramePose, FrameRenderer

    h = ground_homography(401, 80.0, 300.0, 30.0, pitch_deg=20.0, roll_deg=0.0)
    e, n, w = h @ np.array([200.0, 200.0, 1.0])
    ahead = 300.0 * math.tan(math.radians(20.0))
    assert (e / w, n / w) == pytest.approx((ahead * math.sin(math.radians(30)), ahead * math.cos(math.radians(30))))
    e, n, w = h @ np.array([400.0, 200.0, 1.0])  # the right edge: the ray (200, 0, f) in the camera
    f = 200.5 / math.tan(math.radians(40.0))
    across = 300.0 / math.cos(math.radians(20.0)) * 200.0 / f  # it meets the ground H / (f cos 20) rays out
    assert (e / w - ahead * 0.5, n / w - ahead * math.cos(math.radians(30))) == pytest.approx(
        (across * math.cos(math.radians(30)), -across * math.sin(math.radians(30))))

    out, _ = demo_flight
    cat = DistrictCatalog.open(out / "flight-catalog")
    maps = query_maps(cat)
    try:
        r = FrameRenderer(maps, Camera(altitude_m=300, fov_deg=80, size_px=400))
        d = cat.districts()[0].bbox
        pose = FramePose(0, 0.0, 0.5 * (d[0] + d[2]), 0.5 * (d[1] + d[3]), 300.0, 37.0)
        nadir, _ = r.render(pose, Faults.none(), np.random.default_rng(0))
        tilted, _ = r.render(replace(pose, pitch_deg=20.0, roll_deg=-8.0), Faults.none(), np.random.default_rng(0))
    finally:
        for m in maps.values():
            m.close()
    mid = slice(150, 250)

    def off(img):
        return float(np.abs(img[mid, mid].astype(int) - nadir[mid, mid]).mean())

    assert off(nadir_view(tilted, 80.0, 20.0, -8.0)) < 1.5 < 10 < off(tilted)
    assert off(nadir_view(tilted, 80.0, -20.0, 8.0)) > 10
    with pytest.raises(ValueError, match="off nadir"):
        nadir_view(tilted, 80.0, 60.0, 0.0)


def test_fixes_are_predicted_between_frames_and_none_while_lost():
    """A fix moves with the filter's velocity and grows less sure with time; no fix without a
    confirmed track; a 3-D fix only with an altitude above sea level."""
    cov = tuple(tuple(r) for r in np.diag([4.0, 4.0, 0.25, 0.25]))
    st = TrackState(10.0, True, 31.25, 30.05, 3.0, 4.0, cov, 6.0, 0.5, 7, 0.9)
    a, b = st.fix_at(10.0, 1e9), st.fix_at(12.0, 1e9 + 2, 250.0)
    assert a.fix_type == 2 and b.fix_type == 3 and b.alt_amsl_m == 250.0
    assert GEOD.inv(a.lon, a.lat, b.lon, b.lat)[2] == pytest.approx(10.0, abs=0.01)  # 5 m/s for 2 s
    assert b.horiz_accuracy_m > a.horiz_accuracy_m == pytest.approx(2.4477 * math.hypot(2.0, 6.0))
    assert b.speed_mps == pytest.approx(5.0) and b.course_deg == pytest.approx(math.degrees(math.atan2(3, 4)))
    lost = TrackState(10.0, False, frame=7).fix_at(10.5, 1e9)
    assert lost.fix_type == 0 and lost.lat is None and not lost.fix


class _Peer:
    """The autopilot's side of a MAVLink link on 127.0.0.1: records every GPS_INPUT (with when it
    came) and, once it has heard from the loop, sends ATTITUDE and ALTITUDE from ``readings(t)``
    (t: seconds since it first heard) ten times a second."""

    def __init__(self, readings=None) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1,
                                               dialect="common")
        self.port = self.conn.port.getsockname()[1]
        self.readings, self.got, self.heard = readings, [], None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last = 0.0
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            now = time.monotonic()
            if m is not None:
                self.heard = self.heard or now
                if m.get_type() == "GPS_INPUT":
                    self.got.append((now, m))
            if self.readings and self.heard and now - last >= 0.1:
                heading, alt = self.readings(now - self.heard)
                self.conn.mav.attitude_send(int(1000 * (now - self.heard)), 0.0, 0.0,
                                            math.radians((heading + 180) % 360 - 180), 0, 0, 0)
                self.conn.mav.altitude_send(int(1e6 * (now - self.heard)), 0, 400.0, alt, alt, alt, alt)
                last = now

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


def _read_pty(master: int, into: bytearray, stop: threading.Event) -> None:
    while not stop.is_set():
        if select.select([master], [], [], 0.05)[0]:
            try:
                into.extend(os.read(master, 65536))
            except OSError:
                return


def _watch_live(port: int, events: list, stop: threading.Event) -> None:
    """A live-map viewer: connect to /events as soon as the port listens; keep each line."""
    import urllib.request

    while not stop.is_set():
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/events", timeout=30) as r:
                for raw in r:
                    line = raw.decode().strip()
                    if line and not line.startswith(":"):
                        events.append(line)
                return
        except OSError:
            time.sleep(0.02)


def test_video_and_srt_through_the_loop_to_mavlink_and_nmea(demo_flight, tmp_path, run_dus):
    """``dus fly``'s flight as an H.264 video and its SRT, tracked by ``dus track`` sending
    GPS_INPUT to a MAVLink peer and NMEA to a pseudo-terminal: every message decodes; no fix
    before the track's first tracking frame; every fix within 50 m of the truth at its moment,
    its horizontal accuracy covering the error for at least 90 %; five a second of flight; NMEA
    with valid checksums, quality 0 exactly when no fix; the log holds what was sent; and the
    video's track is the PNG folder's within 1 m."""
    import pynmea2

    out, _ = demo_flight
    clip = _clip(out / "flight", tmp_path / "clip", 16)
    video = tmp_path / "clip.mp4"
    srt = write_video(clip, video)
    assert srt == tmp_path / "clip.SRT" and len(VideoFootage(video, srt)) == 16
    peer = _Peer()
    master, slave = os.openpty()
    nmea, stop = bytearray(), threading.Event()
    reader = threading.Thread(target=_read_pty, args=(master, nmea, stop), daemon=True)
    reader.start()
    log = tmp_path / "sent.geojsons"
    with socket.socket() as s:  # a free port for the live map, and a viewer that waits for it
        s.bind(("127.0.0.1", 0))
        web = s.getsockname()[1]
    events: list[str] = []
    viewer = threading.Thread(target=_watch_live, args=(web, events, stop), daemon=True)
    viewer.start()
    try:
        code, stdout, err = run_dus(["track", video, "-c", out / "flight-catalog", "--mavlink",
                                     f"udpout:127.0.0.1:{peer.port}", "--nmea", os.ttyname(slave), "--log", log,
                                     "--web", f"127.0.0.1:{web}", "-o", tmp_path / "tr.geojson", "-q"])
        time.sleep(0.3)
    finally:
        stop.set()
        viewer.join(2)
        reader.join(2)
        peer.close()
        os.close(master)
        os.close(slave)
    assert code == 0, err
    summary = json.loads(stdout)
    msgs = [m for _, m in peer.got]
    assert len(msgs) == summary["loop"]["messages"] >= 5 * 15
    frames = json.loads((tmp_path / "tr.geojson").read_text())["features"]
    props = [f["properties"] for f in frames if f["properties"].get("role") != "track"]
    start = next(p["time_s"] for p in props if p["state"] == "tracking")
    t, lon, lat = _truth(clip)
    t0 = msgs[0].time_usec / 1e6
    errors, covered = [], []
    for m in msgs:
        flight_s = m.time_usec / 1e6 - t0
        if flight_s < start:
            assert m.fix_type == 0, flight_s
        if m.fix_type:
            e = GEOD.inv(np.interp(flight_s, t, lon), np.interp(flight_s, t, lat), m.lon / 1e7, m.lat / 1e7)[2]
            errors.append(e)
            covered.append(e <= m.horiz_accuracy)
    assert len(errors) >= 30 and max(errors) <= 50, max(errors)
    assert np.mean(covered) >= 0.9
    steps = np.diff([m.time_usec for m in msgs]) / 1e6
    assert np.all(np.abs(steps - 0.2) <= 0.02)
    lines = [s for s in nmea.decode("ascii").split("\r\n") if s]
    parsed = [pynmea2.parse(s, check=True) for s in lines]
    gga = [p for p in parsed if p.sentence_type == "GGA"]
    assert len(gga) == len(msgs) and {p.sentence_type for p in parsed} == {"GGA", "RMC", "VTG"}
    assert [int(p.gps_qual) > 0 for p in gga] == [m.fix_type > 0 for m in msgs]
    logged = [json.loads(line.lstrip("\x1e")) for line in log.read_text().split("\n") if line]  # RS starts each
    assert [r["properties"]["fix_type"] for r in logged] == [m.fix_type for m in msgs]
    assert all((r["geometry"] is None) == (r["properties"]["fix_type"] == 0) for r in logged)
    # the live map's viewer saw every frame and every message, as they were sent
    assert sum(e == "event: frame" for e in events) == 16 and events[-2:] == ["event: end", "data: {}"]
    live_fix = [json.loads(e[6:])["fix_type"] for i, e in enumerate(events) if events[i - 1] == "event: fix"]
    assert live_fix == [m.fix_type for m in msgs]
    png = {int(r.split(",")[0]): r for r in (out / "track.csv").read_text().splitlines()[1:]}
    header = (out / "track.csv").read_text().splitlines()[0].split(",")
    col = header.index("error_m")
    png_err = [float(png[p["frame"]].split(",")[col]) for p in props if png[p["frame"]].split(",")[col]]
    mine = [p["error_m"] for p in props if p["error_m"] is not None]
    assert len(mine) == len(png_err) and abs(np.median(mine) - np.median(png_err)) <= 1.0


def test_realtime_takes_the_newest_frame_and_the_autopilots_readings(demo_flight, tmp_path, run_dus):
    """A video with no telemetry, played at its own pace: the heading and the height come from
    the MAVLink peer's ATTITUDE and ALTITUDE (without them no frame could be tracked); frames the
    track cannot keep up with are skipped and counted, never queued; the messages keep their
    rate on the wall clock."""
    out, _ = demo_flight
    clip = _clip(out / "flight", tmp_path / "clip", 8)
    header, *lines = (clip / "cameras.csv").read_text().splitlines()
    rows = [r.split(",") for r in lines]
    # a 10 fps camera (each of the flight's 1 s frames taken ten times): a search takes longer
    # than 0.1 s on any CPU, so frames come faster than the track can take them on every machine
    table = [header] + [",".join([r[0], f"{float(r[1]) + k / 10:.3f}", *r[2:]]) for r in rows for k in range(10)]
    (clip / "cameras.csv").write_text("\n".join(table) + "\n")
    video = tmp_path / "clip.mp4"
    write_video(clip, video).unlink()  # a camera with no telemetry file
    peer = _Peer(lambda s: (float(rows[min(int(s), 7)][2]), float(rows[min(int(s), 7)][3])))
    try:
        code, stdout, err = run_dus(["track", video, "-c", out / "flight-catalog", "--fov", "94", "--realtime",
                                     "--rate-hz", "10", "--mavlink", f"udpout:127.0.0.1:{peer.port}",
                                     "-o", tmp_path / "tr.geojson", "-q"])
    finally:
        peer.close()
    assert code == 0, err
    loop = json.loads(stdout)["loop"]
    skipped = int(err.split("warning: ")[1].split()[0]) if "no altitude yet" in err else 0
    assert loop["frames_read"] == 80 and loop["frames_dropped"] >= 1
    assert loop["frames_tracked"] + loop["frames_dropped"] + skipped == 80 and loop["frames_tracked"] >= 2
    assert loop["rate_hz"] == pytest.approx(10, rel=0.1)
    when = np.array([w for w, _ in peer.got])
    assert np.median(np.diff(when)) == pytest.approx(0.1, rel=0.1)


def test_bad_footage_and_links_are_one_line(demo_flight, tmp_path, run_dus):
    """Telemetry of another length, a corrupt video, a MAVLink URL or NMEA device that cannot be
    opened, a log of an unknown kind, frames 60 degrees off nadir: one line, exit 2, no track
    written."""
    from dataclasses import replace

    out, _ = demo_flight
    cat = out / "flight-catalog"
    clip = _clip(out / "flight", tmp_path / "clip", 6)
    video = tmp_path / "clip.mp4"
    srt = write_video(clip, video)
    short = tmp_path / "short.SRT"
    write_srt(short, read_srt(srt)[:3])
    (tmp_path / "bad.mp4").write_bytes(os.urandom(4000))
    steep = tmp_path / "steep.SRT"  # the gimbal says it looks 60 degrees off nadir
    write_srt(steep, [replace(r, pitch_deg=-30.0) for r in read_srt(srt)])
    cases = {
        "does not match": [video, "--srt", short],
        "not a video": [tmp_path / "bad.mp4", "--fov", "94", "--altitude", "300"],
        "cannot open the MAVLink link": [video, "--mavlink", "udpin:256.0.0.1:14550"],
        "is not a MAVLink URL": [video, "--mavlink", "udp-127.0.0.1-14550"],
        "cannot open the NMEA output": [video, "--nmea", tmp_path / "no-such-tty"],
        "message log": [video, "--log", tmp_path / "log.txt"],
        "off nadir": [video, "--srt", steep],
        "has no altitude": [video, "--srt", short.with_name("none.SRT"), "--fov", "94"],
        "camera_matrix": [video, "--calibration", tmp_path / "bad.yaml"],
    }
    (tmp_path / "bad.yaml").write_text("%YAML:1.0\nimage_width: 640\n")
    write_srt(short.with_name("none.SRT"), [replace(r, rel_alt_m=None) for r in read_srt(srt)])
    for needle, args in cases.items():
        log = tmp_path / "sent.csv"
        logged = [] if "--log" in args else ["--log", log]
        code, _, err = run_dus(["track", *args, *logged, "-c", cat, "-o", tmp_path / "tr.geojson", "-q"])
        assert code == 2 and needle in err and len(err.splitlines()) == 1, (needle, err)
        assert not (tmp_path / "tr.geojson").exists()
        if needle == "off nadir":  # the log is what was sent: no fix, frame after frame
            assert all(r.split(",")[3] == "0" for r in log.read_text().splitlines()[1:])
            log.unlink()
        else:  # a run refused before it sent anything leaves no log
            assert not log.exists(), needle


def test_photos_carry_their_readings_and_a_watched_folder_takes_them_as_they_land(demo_flight, tmp_path):
    """``dus fly --photos``' JPEGs read back as the flight folder's readings and truth (DJI-style
    XMP and EXIF, no cameras.csv); a folder being written into yields each photo as it lands."""
    from localize.footage import FolderFootage, PhotoFootage, open_footage, write_photos

    out, _ = demo_flight
    clip = _clip(out / "flight", tmp_path / "clip", 5)
    photos = write_photos(clip, tmp_path / "photos")
    got, want = list(open_footage(tmp_path / "photos")), list(FolderFootage(clip))
    assert [f.time_s for f in got] == pytest.approx([f.time_s for f in want])
    for a, b in zip(got, want):
        assert (a.heading_deg, a.altitude_m, a.fov_deg, a.pitch_deg) == pytest.approx(
            (b.heading_deg, b.altitude_m, b.fov_deg, b.pitch_deg), abs=2e-3)
        assert (a.truth.lon, a.truth.lat) == pytest.approx((b.truth.lon, b.truth.lat), abs=1e-7)
        assert np.abs(a.image.astype(int) - b.image).mean() < 4  # JPEG, quality 90
    live = tmp_path / "live"
    live.mkdir()

    def land() -> None:
        for p in photos:
            time.sleep(0.3)
            shutil.copy(p, live / f".{p.name}")  # written, then renamed into place, as a camera's writer should
            os.replace(live / f".{p.name}", live / p.name)

    writer = threading.Thread(target=land)
    writer.start()
    t0 = time.monotonic()
    seen = [(f.name, f.captured - t0) for f in PhotoFootage(live, watch=True, idle_s=1.0)]
    writer.join()
    assert [n for n, _ in seen] == [p.name for p in photos]
    assert all(0.25 * (k + 1) <= at <= 0.3 * (k + 1) + 0.5 for k, (_, at) in enumerate(seen))


def test_a_stream_that_stops_and_a_serial_port_that_vanishes(demo_flight, tmp_path, run_dus):
    """A live stream (a video opened as a URL) that ends: the fixes stop and the command says so
    (one line, exit 2). An NMEA serial device unplugged mid-flight (its pseudo-terminal closed):
    one line, exit 2, and the log holds what was sent until then, no fix among it."""
    out, _ = demo_flight
    cat = out / "flight-catalog"
    clip = _clip(out / "flight", tmp_path / "clip", 6)
    video = tmp_path / "clip.mp4"
    write_video(clip, video)
    log = tmp_path / "sent.csv"
    code, _, err = run_dus(["track", f"file://{video}", "-c", cat, "--fov", "94", "--altitude", "320",
                            "--coast-s", "0.5", "--log", log, "-o", tmp_path / "tr.geojson", "-q"])
    assert code == 2 and "the stream stopped after 6 frames" in err and len(err.splitlines()) == 1, err
    rows = log.read_text().splitlines()[1:]
    assert rows and rows[-1].split(",")[3] == "0"

    master, slave = os.openpty()
    got = bytearray()

    def unplug() -> None:
        while len(got) < 200:
            if select.select([master], [], [], 0.05)[0]:
                got.extend(os.read(master, 4096))
        os.close(master)

    t = threading.Thread(target=unplug, daemon=True)
    t.start()
    log2 = tmp_path / "sent2.csv"
    try:
        code, _, err = run_dus(["track", video, "-c", cat, "--nmea", os.ttyname(slave), "--log", log2,
                                "-o", tmp_path / "tr2.geojson", "-q"])
    finally:
        t.join(5)
        os.close(slave)
    assert code == 2 and "the NMEA output" in err and "failed" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "tr2.geojson").exists()
    sent = [r.split(",") for r in log2.read_text().splitlines()[1:]]
    assert sent and all(r[3] == "0" for r in sent)


def test_a_lens_calibration_round_trips_and_undoes_its_distortion(demo_flight, tmp_path):
    """A frame recorded through a barrel lens (k1 -0.25) and undistorted with its calibration,
    written and read back as OpenCV's YAML, is the ideal frame again inside its border; a file
    that is not a calibration is refused with the reason."""
    from localize.lens import (
        Calibration,
        distort,
        read_calibration,
        undistort,
        write_calibration,
    )
    from localize.queries import read_image

    out, _ = demo_flight
    img = read_image(out / "flight" / "frames" / "000003.png")
    cal = Calibration.pinhole(img.shape[1], img.shape[0], 94.0, (-0.25, 0.0, 0.0, 0.0, 0.0))
    write_calibration(tmp_path / "cam.yaml", cal)
    back = read_calibration(tmp_path / "cam.yaml")
    assert back == cal and back.fov_deg() == pytest.approx(94.0)
    bent = distort(img, cal)
    mid = slice(160, 480)
    assert np.abs(bent[mid, mid].astype(int) - img[mid, mid]).mean() > 8
    assert np.abs(undistort(bent, back)[mid, mid].astype(int) - img[mid, mid]).mean() < 3
    (tmp_path / "bad.yaml").write_text("%YAML:1.0\nimage_width: 640\n")
    with pytest.raises(ValueError, match="camera_matrix"):
        read_calibration(tmp_path / "bad.yaml")


@pytest.mark.slow
def test_a_real_flight_from_video_sends_no_wrong_fix(shared_data, tmp_path, run_dus):
    """A short random flight over the NAIP pair with the gimbal jittering +-15 degrees, as H.264 and
    its SRT, tracked by ``dus track --mavlink`` to a loopback peer: it converges, the messages say
    no fix before, and none is more than 50 m off the truth at its moment."""
    d = shared_data / "naip"
    cat, fl, video = tmp_path / "cat", tmp_path / "fl", tmp_path / "fl.mp4"
    for args in (["catalog", "init", "-c", cat],
                 ["catalog", "add", "naip", "-c", cat, "--reference", d / "m_4709963_se_14_1_20100629.tif",
                  "--query", d / "m_4709963_se_14_1_20200831.tif"],
                 ["build", "-c", cat, "--stage", "index", "-q"],
                 ["fly", "-c", cat, "--random", "--frames", "30", "--speed", "20", "--seed", "1",
                  "--pitch-jitter-deg", "15", "--video", video, "--out-dir", fl, "-q"]):
        code, _, err = run_dus(args)
        assert code == 0, (args, err)
    peer = _Peer()
    try:
        code, out, err = run_dus(["track", video, "-c", cat, "--refine", "--mavlink", f"udpout:127.0.0.1:{peer.port}",
                                  "-o", tmp_path / "tr.geojson", "-q"])
        time.sleep(0.3)
    finally:
        peer.close()
    assert code == 0, err
    assert json.loads(out)["converged_at"] is not None
    t, lon, lat = _truth(fl)
    msgs = [m for _, m in peer.got]
    t0 = msgs[0].time_usec / 1e6
    first = next(k for k, m in enumerate(msgs) if m.fix_type > 0)
    assert all(m.fix_type == 0 for m in msgs[:first])
    errors = [GEOD.inv(np.interp(s, t, lon), np.interp(s, t, lat), m.lon / 1e7, m.lat / 1e7)[2]
              for m in msgs[first:] if m.fix_type > 0 and (s := m.time_usec / 1e6 - t0) <= t[-1]]
    assert len(errors) >= 40 and max(errors) <= 50, max(errors)
