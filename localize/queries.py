"""Query images: what the drone's camera saw, what the drone knew when it took it, and the truth if known.

A query is an RGB image (PNG, JPEG, or GeoTIFF) with a ground sampling distance in
metres per pixel and, perhaps, a heading. What is known of each image is a
:class:`CameraReading`: from the image's own metadata (:func:`image_metadata`: EXIF
focal length, DJI-style XMP yaw and relative altitude), from a CSV of many images
(:func:`read_camera_table`), and from the command line, each overriding the one before
(:meth:`CameraReading.merged`). A georeferenced GeoTIFF also gives its GSD and the true
position that errors are measured against.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from geotiles.errors import first_line
from geotiles.maps import Georef
from geotiles.quantities import check_quantity

from .errors import QueryError

#: 35 mm film's diagonal: a "35 mm equivalent" focal length is matched on the diagonal.
FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)


def gsd_from_camera(altitude_m: float, fov_deg: float, width_px: int) -> float:
    """Ground metres per pixel of a nadir camera: footprint 2 h tan(fov / 2) over the image width."""
    if not altitude_m > 0 or not 0 < fov_deg < 180:
        raise QueryError(f"altitude must be > 0 m and field of view in (0, 180) degrees, got {altitude_m}, {fov_deg}")
    return 2 * altitude_m * math.tan(math.radians(fov_deg) / 2) / width_px


def film_width_mm(width_px: int, height_px: int) -> float:
    """The width (mm) of a frame of this shape on 35 mm film, matched on the diagonal: what a
    "35 mm equivalent" focal length is relative to, for any aspect ratio."""
    return FILM_DIAGONAL_MM * width_px / math.hypot(width_px, height_px)


def fov_from_focal_35mm(focal_35mm: float, width_px: int, height_px: int) -> float:
    """Horizontal field of view (degrees) from a 35 mm equivalent focal length (matched on the
    diagonal, so it holds for any aspect ratio)."""
    return math.degrees(2 * math.atan(film_width_mm(width_px, height_px) / (2 * focal_35mm)))


def focal_35mm_from_fov(fov_deg: float, width_px: int, height_px: int) -> float:
    """The 35 mm equivalent focal length (mm) of a horizontal field of view (degrees): the inverse
    of :func:`fov_from_focal_35mm`."""
    return film_width_mm(width_px, height_px) / (2 * math.tan(math.radians(fov_deg) / 2))


@dataclass(frozen=True)
class CameraReading:
    """What a drone knows of one image (any of it may be missing): where the image's top points
    (degrees clockwise from north), its height above the ground (m), its horizontal field of view
    (degrees), or its ground sampling distance directly (m per pixel)."""

    heading_deg: float | None = None
    altitude_m: float | None = None
    fov_deg: float | None = None
    gsd_m: float | None = None

    def merged(self, over: CameraReading) -> CameraReading:
        """This reading with every value ``over`` has replacing its own."""
        return replace(self, **{f.name: getattr(over, f.name) for f in fields(over)
                                if getattr(over, f.name) is not None})

    def check(self, source: str) -> CameraReading:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None and not math.isfinite(v):
                raise QueryError(f"{source}: {f.name} must be a finite number, got {v}")
        for name in ("altitude_m", "fov_deg", "gsd_m"):
            if getattr(self, name) is not None:
                check_quantity(name, getattr(self, name), f"{source}: ", QueryError)
        return self


_XMP_TAG = re.compile(rb'drone-dji:(\w+)\s*=\s*"([^"]*)"|<drone-dji:(\w+)>([^<]*)</drone-dji:\w+>')


def dji_xmp(path: str | Path) -> dict[str, str]:
    """An image's DJI-style XMP fields (``drone-dji:NAME``, as attributes or elements): {NAME: text}."""
    path = Path(path)
    try:
        head = path.read_bytes()[:1 << 20]  # XMP and EXIF live in the first segments
    except OSError as exc:
        raise QueryError(f"cannot read {path}: {exc}") from exc
    xmp: dict[str, str] = {}
    for m in _XMP_TAG.finditer(head):
        key, value = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        xmp[key.decode(errors="replace")] = value.decode(errors="replace").strip()
    return xmp


def image_metadata(path: str | Path) -> CameraReading:
    """The camera reading an image's own metadata holds: heading from DJI-style XMP
    (``drone-dji:GimbalYawDegree``, else ``FlightYawDegree``), height above take-off from
    ``drone-dji:RelativeAltitude``, and the field of view from the EXIF 35 mm equivalent focal
    length (or focal length and focal-plane resolution). GPS altitude is above sea level, not the
    ground, so it is not used."""
    path = Path(path)
    xmp = dji_xmp(path)

    def number(key: str) -> float | None:
        try:
            return float(xmp[key]) if key in xmp else None
        except ValueError:
            return None

    heading_deg = number("GimbalYawDegree")
    heading_deg = heading_deg if heading_deg is not None else number("FlightYawDegree")
    altitude = number("RelativeAltitude")
    fov = _exif_fov(path)
    return CameraReading(heading_deg=None if heading_deg is None else heading_deg % 360.0,
                         altitude_m=altitude if altitude is not None and altitude > 0 else None, fov_deg=fov)


def _exif_fov(path: Path) -> float | None:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            exif = img.getexif().get_ifd(0x8769)  # the Exif sub-IFD
            w, h = img.size
    except (OSError, UnidentifiedImageError, ValueError, Image.DecompressionBombError):
        return None  # an image too large to trust is refused when it is read (read_image)
    f35 = exif.get(0xA405)  # FocalLengthIn35mmFilm
    if f35:
        return fov_from_focal_35mm(float(f35), w, h)
    focal, xres, unit = exif.get(0x920A), exif.get(0xA20E), exif.get(0xA210)  # focal length, focal-plane px/unit
    if focal and xres and unit in (2, 3, 4):
        mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0}[unit]
        sensor_w = w / float(xres) * mm_per_unit
        return math.degrees(2 * math.atan(sensor_w / (2 * float(focal))))
    return None


#: Columns a camera table may hold (besides ``image``), and the reading each fills.
TABLE_COLUMNS = {"heading": "heading_deg", "altitude": "altitude_m", "fov": "fov_deg", "gsd": "gsd_m"}


def read_camera_table(path: str | Path) -> dict[Path, CameraReading]:
    """A CSV of camera readings, one row per image: an ``image`` column (relative to the CSV's
    folder, or absolute) and any of ``heading``, ``altitude``, ``fov``, ``gsd``; empty cells
    are unknown."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:  # a byte-order mark is not part of a name
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise QueryError(f"cannot read camera table {path}: {exc}") from exc
    if not rows or "image" not in rows[0]:
        raise QueryError(f"{path}: a camera table needs an 'image' column and one row per image")
    out: dict[Path, CameraReading] = {}
    for n, row in enumerate(rows, start=2):
        values = {}
        for col, attr in TABLE_COLUMNS.items():
            cell = (row.get(col) or "").strip()
            if cell:
                try:
                    values[attr] = float(cell)
                except ValueError:
                    raise QueryError(f"{path} line {n}: {col} is not a number: {cell!r}") from None
        name = (row.get("image") or "").strip()
        if not name:
            raise QueryError(f"{path} line {n}: no image named (its image cell is empty)")
        image = Path(name)
        image = image if image.is_absolute() else path.parent / image
        if image in out:
            raise QueryError(f"{path} line {n}: {image.name} has a row already: give each image one row")
        out[image] = CameraReading(**values).check(f"{path} line {n}")
    return out


@dataclass
class QueryImage:
    """An image to localize: RGB (H, W, 3) uint8, its ground metres per pixel, what is known of
    its heading, and, for a georeferenced image, where its pixels lie (the truth)."""

    rgb: np.ndarray
    gsd_m: float
    name: str = ""
    georef: Georef | None = None
    heading_deg: float | None = None

    @property
    def georeferenced(self) -> bool:
        return self.georef is not None

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])

    def lonlat(self, col: float, row: float) -> tuple[float, float]:
        """(lon, lat) of an image pixel position (georeferenced images only)."""
        if self.georef is None:
            raise QueryError(f"{self.name or 'the query'} is not georeferenced: it has no true position")
        lon, lat = self.georef.lonlat(col, row)
        return float(lon), float(lat)

    def centre_lonlat(self) -> tuple[float, float]:
        h, w = self.shape
        return self.lonlat(w / 2, h / 2)

    def centred_upper_left_lonlat(self, side_m: float) -> tuple[float, float]:
        """(lon, lat) of the upper-left corner of the centred square of ``side_m`` ground metres
        (the part of a north-up image a store's window covers)."""
        h, w = self.shape
        crop = side_m / self.gsd_m
        return self.lonlat((w - crop) / 2, (h - crop) / 2)


def read_image(path: str | Path) -> np.ndarray:
    """An image file (PNG, JPEG, TIFF...) as RGB (H, W, 3) uint8."""
    import cv2

    from geotiles.errors import RasterError
    from geotiles.imaging import image_header_size

    try:
        image_header_size(path)  # the size from the header first: no decode of a declared 50000 x 50000 px
    except RasterError as exc:
        raise QueryError(first_line(exc)) from None
    # bytes, then decode: OpenCV's file functions take names as str, which a non-UTF-8 name is not
    try:
        data = np.fromfile(Path(path), np.uint8)
    except OSError as exc:
        raise QueryError(f"cannot read image {path!s}: {first_line(exc)}") from None
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if len(data) else None
    if bgr is None:
        raise QueryError(f"cannot read image {path!s}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_query(path: str | Path, camera: CameraReading | None = None) -> QueryImage:
    """Read a query image. Its GSD is the reading's ``gsd_m``, else a georeferenced GeoTIFF's
    own, else from the reading's altitude and field of view; its heading is the reading's."""
    from geotiles.errors import RasterError
    from geotiles.maps import DistrictMap

    path = Path(path)
    cam = (camera or CameraReading()).check(str(path))
    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            with DistrictMap(path) as m:
                rgb, _ = m.read()
                return QueryImage(np.ascontiguousarray(rgb.transpose(1, 2, 0)), cam.gsd_m or m.gsd_m, str(path),
                                  m.georef, cam.heading_deg)
        except RasterError as exc:
            if "no georeferencing" not in str(exc):
                raise QueryError(f"cannot read {path}: {exc}") from exc
    rgb = read_image(path)
    gsd_m = cam.gsd_m
    if gsd_m is None and cam.altitude_m is not None and cam.fov_deg is not None:
        gsd_m = gsd_from_camera(cam.altitude_m, cam.fov_deg, rgb.shape[1])
    if gsd_m is None:
        raise QueryError(f"{path}: give --gsd M, or --altitude M with --fov DEG, or a camera table "
                         "(the image is not georeferenced and its metadata do not say)")
    return QueryImage(rgb, float(gsd_m), str(path), heading_deg=cam.heading_deg)
