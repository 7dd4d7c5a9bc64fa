"""Colours (RGB) of the synthetic city.

Every district draws its roofs from the same palette with overlapping weights,
so colour alone says little about the district.
"""

from __future__ import annotations

import numpy as np

ROOFS = np.array(
    [
        [198, 192, 180], [190, 172, 146], [208, 188, 158], [152, 150, 146], [116, 112, 106],
        [156, 126, 100], [172, 112, 88], [226, 222, 212], [170, 160, 140], [135, 128, 118],
    ],
    float,
)
STYLE_ROOF_WEIGHTS = {
    "grid": [3, 3, 2, 3, 1, 1, 0.5, 2, 3, 2],
    "radial": [3, 3, 3, 2, 1, 1, 1, 2, 3, 1],
    "compounds": [3, 3, 3, 1, 1, 1, 2, 3, 2, 1],
    "historic": [2, 3, 2, 2, 2, 3, 1, 1, 3, 3],
    "informal": [2, 3, 2, 3, 2, 3, 2, 1, 3, 3],
    "alleys": [2, 3, 2, 3, 2, 3, 1, 1, 3, 3],
    "rows": [3, 3, 3, 2, 1, 1, 1, 3, 3, 1],
}
GROUND = {
    "grid": (158, 148, 132), "radial": (160, 150, 134), "compounds": (196, 176, 142),
    "historic": (150, 138, 120), "informal": (168, 150, 124), "alleys": (150, 140, 120),
    "rows": (184, 168, 140),
}
ASPHALT = (92, 92, 96)
DIRT_ROAD = (150, 138, 118)
GREEN = (84, 112, 64)
FIELD = (100, 128, 70)
SAND = (206, 184, 148)
POOL = (70, 150, 190)
DESERT = (200, 180, 146)
