"""Plausible ranges of the physical quantities users give, from one table, with their units.

Every stage checks what it is given against :data:`RANGES` (:func:`check_quantity`), so an
absurd value (``--speed 1e308``, ``--altitude 1e-300``, a GSD of 1e300 m in a camera table) is
one typed error naming the quantity, its unit and its range, wherever it comes in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import InvalidParameter


@dataclass(frozen=True)
class Range:
    """A quantity's plausible values: [low, high] (or (low, high] when ``low_open``) in ``unit``."""

    label: str
    low: float
    high: float
    unit: str
    low_open: bool = False

    def check(self, value: float, where: str = "", error: type[Exception] = InvalidParameter) -> float:
        v = float(value)
        ok = math.isfinite(v) and (self.low < v if self.low_open else self.low <= v) and v <= self.high
        if not ok:
            lo = "(" if self.low_open else "["
            raise error(f"{where}{self.label} must lie in {lo}{self.low:g}, {self.high:g}] {self.unit}, "
                        f"got {value}")
        return v


#: The table: a drone's height above the ground, its ground speed, the camera's frame rate, field
#: of view and tilt off nadir, the ground sampling distance of any image or map, and the ground
#: size of a feature store's windows.
RANGES = {
    "altitude_m": Range("altitude", 1.0, 20_000.0, "m"),
    "speed_mps": Range("speed", 0.0, 300.0, "m/s", low_open=True),
    "rate_hz": Range("frame rate", 0.001, 120.0, "Hz"),
    "fov_deg": Range("field of view", 1.0, 170.0, "degrees"),
    "tilt_deg": Range("tilt", 0.0, 45.0, "degrees"),
    "gsd_m": Range("ground sampling distance", 0.001, 1000.0, "m per pixel"),
    "window_m": Range("store window", 20.0, 5000.0, "m on the ground"),
}


def check_quantity(name: str, value: float, where: str = "", error: type[Exception] = InvalidParameter) -> float:
    """``value`` as a float if it lies in the range of quantity ``name`` (a key of :data:`RANGES`),
    else ``error`` (a stage's own typed error; :class:`~geotiles.errors.InvalidParameter` by
    default) naming the quantity, its range and unit; ``where`` prefixes the message."""
    return RANGES[name].check(value, where, error)
