"""Flight telemetry beside a video: DJI-style SRT subtitles, read and written.

A DJI camera writes one subtitle per video frame; its text holds bracketed ``key: value``
pairs (the names vary a little by model)::

    1
    00:00:00,000 --> 00:00:01,000
    <font size="28">FrameCnt: 1, DiffTime: 1000ms
    2026-12-17 10:00:00.000
    [iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [focal_len: 16.80] [latitude: 30.044400]
    [longitude: 31.235700] [rel_alt: 333.000 abs_alt: 356.000] [gb_yaw: 45.1 gb_pitch: -90.0 gb_roll: 0.0] </font>

What is read (:class:`TelemetryRecord`): ``FrameCnt``; the subtitle's start and end (s);
``rel_alt`` (height above take-off, m: the height above the ground where the ground is
flat), ``abs_alt`` (above sea level, m); ``gb_yaw`` (the camera's heading, degrees clockwise
from north; ``yaw`` where there is no gimbal reading); ``gb_pitch`` (-90 is straight down),
``gb_roll``; ``focal_len`` (35 mm equivalent, mm, matched on the diagonal as EXIF's
FocalLengthIn35mmFilm); ``latitude``/``longitude`` (GNSS, degrees: the truth of a flight
shot while GPS was up, never used to localize). A missing value is None.
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass
from pathlib import Path

from geotiles.files import atomic_write_text

from .errors import FootageError
from .queries import fov_from_focal_35mm

_PAIR = re.compile(r"([A-Za-z_]+)\s*:\s*([-+]?\d+(?:\.\d+)?)")
_STAMP = re.compile(r"\d{4}-\d{2}-\d{2}[ T]\d{2}:\d{2}:\d{2}(?:[.,]\d+)?")


@dataclass(frozen=True)
class TelemetryRecord:
    """One subtitle's readings: its frame count, start and end (s from the video's start), the
    heights (m), the camera's heading and attitude (degrees), its 35 mm equivalent focal length
    (mm), the GNSS position (degrees) and the wall-clock stamp, each None when not written."""

    index: int
    start_s: float
    end_s: float
    frame: int | None = None
    rel_alt_m: float | None = None
    abs_alt_m: float | None = None
    yaw_deg: float | None = None
    pitch_deg: float | None = None  # the gimbal's: -90 looks straight down
    roll_deg: float | None = None
    focal_35mm: float | None = None
    lat: float | None = None
    lon: float | None = None
    stamp: str | None = None

    @property
    def off_nadir_deg(self) -> tuple[float, float]:
        """(pitch, roll) off nadir, degrees: pitch positive towards the frame's top."""
        pitch = 0.0 if self.pitch_deg is None else self.pitch_deg + 90.0
        return pitch, 0.0 if self.roll_deg is None else self.roll_deg

    def fov_deg(self, width_px: int, height_px: int) -> float | None:
        """The horizontal field of view (degrees) of a ``width_px`` x ``height_px`` frame, from the
        focal length."""
        if not self.focal_35mm or self.focal_35mm <= 0:
            return None
        return fov_from_focal_35mm(self.focal_35mm, width_px, height_px)


def _number(pairs: dict[str, float], *keys: str) -> float | None:
    return next((pairs[k] for k in keys if k in pairs), None)


def read_srt(path: str | Path) -> list[TelemetryRecord]:
    """Every subtitle of a DJI-style SRT file, in time order; :class:`FootageError` for a file
    that is not SRT or holds no subtitle."""
    import srt

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise FootageError(f"cannot read the telemetry {path}: {exc}") from exc
    try:
        subs = list(srt.parse(text))
    except (srt.SRTParseError, ValueError) as exc:
        raise FootageError(f"{path} is not an SRT subtitle file: {str(exc).splitlines()[0][:120]}") from None
    out = []
    for s in subs:
        content = re.sub(r"<[^>]*>", " ", s.content)
        pairs = {k.lower(): float(v) for k, v in _PAIR.findall(content)}
        stamp = _STAMP.search(content)
        yaw = _number(pairs, "gb_yaw", "yaw")
        lat, lon = _number(pairs, "latitude", "lat"), _number(pairs, "longitude", "lon", "longtitude")
        out.append(TelemetryRecord(
            index=s.index, start_s=s.start.total_seconds(), end_s=s.end.total_seconds(),
            frame=None if "framecnt" not in pairs else int(pairs["framecnt"]),
            rel_alt_m=_number(pairs, "rel_alt"), abs_alt_m=_number(pairs, "abs_alt"),
            yaw_deg=None if yaw is None else yaw % 360.0, pitch_deg=_number(pairs, "gb_pitch"),
            roll_deg=_number(pairs, "gb_roll"), focal_35mm=_number(pairs, "focal_len"),
            lat=lat, lon=lon, stamp=None if stamp is None else stamp.group(0)))
    if not out:
        raise FootageError(f"{path} holds no subtitles")
    return sorted(out, key=lambda r: r.start_s)


def write_srt(path: str | Path, records: list[TelemetryRecord]) -> None:
    """Write records as a DJI-style SRT file (atomically)."""
    import srt

    subs = []
    for r in records:
        parts = [f"FrameCnt: {r.frame if r.frame is not None else r.index}, "
                 f"DiffTime: {round(1000 * (r.end_s - r.start_s))}ms"]
        if r.stamp:
            parts.append(r.stamp)
        fields = []
        if r.focal_35mm is not None:
            fields.append(f"[focal_len: {r.focal_35mm:.4f}]")
        if r.lat is not None and r.lon is not None:
            fields.append(f"[latitude: {r.lat:.7f}] [longitude: {r.lon:.7f}]")
        alts = [f"{k}: {v:.3f}" for k, v in (("rel_alt", r.rel_alt_m), ("abs_alt", r.abs_alt_m)) if v is not None]
        if alts:
            fields.append(f"[{' '.join(alts)}]")
        angles = (("gb_yaw", r.yaw_deg), ("gb_pitch", r.pitch_deg), ("gb_roll", r.roll_deg))
        gimbal = [f"{k}: {v:.3f}" for k, v in angles if v is not None]
        if gimbal:
            fields.append(f"[{' '.join(gimbal)}]")
        parts.append(" ".join(fields))
        subs.append(srt.Subtitle(index=r.index, start=dt.timedelta(seconds=r.start_s),
                                 end=dt.timedelta(seconds=r.end_s),
                                 content='<font size="28">' + "\n".join(parts) + " </font>"))
    atomic_write_text(Path(path), srt.compose(subs, reindex=False))


def match_times(records: list[TelemetryRecord], times_s: list[float], source: str) -> list[TelemetryRecord]:
    """The record of each frame time (s from the video's start): the subtitle that holds it
    (start <= t < end), else the nearest start within half a frame interval.
    :class:`FootageError` when a frame has none, so telemetry of another video, or cut or
    shifted, is refused rather than paired with the wrong frames."""
    import bisect

    starts = [r.start_s for r in records]
    gaps = sorted(b - a for a, b in zip(times_s, times_s[1:]))
    slack = 0.5 * (gaps[len(gaps) // 2] if gaps else 1.0)
    out = []
    for k, t in enumerate(times_s):
        i = bisect.bisect_right(starts, t + 1e-6) - 1
        near = [j for j in (i, i + 1) if 0 <= j < len(records)]
        best = min(near, key=lambda j: abs(records[j].start_s - t), default=None)
        if i >= 0 and records[i].start_s - 1e-6 <= t < records[i].end_s - 1e-6:
            out.append(records[i])
        elif best is not None and abs(records[best].start_s - t) <= slack:
            out.append(records[best])
        else:
            span = f"{records[0].start_s:.2f}-{records[-1].end_s:.2f} s"
            raise FootageError(f"the telemetry does not match {source}: frame {k} at {t:.2f} s has no subtitle "
                               f"(the subtitles span {span}); give the video's own .SRT")
    if times_s and records[-1].start_s > times_s[-1] + max(4 * slack, 1.0):
        raise FootageError(f"the telemetry does not match {source}: its subtitles run to {records[-1].end_s:.2f} s, "
                           f"the video's frames end at {times_s[-1]:.2f} s; give the video's own .SRT")
    return out
