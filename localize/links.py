"""Where the fixes go, and what the autopilot says: MAVLink, NMEA 0183, and a log of every message.

* :class:`MavlinkLink` (pymavlink): sends ``GPS_INPUT`` (what ArduPilot's GPS type 14 and
  PX4 take as an external GNSS) and a ``HEARTBEAT`` a second, as an onboard computer; reads
  the autopilot's ``ATTITUDE``, ``GLOBAL_POSITION_INT``, ``ALTITUDE`` and downward
  ``DISTANCE_SENSOR`` as they come (:meth:`MavlinkLink.readings`).
* :class:`NmeaLink` (pynmea2 sentences): GGA, RMC and VTG to a serial port (pyserial), a UDP
  address or a TCP server.
* :class:`MessageLog`: every message sent, as GeoJSON text sequences (RFC 8142: ``.geojsons``)
  or CSV (``.csv``), written as it goes (a flight's black box: what was sent up to a failure
  stays).

A link that cannot be opened, or fails while sending (a serial device unplugged), is a
:class:`~localize.errors.LinkError`.
"""

from __future__ import annotations

import csv
import io
import json
import math
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import LinkError
from .gnss import FIX_3D, GnssFix, gps_week, nmea_sentences

#: MAVLink ids of an onboard computer.
ONBOARD_COMPONENT = 191
#: The network kinds of MAVLink URL pymavlink opens (a serial device is a path).
MAVLINK_SCHEMES = ("udpout", "udpin", "udp", "udpbcast", "tcp", "tcpin")
#: Readings older than this (s) are not used.
STALE_S = 2.0
#: GPS_INPUT's "unknown" dilution of precision (UINT16_MAX, as MAVLink defines it).
UNKNOWN_DOP = 65535


@dataclass(frozen=True)
class AutopilotReadings:
    """The latest of what the autopilot said (None: never, or older than :data:`STALE_S`): the
    vehicle's heading (degrees from north), its height above the ground (m: a downward
    rangefinder, else above terrain, else above home), and above sea level (m)."""

    heading_deg: float | None = None
    altitude_m: float | None = None
    alt_amsl_m: float | None = None


def _split_device(url: str, default_baud: int) -> tuple[str, int]:
    """``/dev/ttyUSB0,921600`` -> (device, baud)."""
    dev, _, baud = url.partition(",")
    if baud:
        try:
            return dev, int(baud)
        except ValueError:
            raise LinkError(f"{url}: the baud rate after the comma must be a whole number") from None
    return dev, default_baud


class MavlinkLink:
    """A MAVLink connection (``udpout:HOST:PORT``, ``udpin:HOST:PORT``, ``tcp:HOST:PORT``, or a
    serial device ``DEVICE[,BAUD]``) that sends fixes as ``GPS_INPUT`` and reads the
    autopilot's messages in the background."""

    kind = "mavlink"

    def __init__(self, url: str, *, system: int = 1, component: int = ONBOARD_COMPONENT, baud: int = 57600,
                 gps_id: int = 0) -> None:
        from pymavlink import mavutil

        self.url = url
        device, baud = _split_device(url, baud)
        scheme, _, rest = device.partition(":")
        if not (device.startswith(("/", "COM")) or (scheme in MAVLINK_SCHEMES and rest.count(":") == 1)):
            raise LinkError(f"{url} is not a MAVLink URL: give udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, "
                            "tcpin:HOST:PORT or a serial DEVICE[,BAUD]")
        try:
            self.conn = mavutil.mavlink_connection(device, baud=baud, source_system=system,
                                                   source_component=component, dialect="common",
                                                   autoreconnect=False, retries=1)
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            raise LinkError(f"cannot open the MAVLink link {url}: {exc}") from None
        self.mavlink = mavutil.mavlink
        self.gps_id = gps_id
        self._lock = threading.Lock()
        self._last_heartbeat = -math.inf
        self._readings: dict[str, tuple[float, float]] = {}  # name -> (value, monotonic time)
        self._stop = threading.Event()
        self.received = 0
        self._reader = threading.Thread(target=self._read, name="mavlink-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        m = self.mavlink
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(type=["ATTITUDE", "GLOBAL_POSITION_INT", "ALTITUDE", "DISTANCE_SENSOR"],
                                           blocking=True, timeout=0.2)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                time.sleep(0.2)
                continue
            if msg is None:
                continue
            now, kind = time.monotonic(), msg.get_type()
            self.received += 1
            if kind == "ATTITUDE":
                self._readings["heading"] = (math.degrees(msg.yaw) % 360.0, now)
            elif kind == "GLOBAL_POSITION_INT":
                if msg.hdg != 65535:  # unknown
                    self._readings["heading_gpi"] = (msg.hdg / 100.0, now)
                self._readings["relative"] = (msg.relative_alt / 1000.0, now)
                self._readings["amsl"] = (msg.alt / 1000.0, now)
            elif kind == "ALTITUDE":
                if msg.altitude_terrain > -1000 and math.isfinite(msg.altitude_terrain):
                    self._readings["terrain"] = (float(msg.altitude_terrain), now)
                if math.isfinite(msg.altitude_relative):
                    self._readings["relative"] = (float(msg.altitude_relative), now)
                if math.isfinite(msg.altitude_amsl):
                    self._readings["amsl"] = (float(msg.altitude_amsl), now)
            elif kind == "DISTANCE_SENSOR" and msg.orientation == m.MAV_SENSOR_ROTATION_PITCH_270:
                if msg.min_distance <= msg.current_distance <= msg.max_distance:
                    self._readings["range"] = (msg.current_distance / 100.0, now)

    def _fresh(self, now: float) -> dict[str, float]:
        return {k: v for k, (v, t) in list(self._readings.items()) if now - t <= STALE_S}

    def readings(self) -> AutopilotReadings:
        """The autopilot's latest readings (see :class:`AutopilotReadings`)."""
        r = self._fresh(time.monotonic())
        heading = r.get("heading", r.get("heading_gpi"))
        alt = next((r[k] for k in ("range", "terrain", "relative") if k in r and r[k] > 0), None)
        return AutopilotReadings(heading, alt, r.get("amsl"))

    def send(self, fix: GnssFix) -> None:
        """Send a fix as GPS_INPUT (and a heartbeat when a second has passed since the last)."""
        m = self.mavlink
        flags = (m.GPS_INPUT_IGNORE_FLAG_VEL_VERT | m.GPS_INPUT_IGNORE_FLAG_VDOP
                 | m.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY)
        if fix.fix_type < FIX_3D:
            flags |= m.GPS_INPUT_IGNORE_FLAG_ALT
        if not fix.fix:
            flags |= (m.GPS_INPUT_IGNORE_FLAG_HDOP | m.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
                      | m.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY | m.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY)
        week, week_ms = gps_week(fix.unix_s)
        try:
            with self._lock:
                now = time.monotonic()
                if now - self._last_heartbeat >= 1.0:
                    self.conn.mav.heartbeat_send(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 m.MAV_STATE_ACTIVE)
                    self._last_heartbeat = now
                self.conn.mav.gps_input_send(
                    int(fix.unix_s * 1e6), self.gps_id, flags, week_ms, week, fix.fix_type,
                    round((fix.lat or 0.0) * 1e7), round((fix.lon or 0.0) * 1e7),
                    float(fix.alt_amsl_m or 0.0), float(UNKNOWN_DOP if fix.hdop is None else fix.hdop),
                    float(UNKNOWN_DOP),
                    float(fix.v_north), float(fix.v_east),
                    0.0, float(fix.speed_accuracy_mps or 0.0), float(fix.horiz_accuracy_m or 0.0), 0.0,
                    fix.satellites, 0)
        except OSError as exc:
            raise LinkError(f"the MAVLink link {self.url} failed: {exc}") from None

    def close(self) -> None:
        self._stop.set()
        self._reader.join(timeout=1.0)
        try:
            self.conn.close()
        except OSError:
            pass


class NmeaLink:
    """NMEA 0183 out: ``udp:HOST:PORT`` (datagrams), ``tcp:HOST:PORT`` (a server that takes a GPS
    feed), or a serial device ``DEVICE[,BAUD]`` (pyserial; 4800 baud by default, NMEA's)."""

    kind = "nmea"

    def __init__(self, dest: str, *, baud: int = 4800, talker: str = "GP") -> None:
        self.dest, self.talker = dest, talker
        self._sock: socket.socket | None = None
        self._serial = None
        self._addr = None
        scheme, _, rest = dest.partition(":")
        try:
            if scheme in ("udp", "tcp") and rest:
                host, _, port = rest.rpartition(":")
                self._addr = (host or "127.0.0.1", int(port))
                if scheme == "udp":
                    self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                else:
                    self._sock = socket.create_connection(self._addr, timeout=5.0)
            else:
                import serial

                device, baud = _split_device(dest, baud)
                self._serial = serial.Serial(device, baudrate=baud, timeout=0, write_timeout=1.0)
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open the NMEA output {dest}: {exc}") from None

    def send(self, fix: GnssFix) -> None:
        data = "".join(s + "\r\n" for s in nmea_sentences(fix, self.talker)).encode("ascii")
        try:
            if self._serial is not None:
                self._serial.write(data)
            elif self._sock.type == socket.SOCK_DGRAM:
                self._sock.sendto(data, self._addr)
            else:
                self._sock.sendall(data)
        except (OSError, ValueError) as exc:
            raise LinkError(f"the NMEA output {self.dest} failed: {exc}") from None

    def close(self) -> None:
        for h in (self._serial, self._sock):
            if h is not None:
                try:
                    h.close()
                except OSError:
                    pass


#: The columns of a CSV message log.
LOG_COLUMNS = ("unix_s", "flight_s", "frame", "fix_type", "lat", "lon", "alt_amsl_m", "horiz_accuracy_m", "sigma_m",
               "hdop", "v_north", "v_east", "satellites", "latency_s")


class MessageLog:
    """Every fix sent, one record each, flushed as it goes: GeoJSON text sequences (``.geojsons``,
    ``.geojsonl``, ``.jsonl``: a Point for a fix, a null geometry for no fix) or CSV (``.csv``).
    Closed with no record in it (bad input found at the first frame), it leaves no file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".geojsons", ".geojsonl", ".jsonl", ".csv"):
            raise LinkError(f"a message log is .geojsons (GeoJSON text sequence) or .csv, got {self.path.name}")
        self.csv = suffix == ".csv"
        self.records = 0
        try:
            self._fh = open(self.path, "w", encoding="utf-8", newline="")
        except OSError as exc:
            raise LinkError(f"cannot write the message log {self.path}: {exc}") from None
        if self.csv:
            self._fh.write(",".join(LOG_COLUMNS) + "\n")

    def write(self, fix: GnssFix, latency_s: float | None = None) -> None:
        row = {**fix.to_dict(), "latency_s": latency_s}
        if self.csv:
            buf = io.StringIO()
            csv.writer(buf, lineterminator="\n").writerow(["" if row[k] is None else row[k] for k in LOG_COLUMNS])
            self._fh.write(buf.getvalue())
        else:
            geom = {"type": "Point", "coordinates": [fix.lon, fix.lat]} if fix.fix else None
            doc = {"type": "Feature", "geometry": geom, "properties": {k: row[k] for k in LOG_COLUMNS}}
            self._fh.write("\x1e" + json.dumps(doc, allow_nan=False) + "\n")
        self._fh.flush()
        self.records += 1

    def close(self) -> None:
        """Close the log; one that holds no message (the run failed before sending any) is removed."""
        self._fh.close()
        if not self.records:
            self.path.unlink(missing_ok=True)


def read_log(path: str | Path) -> list[dict]:
    """A message log's records (their properties, and for GeoJSON its geometry's position)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".csv":
        rows = list(csv.DictReader(io.StringIO(text)))
        return [{k: (None if v == "" else float(v)) for k, v in r.items()} for r in rows]
    # not splitlines(): it splits at the record separator (RS, 0x1e) too
    return [json.loads(line.lstrip("\x1e"))["properties"] for line in text.split("\n") if line.strip()]
