"""A camera that is not straight down: the homography of its pose, and its frame warped to a nadir view.

Camera coordinates: x to the frame's right, y to its bottom, z along the optical axis; pixel
coordinates are centred on the frame (the centre of a ``size`` px frame is ``(size - 1) / 2``).
A camera *pitched* by ``pitch_deg`` looks that far from nadir towards the frame's top (the
direction of flight of a forward-tilted gimbal); *rolled* by ``roll_deg``, towards the frame's
right. DJI's gimbal pitch is -90 straight down, so its pitch here is ``gb_pitch + 90``.

The nadir view of a frame is what a camera at the same place, looking straight down with the
same heading and field of view, would have seen of the ground the frame shows: a pure rotation
of the rays, so it needs neither the altitude nor the ground (flat ground is assumed only for
where the frame's centre lands). Ground the tilted camera did not see is filled with the frame's
mean colour.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .errors import OffNadir

#: Frames further off nadir than this (degrees) are refused: their far side is seen at a
#: grazing angle, blurred and foreshortened, and flat ground no longer holds.
MAX_OFF_NADIR_DEG = 30.0


def rotation(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The tilted camera's axes in the nadir camera's coordinates (3 x 3): roll, then pitch."""
    t, r = math.radians(pitch_deg), math.radians(roll_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    ry = np.array([[math.cos(r), 0, math.sin(r)], [0, 1, 0], [-math.sin(r), 0, math.cos(r)]])
    return rx @ ry


def off_nadir_deg(pitch_deg: float, roll_deg: float) -> float:
    """The optical axis's angle from straight down (degrees)."""
    return math.degrees(math.acos(min(1.0, math.cos(math.radians(pitch_deg)) * math.cos(math.radians(roll_deg)))))


def focal_px(size_px: int, fov_deg: float) -> float:
    """The focal length (px) of a frame ``size_px`` wide with a horizontal field of view ``fov_deg``."""
    return (size_px / 2) / math.tan(math.radians(fov_deg) / 2)


def to_nadir(size_px: int, fov_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The homography (3 x 3) from the tilted frame's pixels (column, row, 1) to the nadir view's."""
    f, c = focal_px(size_px, fov_deg), (size_px - 1) / 2
    k = np.diag([f, f, 1.0])
    centre = np.array([[1, 0, -c], [0, 1, -c], [0, 0, 1.0]])
    return np.linalg.inv(centre) @ k @ rotation(pitch_deg, roll_deg) @ np.linalg.inv(k) @ centre


def ground_homography(size_px: int, fov_deg: float, altitude_m: float, heading_deg: float,
                      pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """The homography (3 x 3) from a frame's pixels (column, row, 1) to the flat ground's metres
    (east, north, 1) from the point under the camera, for a frame whose top points to
    ``heading_deg`` (clockwise from north), ``altitude_m`` above the ground."""
    g = altitude_m / focal_px(size_px, fov_deg)  # the nadir view's ground metres per pixel
    h, c = math.radians(heading_deg), (size_px - 1) / 2
    nadir = np.array([[g * math.cos(h), -g * math.sin(h), 0], [-g * math.sin(h), -g * math.cos(h), 0], [0, 0, 1]])
    centre = np.array([[1, 0, -c], [0, 1, -c], [0, 0, 1.0]])
    return nadir @ centre @ to_nadir(size_px, fov_deg, pitch_deg, roll_deg)


def check_off_nadir(pitch_deg: float, roll_deg: float, limit_deg: float = MAX_OFF_NADIR_DEG) -> float:
    """The angle off nadir (degrees), or :class:`OffNadir` beyond ``limit_deg``."""
    angle = off_nadir_deg(pitch_deg, roll_deg)
    if angle > limit_deg:
        raise OffNadir(f"the camera looks {angle:.0f} degrees off nadir (pitch {pitch_deg:.0f}, roll {roll_deg:.0f}); "
                       f"frames more than {limit_deg:.0f} degrees off are not searched: point the gimbal down")
    return angle


def nadir_view(image: np.ndarray, fov_deg: float, pitch_deg: float, roll_deg: float,
               limit_deg: float = MAX_OFF_NADIR_DEG) -> np.ndarray:
    """A square frame (H, W, 3) uint8 as a nadir camera would have seen it (see the module's
    docstring); the frame itself when it is less than 0.05 degrees off; :class:`OffNadir` past
    ``limit_deg``."""
    if check_off_nadir(pitch_deg, roll_deg, limit_deg) < 0.05:
        return image
    s = image.shape[1]
    fill = tuple(float(v) for v in image.reshape(-1, image.shape[2]).mean(0))
    return cv2.warpPerspective(image, to_nadir(s, fov_deg, pitch_deg, roll_deg), (s, image.shape[0]),
                               flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
