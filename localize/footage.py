"""Footage to track: frames with the drone's readings, from a flight folder, a video with its
telemetry, or a live camera or stream.

Every source yields :class:`FootageFrame` in order: the image (RGB uint8), its time (s from the
source's start: a video frame's presentation time), and what is known of the camera then
(heading, height above the ground, field of view, gimbal pitch and roll off nadir), with the
truth where the footage carries it (a flight folder's ``poses.geojson``; an SRT's GNSS
position, recorded while GPS was up). The truth is never used to localize.

* :class:`FolderFootage`: a flight folder (``dus fly``: frames and ``cameras.csv``).
* :class:`VideoFootage`: a video file (MP4, MOV, MKV ..., decoded with PyAV) and a DJI-style SRT
  (:mod:`localize.telemetry`) matched to its frames by time.
* :class:`PhotoFootage`: a folder of JPEGs whose EXIF and DJI-style XMP carry the readings, or a
  folder being written into (``watch``: photos taken as they land).
* :class:`CaptureFootage`: a camera index or a stream URL, read with OpenCV as frames come.

:func:`write_video` turns a flight folder into a video and its SRT, as a drone's camera
records them (H.264 where the installed codecs have it, else MPEG-4).
"""

from __future__ import annotations

import datetime as dt
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from .errors import FootageError
from .flight import Flight, FramePose, read_flight
from .queries import film_width_mm, focal_35mm_from_fov, read_image
from .telemetry import TelemetryRecord, match_times, read_srt, write_srt

#: Suffixes read as video files.
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".m4v", ".ts")
#: The wall-clock stamp a video written from a flight starts at (a flight has no date).
VIDEO_EPOCH = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


@dataclass
class FootageFrame:
    """One frame and what the drone knew when it took it (see the module's docstring); readings
    not known are None (pitch and roll: 0, a nadir camera)."""

    index: int
    time_s: float
    image: np.ndarray
    heading_deg: float | None
    altitude_m: float | None
    fov_deg: float | None
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    name: str = ""
    truth: FramePose | None = None
    captured: float | None = None  # time.monotonic() when it was read (live sources)
    alt_amsl_m: float | None = None  # above sea level (m), when the telemetry has it


class Footage:
    """A source of :class:`FootageFrame` (iterate it); ``live`` sources deliver frames as the
    camera takes them, the others as fast as they are read. Close it, or use it as a context
    manager."""

    live = False
    name = ""

    def __iter__(self) -> Iterator[FootageFrame]:
        raise NotImplementedError

    def widest_footprint_m(self) -> float | None:
        """The widest ground footprint of the frames (m) as their readings give it before they are
        read; None where it is not known until they come."""
        return None

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FolderFootage(Footage):
    """A flight folder's frames and readings (a path, or a :class:`~localize.flight.Flight` opened
    with :func:`localize.flight.read_flight`)."""

    def __init__(self, root: str | Path | Flight) -> None:
        self.flight = root if isinstance(root, Flight) else read_flight(root)
        self.name = str(self.flight.root)

    def __len__(self) -> int:
        return len(self.flight.readings)

    def widest_footprint_m(self) -> float:
        from .queries import gsd_from_camera

        return max(gsd_from_camera(r.altitude_m, r.fov_deg, 1) for r in self.flight.readings) * self.flight.frame_px

    def __iter__(self) -> Iterator[FootageFrame]:
        for k, r in enumerate(self.flight.readings):
            yield FootageFrame(k, r.time_s, read_image(self.flight.image_path(k)),
                               None if not math.isfinite(r.heading_deg) else r.heading_deg, r.altitude_m, r.fov_deg,
                               r.pitch_deg, r.roll_deg, r.image,
                               None if self.flight.truth is None else self.flight.truth[k])


def _open_video(path: Path):
    import av

    try:
        container = av.open(str(path))
        stream = container.streams.video[0]
    except (av.FFmpegError, IndexError, OSError, UnicodeDecodeError) as exc:
        raise FootageError(f"{path} is not a video that can be read ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0][:120] if str(exc) else 'no video stream'})") from None
    return container, stream


def video_times(path: str | Path) -> tuple[list[float], tuple[int, int]]:
    """The presentation time (s from the first frame) of every frame of a video, read from its
    packets without decoding them, and the frames' (width, height) in pixels."""
    import av

    container, stream = _open_video(Path(path))
    try:
        base, size = stream.time_base, (stream.codec_context.width, stream.codec_context.height)
        pts = sorted(p.pts for p in container.demux(stream) if p.pts is not None)
    except av.FFmpegError as exc:
        raise FootageError(f"{path} is damaged: {str(exc).splitlines()[0][:120]}") from None
    finally:
        container.close()
    if not pts:
        raise FootageError(f"{path} holds no video frames")
    return [float((p - pts[0]) * base) for p in pts], size


class VideoFootage(Footage):
    """A video file and its telemetry: each frame at its presentation time, with the SRT
    subtitle that holds that time (:func:`localize.telemetry.match_times`). Readings the SRT
    lacks come from ``heading_deg``, ``altitude_m``, ``fov_deg``, ``pitch_deg`` when given (or,
    in the loop, from the autopilot); ``fov_deg`` also overrides the SRT's focal length."""

    def __init__(self, path: str | Path, srt: str | Path | None = None, *, fov_deg: float | None = None,
                 altitude_m: float | None = None, heading_deg: float | None = None,
                 pitch_deg: float | None = None) -> None:
        self.path, self.name = Path(path), str(path)
        if not self.path.is_file():
            raise FootageError(f"no video at {self.path}")
        self.times, (self.width, self.height) = video_times(self.path)
        self.records: list[TelemetryRecord | None] = [None] * len(self.times)
        if srt is not None:
            self.records = match_times(read_srt(srt), self.times, str(self.path))
        self.fov_deg, self.altitude_m, self.heading_deg = fov_deg, altitude_m, heading_deg
        self.pitch_deg = pitch_deg

    def widest_footprint_m(self) -> float | None:
        from .queries import gsd_from_camera

        widths = []
        for r in self.records:
            alt = r.rel_alt_m if r is not None and r.rel_alt_m is not None else self.altitude_m
            fov = self.fov_deg if self.fov_deg is not None else None if r is None else r.fov_deg(self.width,
                                                                                                   self.height)
            if alt is None or fov is None or alt <= 0:
                return None
            widths.append(gsd_from_camera(alt, fov, self.width) * self.width)
        return max(widths)

    def __len__(self) -> int:
        return len(self.times)

    def __iter__(self) -> Iterator[FootageFrame]:
        import av

        container, stream = _open_video(self.path)
        first = None
        k = 0
        try:
            for frame in container.decode(stream):
                if frame.pts is None or k >= len(self.times):
                    continue
                first = frame.pts if first is None else first
                image = frame.to_ndarray(format="rgb24")
                yield self._frame(k, float((frame.pts - first) * stream.time_base), image)
                k += 1
        except av.FFmpegError as exc:
            raise FootageError(f"{self.path} is damaged at frame {k}: {str(exc).splitlines()[0][:120]}") from None
        finally:
            container.close()

    def _frame(self, k: int, t: float, image: np.ndarray) -> FootageFrame:
        r = self.records[k]
        h, w = image.shape[:2]
        fov = self.fov_deg if self.fov_deg is not None else None if r is None else r.fov_deg(w, h)
        heading = r.yaw_deg if r is not None and r.yaw_deg is not None else self.heading_deg
        alt = r.rel_alt_m if r is not None and r.rel_alt_m is not None else self.altitude_m
        pitch, roll = (0.0, 0.0) if r is None or r.pitch_deg is None else r.off_nadir_deg
        if (r is None or r.pitch_deg is None) and self.pitch_deg is not None:  # --pitch, where the SRT has none
            pitch = self.pitch_deg
        truth = None
        if r is not None and r.lat is not None and r.lon is not None:
            truth = FramePose(k, t, r.lon, r.lat, alt or math.nan, heading if heading is not None else math.nan,
                              pitch_deg=pitch, roll_deg=roll)
        return FootageFrame(k, t, image, heading, alt, fov, pitch, roll, f"{self.path.name}#{k}", truth,
                            alt_amsl_m=None if r is None else r.abs_alt_m)


class CaptureFootage(Footage):
    """A camera (an index: ``0``) or a stream URL OpenCV can open (``rtsp://...``, ``udp://...``,
    a file), read as frames come; times are seconds since the first. Readings come from the
    options (or, in the loop, the autopilot)."""

    live = True

    def __init__(self, source: str | int, *, fov_deg: float | None = None, altitude_m: float | None = None,
                 heading_deg: float | None = None, pitch_deg: float | None = None) -> None:
        import cv2

        self.name = str(source)
        self.cap = cv2.VideoCapture(int(source) if str(source).isdigit() else str(source))
        if not self.cap.isOpened():
            raise FootageError(f"cannot open the camera or stream {source!r}")
        self.fov_deg, self.altitude_m, self.heading_deg = fov_deg, altitude_m, heading_deg
        self.pitch_deg = pitch_deg or 0.0

    def __iter__(self) -> Iterator[FootageFrame]:
        import cv2

        start, k = None, 0
        while True:
            ok, bgr = self.cap.read()
            if not ok:
                return
            now = time.monotonic()
            start = now if start is None else start
            yield FootageFrame(k, now - start, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.heading_deg,
                               self.altitude_m, self.fov_deg, self.pitch_deg, name=f"{self.name}#{k}", captured=now)
            k += 1

    def close(self) -> None:
        self.cap.release()


#: Suffixes of photos a photo folder is made of.
PHOTO_SUFFIXES = (".jpg", ".jpeg")


def _photo_time(path: Path) -> float | None:
    """A photo's capture time (s since 1970, UTC as written) from EXIF DateTimeOriginal and its
    sub-seconds, else None."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            exif = img.getexif().get_ifd(0x8769)
    except (OSError, UnidentifiedImageError, ValueError):
        return None
    stamp, sub = exif.get(0x9003), exif.get(0x9291)  # DateTimeOriginal, SubSecTimeOriginal
    try:
        t = dt.datetime.strptime(str(stamp).strip(), "%Y:%m:%d %H:%M:%S").replace(tzinfo=dt.timezone.utc)
    except ValueError:
        return None
    return t.timestamp() + (float(f"0.{str(sub).strip()}") if sub and str(sub).strip().isdigit() else 0.0)


class PhotoFootage(Footage):
    """A folder of JPEGs whose own metadata carry the readings (DJI-style XMP: ``GimbalYawDegree``,
    ``RelativeAltitude``, ``GimbalPitchDegree``/``GimbalRollDegree``, ``GpsLatitude``/``GpsLongitude``
    as the truth; EXIF: the 35 mm focal length, ``DateTimeOriginal`` and its sub-seconds as the
    time), in time order (by name where a photo has no time). With ``watch``, a folder being
    written into: photos are taken as they land (a live source) until none has come for
    ``idle_s`` seconds."""

    def __init__(self, root: str | Path, *, watch: bool = False, idle_s: float = 10.0, fov_deg: float | None = None,
                 altitude_m: float | None = None, heading_deg: float | None = None,
                 pitch_deg: float | None = None) -> None:
        self.root, self.name, self.live, self.idle_s = Path(root), str(root), watch, idle_s
        self.fov_deg, self.altitude_m, self.heading_deg, self.pitch_deg = fov_deg, altitude_m, heading_deg, pitch_deg
        if not watch and not self._photos():
            raise FootageError(f"{root} holds neither a flight (no cameras.csv: make one with dus fly ... --out-dir "
                               f"{root}) nor JPEG photos")

    def _photos(self) -> list[Path]:
        # names starting with a dot are a writer's temporary files, not photos yet
        return sorted(p for p in self.root.iterdir()
                      if p.suffix.lower() in PHOTO_SUFFIXES and not p.name.startswith(".") and p.is_file())

    def __len__(self) -> int:
        return len(self._photos())

    def _frame(self, k: int, path: Path, t: float, first: float) -> FootageFrame:
        from .queries import dji_xmp, image_metadata

        reading, xmp = image_metadata(path), dji_xmp(path)

        def number(key: str) -> float | None:
            try:
                return float(xmp[key]) if key in xmp else None
            except ValueError:
                return None

        pitch, roll = number("GimbalPitchDegree"), number("GimbalRollDegree")
        heading = reading.heading_deg if reading.heading_deg is not None else self.heading_deg
        alt = reading.altitude_m if reading.altitude_m is not None else self.altitude_m
        fov = self.fov_deg if self.fov_deg is not None else reading.fov_deg
        off = (pitch + 90.0) if pitch is not None else (self.pitch_deg or 0.0)
        lat, lon = number("GpsLatitude"), number("GpsLongitude") or number("GpsLongtitude")
        truth = None
        if lat is not None and lon is not None:
            truth = FramePose(k, t - first, lon, lat, alt or math.nan, heading if heading is not None else math.nan,
                              pitch_deg=off, roll_deg=roll or 0.0)
        return FootageFrame(k, t - first, read_image(path), heading, alt, fov, off, roll or 0.0, path.name, truth,
                            alt_amsl_m=number("AbsoluteAltitude"))

    def __iter__(self) -> Iterator[FootageFrame]:
        if not self.live:
            photos = self._photos()
            times = [_photo_time(p) for p in photos]
            if all(t is not None for t in times):
                order = sorted(range(len(photos)), key=lambda i: times[i])
                if any(times[b] <= times[a] for a, b in zip(order, order[1:])):
                    raise FootageError(f"{self.root}: two photos were taken at the same time; times must increase")
            else:  # no capture times: one a second, in name order
                order, times = list(range(len(photos))), [float(i) for i in range(len(photos))]
            for k, i in enumerate(order):
                yield self._frame(k, photos[i], times[i], times[order[0]])
            return
        seen: set[Path] = set()
        start, last_new, k = None, time.monotonic(), 0
        while time.monotonic() - last_new <= self.idle_s:
            new = [p for p in self._photos() if p not in seen]
            if not new:
                time.sleep(0.05)
                continue
            for p in new:  # only the newest is worth tracking; the loop drops the others
                seen.add(p)
            now = last_new = time.monotonic()
            start = now if start is None else start
            fr = self._frame(k, new[-1], now, start)
            fr.captured = now
            yield fr
            k += 1


def open_footage(source: str | Path, srt: str | Path | None = None, *, watch: bool = False,
                 **readings) -> Footage:
    """The footage ``source`` names: a flight folder, a video file (with ``srt``), a camera index or
    a stream URL (see the module's docstring); ``readings`` (``fov_deg``, ``altitude_m``,
    ``heading_deg``) fill what the telemetry lacks."""
    text = str(source)
    if text.isdigit() or "://" in text:
        return CaptureFootage(text, **readings)
    path = Path(source)
    if path.is_dir():
        if watch or not (path / "cameras.csv").is_file():
            return PhotoFootage(path, watch=watch, **readings)
        if srt is not None or any(v is not None for v in readings.values()):
            raise FootageError("a flight folder's cameras.csv has its readings: --srt, --fov, --altitude and --pitch "
                               "go with a video, photos or a live source")
        return FolderFootage(path)
    if path.suffix.lower() in VIDEO_SUFFIXES:
        return VideoFootage(path, srt, **readings)
    if not path.exists():
        raise FootageError(f"no flight folder, video or stream at {source}")
    raise FootageError(f"{source} is neither a flight folder nor a video ({', '.join(VIDEO_SUFFIXES)})")


def video_codec() -> str:
    """The codec :func:`write_video` uses: H.264 (libx264) where PyAV's FFmpeg has it, else MPEG-4."""
    import av

    return "libx264" if "libx264" in av.codecs_available else "mpeg4"


def write_video(flight_dir: str | Path, video: str | Path, *, codec: str | None = None, quality: int = 23) -> Path:
    """Write a flight folder's frames as a video (``quality``: x264's CRF, or MPEG-4's
    quantiser scale ``quality // 8``) at the flight's frame rate, and beside it a DJI-style SRT
    (same name, ``.SRT``) with each frame's readings and its true position. Both are written to
    temporary files and renamed; returns the SRT's path."""
    import av

    from geotiles.files import temp_path

    flight = read_flight(flight_dir)
    video = Path(video)
    if video.suffix.lower() not in VIDEO_SUFFIXES:
        raise FootageError(f"a video's name must end in one of {', '.join(VIDEO_SUFFIXES)}, got {video.name}")
    times = [r.time_s for r in flight.readings]
    gaps = np.diff(times) if len(times) > 1 else np.array([1.0])
    rate = Fraction(1 / float(np.median(gaps))).limit_denominator(1000)
    codec = codec or video_codec()
    tmp = temp_path(video)  # ends in .part.mp4 (or the like): FFmpeg picks the container by the suffix
    try:
        with av.open(str(tmp), "w") as out:
            stream = out.add_stream(codec, rate=rate)
            first = read_image(flight.image_path(0))
            stream.height, stream.width = first.shape[:2]
            stream.pix_fmt = "yuv420p"
            if codec == "libx264":
                stream.options = {"crf": str(quality), "preset": "veryfast"}
            else:
                stream.bit_rate, stream.options = 0, {"qscale": str(max(2, quality // 8))}
            stream.codec_context.time_base = 1 / rate
            for k, r in enumerate(flight.readings):
                img = first if k == 0 else read_image(flight.image_path(k))
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
                frame.pts = round((r.time_s - times[0]) * rate)
                for packet in stream.encode(frame):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
        records = []
        for k, r in enumerate(flight.readings):
            t0 = r.time_s - times[0]
            t1 = (flight.readings[k + 1].time_s - times[0]) if k + 1 < len(times) else t0 + float(1 / rate)
            pose = None if flight.truth is None else flight.truth[k]
            stamp = (VIDEO_EPOCH + dt.timedelta(seconds=r.time_s)).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
            records.append(TelemetryRecord(
                index=k + 1, start_s=t0, end_s=t1, frame=k + 1, rel_alt_m=r.altitude_m,
                yaw_deg=None if not math.isfinite(r.heading_deg) else r.heading_deg,
                pitch_deg=r.pitch_deg - 90.0, roll_deg=r.roll_deg,
                focal_35mm=focal_35mm_from_fov(r.fov_deg, first.shape[1], first.shape[0]),
                lat=None if pose is None else pose.lat, lon=None if pose is None else pose.lon, stamp=stamp))
        srt_path = video.with_suffix(".SRT")
        write_srt(srt_path, records)
        tmp.replace(video)
    finally:
        tmp.unlink(missing_ok=True)
    return srt_path


def write_photos(flight_dir: str | Path, out_dir: str | Path, quality: int = 90) -> list[Path]:
    """Write a flight folder's frames as JPEGs in ``out_dir`` (made if missing), each carrying its
    readings as a DJI camera writes them: XMP ``GimbalYawDegree``, ``RelativeAltitude``,
    ``GimbalPitchDegree``, ``GimbalRollDegree`` and the true ``GpsLatitude``/``GpsLongitude``;
    EXIF the 35 mm focal length and the capture time (from :data:`VIDEO_EPOCH`). Each is written to a
    temporary file and renamed."""
    from PIL import Image

    from geotiles.files import atomic_output

    flight, out = read_flight(flight_dir), Path(out_dir)
    out.mkdir(exist_ok=True)
    paths = []
    for k, r in enumerate(flight.readings):
        img = read_image(flight.image_path(k))
        h, w = img.shape[:2]
        pose = None if flight.truth is None else flight.truth[k]
        exif = Image.Exif()
        sub = exif.get_ifd(0x8769)
        # the focal length over the width of a 35 mm equivalent sensor (FocalLengthIn35mmFilm is whole mm:
        # 14 for 14.26 would turn the field of view by a degree)
        from PIL.TiffImagePlugin import IFDRational

        sensor_mm = film_width_mm(w, h)
        sub[0x920A] = IFDRational(round(focal_35mm_from_fov(r.fov_deg, w, h) * 10000), 10000)  # FocalLength
        sub[0xA20E] = IFDRational(round(w / sensor_mm * 10000), 10000)  # FocalPlaneXResolution, px per mm
        sub[0xA210] = 4  # FocalPlaneResolutionUnit: mm
        t = VIDEO_EPOCH + dt.timedelta(seconds=r.time_s)
        sub[0x9003] = t.strftime("%Y:%m:%d %H:%M:%S")
        sub[0x9291] = f"{t.microsecond // 1000:03d}"
        attrs = {"GimbalYawDegree": f"{(r.heading_deg + 180) % 360 - 180:+.3f}",
                 "RelativeAltitude": f"{r.altitude_m:+.3f}", "GimbalPitchDegree": f"{r.pitch_deg - 90:+.3f}",
                 "GimbalRollDegree": f"{r.roll_deg:+.3f}"}
        if pose is not None:
            attrs |= {"GpsLatitude": f"{pose.lat:.8f}", "GpsLongitude": f"{pose.lon:.8f}"}
        xmp = ('<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
               '<rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" '
               + " ".join(f'drone-dji:{k}="{v}"' for k, v in attrs.items()) + "/></rdf:RDF></x:xmpmeta>")
        path = out / f"{Path(r.image).stem}.jpg"
        with atomic_output(path) as tmp:
            Image.fromarray(img).save(tmp, format="JPEG", quality=quality, exif=exif, xmp=xmp.encode())
        paths.append(path)
    return paths
