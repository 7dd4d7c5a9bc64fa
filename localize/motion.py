"""Frame-to-frame motion: how far the drone moved between two frames, in ground metres.

Consecutive frames at 1 Hz overlap by most of their area. Each frame is turned north-up by
its heading (the compass less its estimated bias), resampled to one ground sampling distance
and correlated with the previous one by phase correlation (:func:`cv2.phaseCorrelate`); the
shift of the ground between them, in metres east and north, is the drone's motion. Errors
in the heading turn the motion and errors in the altitude scale it: :class:`Motion` carries
both as its covariance. Featureless ground, a frame that shares too little with the previous
one, or a correlation peak that is no peak gives no motion (the filter then coasts on its
velocity).

The two views are also aligned by their rotation (:func:`cv2.findTransformECC`, a Euclidean
warp from the phase correlation's shift, at half resolution): the degrees by which this frame's heading was off
more than the previous frame's (``Motion.rotation_deg``). A compass's noise and the wander
of its bias show there as they happen, to a few hundredths of a degree on the shared pairs,
so the headings, less these rotations summed, keep the first one's error: a gyro from the
imagery, by which :class:`SteadyCompass` steadies the compass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

#: Edge of the correlated views (px) and the share of the frame they span (the largest
#: centred square inside the frame at any heading).
VIEW_PX = 256
VIEW_SHARE = 1 / math.sqrt(2)
#: The phase correlation's peak response below which there is no motion (featureless ground
#: or nothing in common gives about 0.05; 0.3 leaves a margin).
MIN_RESPONSE = 0.3
#: Grey levels (standard deviation) under which a view is featureless.
MIN_CONTRAST = 2.0
#: The largest shift measured, as a share of the view (farther, the views share too little).
MAX_SHIFT = 0.35
#: The largest rotation measured between two views (degrees): more than a compass's noise and
#: the change of its bias between two frames; an alignment that turns further is taken as failed.
MAX_ROTATION_DEG = 10.0
#: The aligned views' correlation (ECC's coefficient) under which their rotation is not taken
#: (consecutive frames of the shared pairs' flights align at 0.91-0.998).
MIN_ALIGNMENT = 0.8
_ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 1e-4)


@dataclass(frozen=True)
class Motion:
    """The drone's motion between two frames: metres east and north (the ground's shift), its
    2x2 covariance (m^2), the correlation's peak response (0-1), and ``rotation_deg``: the
    degrees by which the heading this frame was given was off more than the previous frame's
    (clockwise positive, as headings are; None where the views could not be aligned). The
    shift is measured with the rotation taken off."""

    east_m: float
    north_m: float
    cov_m2: np.ndarray
    response: float
    rotation_deg: float | None = None

    @property
    def vector(self) -> np.ndarray:
        return np.array([self.east_m, self.north_m], np.float64)


@dataclass(frozen=True)
class _View:
    grey: np.ndarray  # (VIEW_PX, VIEW_PX) float32, north-up
    gsd_m: float  # ground metres per view pixel
    frame_gsd_m: float  # ground metres per frame pixel
    turn_deg: float = 0.0  # the correction its heading was given (see MotionEstimator.step)


class MotionEstimator:
    """Measures the motion between each frame and the one before it (:meth:`step`).

    Parameters
    ----------
    shift_sigma_px:
        Standard error of the measured shift in frame pixels (a gimbal's jitter and the
        correlation's own error).
    align:
        Also measure the rotation between the views (``Motion.rotation_deg``) and the shift
        with it taken off.
    """

    def __init__(self, shift_sigma_px: float = 1.5, align: bool = True) -> None:
        self.shift_sigma_px = shift_sigma_px
        self.align = align
        self._window = cv2.createHanningWindow((VIEW_PX, VIEW_PX), cv2.CV_32F)
        self._last: _View | None = None

    def reset(self) -> None:
        self._last = None

    def step(self, image: np.ndarray, heading_deg: float | None, gsd_m: float, heading_sigma_deg: float,
             scale_sigma: float, turn_deg: float = 0.0) -> Motion | None:
        """The motion from the previous frame to ``image`` (RGB uint8), whose top points to
        ``heading_deg`` (None: unknown, no motion) and whose pixels are ``gsd_m`` ground metres;
        the heading is known to ``heading_sigma_deg`` and the scale to the fraction
        ``scale_sigma``. ``turn_deg``: the correction taken off the compass to give
        ``heading_deg``; where it changed since the previous frame, that frame's view is turned
        by the change first, so the two views differ by the compass's own turn between them
        (a calibration that moves by degrees between two frames would else turn one view
        against the other, and phase correlation finds no true peak between turned views).
        None for the first frame and wherever no motion is measured."""
        view = None if heading_deg is None else _north_up(image, heading_deg, gsd_m, turn_deg)
        last, self._last = self._last, view
        if view is None or last is None or min(float(view.grey.std()), float(last.grey.std())) < MIN_CONTRAST:
            return None
        grey = last.grey
        k, turn = last.gsd_m / view.gsd_m, view.turn_deg - last.turn_deg
        if abs(k - 1) > 0.02 or abs(turn) > 1e-3:  # the altitude or the correction changed
            # the last view was turned north-up by (compass - its correction): turning it by the
            # correction's change gives it this frame's (OpenCV's positive angle is counter-clockwise)
            m = cv2.getRotationMatrix2D(((VIEW_PX - 1) / 2, (VIEW_PX - 1) / 2), turn, k if abs(k - 1) > 0.02 else 1.0)
            grey = cv2.warpAffine(grey, m, (VIEW_PX, VIEW_PX), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        (dx, dy), response = cv2.phaseCorrelate(grey, view.grey, self._window)
        if not (math.isfinite(dx) and math.isfinite(dy)) or math.hypot(dx, dy) > MAX_SHIFT * VIEW_PX:
            return None
        # aligned from the correlation's shift even where its peak is low: views turned a few
        # degrees apart correlate poorly, and the alignment is what turns them back
        rotation = _rotation(grey, view.grey, dx, dy) if self.align else None
        if rotation is not None:
            # this frame's view again at the heading less the rotation (a correction of the
            # compass larger by it): the two views then differ by the shift alone, and the next
            # frame is measured against this one as corrected
            view = _north_up(image, heading_deg - rotation, gsd_m, turn_deg + rotation)
            self._last = view
            (dx, dy), response = cv2.phaseCorrelate(grey, view.grey, self._window)
            if not (math.isfinite(dx) and math.isfinite(dy)) or math.hypot(dx, dy) > MAX_SHIFT * VIEW_PX:
                return None
        if response < MIN_RESPONSE:
            return None
        # the ground moved by (dx, dy) view px (x east, y south): the drone moved the other way
        d = np.array([-dx, dy], np.float64) * view.gsd_m
        length = float(np.hypot(*d))
        sigma_shift = self.shift_sigma_px * view.frame_gsd_m
        along = math.hypot(sigma_shift, length * scale_sigma)
        across = math.hypot(sigma_shift, length * math.radians(heading_sigma_deg))
        if length > 0:
            u = d / length
            rot = np.array([[u[0], -u[1]], [u[1], u[0]]])
            cov = rot @ np.diag([along ** 2, across ** 2]) @ rot.T
        else:
            cov = np.eye(2) * sigma_shift ** 2
        return Motion(float(d[0]), float(d[1]), cov, float(response), rotation)


def _rotation(last: np.ndarray, grey: np.ndarray, dx: float, dy: float) -> float | None:
    """The rotation (degrees, clockwise positive) of view ``grey``'s ground against ``last``'s,
    aligned by ECC from the shift (``dx``, ``dy``) view px; None when the alignment fails, turns
    more than MAX_ROTATION_DEG or correlates less than MIN_ALIGNMENT."""
    # at half the views' resolution (a Gaussian pyramid's level: smoothed as ECC wants its input),
    # a third of the cost and the same angle within a hundredth of a degree on the shared flights
    warp = np.array([[1.0, 0.0, dx / 2], [0.0, 1.0, dy / 2]], np.float32)
    try:
        cc, warp = cv2.findTransformECC(cv2.pyrDown(last), cv2.pyrDown(grey), warp, cv2.MOTION_EUCLIDEAN,
                                        _ECC_CRITERIA, None, 1)
    except cv2.error:  # no convergence (featureless or unrelated views)
        return None
    # the warp takes the last view's pixels to this one's; its angle in image axes (y down) is
    # the change of the heading's error (checked against the shared flights' true headings)
    angle = math.degrees(math.atan2(float(warp[1, 0]), float(warp[0, 0])))
    if not math.isfinite(angle) or abs(angle) > MAX_ROTATION_DEG or cc < MIN_ALIGNMENT:
        return None
    return angle


def _north_up(image: np.ndarray, heading_deg: float, gsd_m: float, turn_deg: float = 0.0) -> _View:
    """The centred square of ``image`` that stays inside it at any heading, turned north-up, grey,
    :data:`VIEW_PX` across."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    h, w = grey.shape
    side = min(h, w)
    # resample first (area-averaged), then turn: VIEW_PX is VIEW_SHARE of the resampled frame
    full = max(VIEW_PX, round(VIEW_PX / VIEW_SHARE))
    small = cv2.resize(grey[(h - side) // 2:(h - side) // 2 + side, (w - side) // 2:(w - side) // 2 + side],
                       (full, full), interpolation=cv2.INTER_AREA).astype(np.float32)
    # the frame's top points to the heading: turning it by -heading (counter-clockwise in
    # OpenCV's positive sense is +angle) brings north to the top
    c = (full - 1) / 2
    m = cv2.getRotationMatrix2D((c, c), -heading_deg, 1.0)
    m[:, 2] += (VIEW_PX - full) / 2
    turned = cv2.warpAffine(small, m, (VIEW_PX, VIEW_PX), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return _View(turned, gsd_m * side / full, gsd_m, turn_deg)


class SteadyCompass:
    """A compass's readings steadied by the imagery's rotation between frames (degrees).

    Each reading is taken with an offset (:meth:`read`) that the rotations measured between
    consecutive views (:attr:`Motion.rotation_deg`, the change of the reading's error) take off
    as they come (:meth:`rotated`), so the noise of each reading and the wander of the
    compass's bias leave the steadied reading, whose error is a mean of the errors of the
    readings before it. The offset fades towards the raw reading by one over the readings so
    far (a mean over all of them), or over ``memory_s`` seconds once that is more (a mean over
    about that long: a frame without a measured rotation passes on its reading's noise, which
    the fading bounds).

    Frames must be turned north-up at the steadied reading with the offset as part of the
    correction taken off the compass (``MotionEstimator.step(..., turn_deg=... - offset_deg)``),
    so the last frame's view is turned by the fading first and the rotation measured is the
    compass's own.
    """

    def __init__(self, memory_s: float = 600.0) -> None:
        if not memory_s > 0:
            raise ValueError(f"memory_s must be positive (s), got {memory_s}")
        self.memory_s = memory_s
        self.offset_deg = 0.0
        self.readings = 0

    def read(self, heading_deg: float, dt_s: float) -> float:
        """The steadied reading of the compass's ``heading_deg``, ``dt_s`` seconds after the last."""
        self.readings += 1
        fade = max(1.0 / self.readings, 1.0 - math.exp(-max(dt_s, 0.0) / self.memory_s))
        self.offset_deg *= 1.0 - fade
        return (heading_deg + self.offset_deg) % 360.0

    def rotated(self, rotation_deg: float) -> None:
        """Take off the rotation measured between the last frame's view and this one's."""
        self.offset_deg = (self.offset_deg - rotation_deg + 180.0) % 360.0 - 180.0
