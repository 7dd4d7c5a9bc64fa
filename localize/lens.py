"""Lens distortion: a camera's calibration as OpenCV writes it, frames undistorted with it.

A :class:`Calibration` is a camera matrix (``fx, fy, cx, cy`` in pixels) and OpenCV's
distortion coefficients ``(k1, k2, p1, p2[, k3])`` for frames of one size. :func:`read_calibration`
reads the YAML or XML file OpenCV's ``FileStorage`` writes (the calibration sample's keys:
``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``);
:func:`undistort` resamples a frame to the ideal pinhole camera of the same matrix, so its
horizontal field of view is ``2 atan(width / 2 fx)`` (:meth:`Calibration.fov_deg`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import FootageError
from .perspective import focal_px


@dataclass(frozen=True)
class Calibration:
    """A camera's intrinsics (3 x 3, pixels), distortion coefficients and frame size (px)."""

    matrix: tuple[tuple[float, float, float], ...]
    distortion: tuple[float, ...]
    width: int
    height: int

    @classmethod
    def pinhole(cls, width: int, height: int, fov_deg: float, distortion=(0.0, 0.0, 0.0, 0.0, 0.0)) -> Calibration:
        """The centred camera of a horizontal field of view, with the given distortion."""
        f, c = focal_px(width, fov_deg), ((width - 1) / 2, (height - 1) / 2)
        k = ((f, 0.0, c[0]), (0.0, f, c[1]), (0.0, 0.0, 1.0))
        return cls(k, tuple(float(v) for v in distortion), width, height)

    @property
    def k(self) -> np.ndarray:
        return np.array(self.matrix, np.float64)

    @property
    def d(self) -> np.ndarray:
        return np.array(self.distortion, np.float64)

    def fov_deg(self) -> float:
        """The undistorted frame's horizontal field of view (degrees)."""
        return math.degrees(2 * math.atan(self.width / (2 * self.matrix[0][0])))


def read_calibration(path: str | Path) -> Calibration:
    """A calibration file as OpenCV's ``FileStorage`` writes it (YAML or XML); :class:`FootageError`
    for one that cannot be read or lacks a 3 x 3 camera matrix."""
    path = Path(path)
    if not path.is_file():
        raise FootageError(f"no calibration file at {path}")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise FootageError(f"{path} is not an OpenCV calibration file: {str(exc).splitlines()[0][:120]}") from None
    try:
        if not fs.isOpened():
            raise FootageError(f"{path} is not an OpenCV calibration file (YAML or XML from cv2.FileStorage)")
        k = fs.getNode("camera_matrix").mat()
        d = fs.getNode("distortion_coefficients").mat()
        w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
    finally:
        fs.release()
    if k is None or k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0:
        raise FootageError(f"{path} has no 3 x 3 camera_matrix with a positive focal length")
    d = np.zeros(5) if d is None else d.ravel()
    if len(d) not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
        raise FootageError(f"{path}: distortion_coefficients must hold 4, 5, 8, 12 or 14 numbers")
    if not (w > 0 and h > 0):
        raise FootageError(f"{path} says no image_width and image_height")
    return Calibration(tuple(tuple(float(v) for v in row) for row in k), tuple(float(v) for v in d), int(w), int(h))


def write_calibration(path: str | Path, cal: Calibration) -> None:
    """Write a calibration as OpenCV's ``FileStorage`` YAML (the keys :func:`read_calibration` reads)."""
    from geotiles.files import atomic_output

    with atomic_output(path, suffix=".yaml") as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", cal.width)
        fs.write("image_height", cal.height)
        fs.write("camera_matrix", cal.k)
        fs.write("distortion_coefficients", cal.d.reshape(-1, 1))
        fs.release()


def _check_size(image: np.ndarray, cal: Calibration) -> None:
    if image.shape[1] != cal.width or image.shape[0] != cal.height:
        raise FootageError(f"the calibration is for {cal.width} x {cal.height} px frames, this one is "
                           f"{image.shape[1]} x {image.shape[0]}")


def undistort(image: np.ndarray, cal: Calibration) -> np.ndarray:
    """The frame as the ideal pinhole camera of the same matrix sees it."""
    _check_size(image, cal)
    return cv2.undistort(image, cal.k, cal.d)


def distort(image: np.ndarray, cal: Calibration) -> np.ndarray:
    """The ideal frame as the calibrated (distorting) lens records it: the inverse of :func:`undistort`,
    for rendering frames through a lens."""
    _check_size(image, cal)
    cols, rows = np.meshgrid(np.arange(cal.width, dtype=np.float64), np.arange(cal.height, dtype=np.float64))
    pts = np.stack([cols.ravel(), rows.ravel()], 1).reshape(-1, 1, 2)
    # each recorded pixel sees the ray of the ideal pixel undistortPoints maps it to
    ideal = cv2.undistortPoints(pts, cal.k, cal.d, P=cal.k).reshape(cal.height, cal.width, 2).astype(np.float32)
    return cv2.remap(image, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
