"""Image decoding: tiles (the type sniffed from the bytes, never from the URL's extension), and
the one limit on an image's size that every reader checks from the header before any pixel."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from PIL import Image

from .errors import RasterError
from .files import atomic_write_bytes

_SIGNATURES = (
    (b"\xff\xd8\xff", "jpeg"),
    (b"\x89PNG\r\n\x1a\n", "png"),
    (b"GIF87a", "gif"),
    (b"GIF89a", "gif"),
    (b"II*\x00", "tiff"),
    (b"MM\x00*", "tiff"),
)


#: The most pixels (width x height) any image or map may declare: more is refused from its
#: header, before a pixel is read (a sparse GeoTIFF or a PNG that claims 50000 x 50000 px would
#: otherwise exhaust the memory). ``DUS_MAX_PIXELS`` sets it (the largest paper district,
#: Sheikh Zayed City at zoom 17, is 35 million).
DEFAULT_MAX_PIXELS = 1 << 30


def max_pixels() -> int:
    """The limit in force: ``$DUS_MAX_PIXELS`` if set (a positive whole number), else the default."""
    v = os.environ.get("DUS_MAX_PIXELS")
    try:
        n = int(v) if v else DEFAULT_MAX_PIXELS
    except ValueError:
        raise RasterError(f"DUS_MAX_PIXELS must be a whole number of pixels, got {v!r}") from None
    if n < 1:
        raise RasterError(f"DUS_MAX_PIXELS must be positive, got {n}")
    return n


def check_size(width: int, height: int, what: str) -> None:
    """Refuse an image whose header declares more than :func:`max_pixels` pixels."""
    limit = max_pixels()
    if width * height > limit:
        raise RasterError(f"{what} declares {width} x {height} px ({width * height / 1e6:.0f} Mpx), more than the "
                          f"limit of {limit / 1e6:.0f} Mpx (set DUS_MAX_PIXELS to raise it)")


def image_header_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file from its header alone (nothing decoded), checked against
    :func:`max_pixels`; an unreadable header is a :class:`RasterError`."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the limit is check_size's
            with Image.open(path) as img:
                w, h = img.size
    except Image.DecompressionBombError as exc:
        raise RasterError(f"{path} declares too many pixels to decode safely: {exc}") from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise RasterError(f"cannot read {Path(path).name} as an image: {exc}") from None
    check_size(w, h, str(path))
    return w, h


def sniff(data: bytes) -> str | None:
    """Image type of ``data`` from its magic bytes (``"jpeg"``, ``"png"``, ``"webp"``...), or None."""
    for magic, name in _SIGNATURES:
        if data.startswith(magic):
            return name
    if len(data) >= 12 and data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    return None


def decode_tile(data: bytes, tile_size: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Decode tile bytes to ``(rgb, valid)``.

    Returns
    -------
    rgb : ndarray, uint8, shape (tile_size, tile_size, 3)
    valid : ndarray of bool, same height and width, or None when every pixel is valid
        (only images with an alpha channel can carry invalid pixels).

    Raises
    ------
    RasterError
        If the bytes are not a known image type, or are truncated or corrupt.
    """
    kind = sniff(data)
    if kind is None:
        raise RasterError(f"tile is not an image (first bytes {data[:8]!r})")
    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()  # forces a full decode: a truncated body fails here
            has_alpha = img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info)
            img = img.convert("RGBA" if has_alpha else "RGB")
            if img.size != (tile_size, tile_size):
                img = img.resize((tile_size, tile_size), Image.Resampling.LANCZOS)
            arr = np.asarray(img)
    except (OSError, SyntaxError, ValueError) as exc:
        raise RasterError(f"corrupt or truncated {kind} tile: {exc}") from exc
    if has_alpha:
        return np.ascontiguousarray(arr[..., :3]), arr[..., 3] > 0
    return arr, None


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """Encode an (H, W, 3) uint8 array as JPEG bytes."""
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def encode_png(rgb: np.ndarray) -> bytes:
    """Encode an (H, W, 3|4) uint8 array as PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG")
    return buf.getvalue()


def pyplot():
    """``matplotlib.pyplot`` for writing figures without a screen: on the Agg backend, unless a
    notebook's inline backend is in use (it too draws without a screen, and shows the figures)."""
    import matplotlib

    if "inline" not in matplotlib.get_backend():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3|4) uint8 RGB array as a PNG file, atomically."""
    atomic_write_bytes(path, encode_png(rgb))
