"""A deterministic synthetic city: seven district styles like the paper's Cairo districts.

Each district is a vector scene (roads, blocks, buildings with heights, parks, bare
land, domes, trees) in ground metres, placed at its cairo7 location and rendered on
demand as XYZ tiles at any zoom, in two roles that differ as two providers do.

Modules: :mod:`.specs` (the districts and their sizes), :mod:`.palette` (colours),
:mod:`.scene` (primitives and the builder), :mod:`.styles` (the seven styles and the
scene generator), :mod:`.render` (a scene into pixels, per role), :mod:`.city` (the
whole city as tiles, and its provider spec).
"""

from __future__ import annotations

from .city import SPEC_PREFIX, SyntheticCity, parse_spec, synthetic_source
from .render import LOOKS, ROLES, DistrictRenderer, RoleLook
from .scene import Scene
from .specs import (
    CAIRO7,
    CITIES,
    DEMO_SIZE_PX,
    MIN_SIZE_PX,
    DistrictSpec,
    city_districts,
)
from .styles import STYLES, generate_scene

__all__ = [
    "CAIRO7", "CITIES", "DEMO_SIZE_PX", "MIN_SIZE_PX", "LOOKS", "ROLES", "SPEC_PREFIX", "STYLES", "DistrictRenderer",
    "DistrictSpec", "RoleLook", "Scene", "SyntheticCity", "city_districts", "generate_scene", "parse_spec",
    "synthetic_source",
]
