"""The whole synthetic city in one role: tiles at any zoom, and its provider spec.

``synthetic:CITY/ROLE[@SIZE|@full]`` names one rendering as a provider (see
:func:`geotiles.resolve_provider`): ``synthetic:synthetic7/query@768`` is the query
rendering of seven 768 px districts; ``@full`` uses the paper's Table 1 sizes.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import mercantile
import numpy as np

from ..errors import ProviderError
from ..imaging import encode_jpeg
from .render import ROLES, DistrictRenderer
from .specs import CITIES, DEMO_SIZE_PX, MIN_SIZE_PX, city_districts

SPEC_PREFIX = "synthetic:"


class SyntheticCity:
    """The whole city in one role: tiles at any zoom, None where no district is."""

    def __init__(self, city: str = "synthetic7", role: str = "reference", size_px: int | None = DEMO_SIZE_PX,
                 seed: int = 0, tile_size: int = 256) -> None:
        self.districts = city_districts(city, size_px)
        self.role, self.tile_size = role, tile_size
        self.renderers = [DistrictRenderer(d, role, seed) for d in self.districts]
        self._lock = threading.Lock()

    def tile_rgb(self, tile: mercantile.Tile) -> np.ndarray | None:
        """Render one tile as (256, 256, 3) uint8, or None outside every district."""
        b = mercantile.xy_bounds(tile)
        hits = [r for r in self.renderers if r.intersects(b.left, b.bottom, b.right, b.top)]
        if not hits:
            return None
        ts, m = self.tile_size, DistrictRenderer.MARGIN
        step = (b.right - b.left) / ts  # Web Mercator metres per pixel
        with self._lock:  # scenes are built once, on first use
            for r in hits:
                r.scene  # noqa: B018
        big = None
        for r in hits:
            img = r.render(b.left - m * step, b.top + m * step, step, ts + 2 * m, ts + 2 * m)
            if big is None:
                big = img
            else:  # where districts are near, the nearer district's pixels win
                inside = self._inside_mask(r, b.left - m * step, b.top + m * step, step, ts + 2 * m)
                big[inside] = img[inside]
        out = hits[0].finish(big, step)
        return out[m:m + ts, m:m + ts]

    @staticmethod
    def _inside_mask(r: DistrictRenderer, left: float, top: float, step: float, n: int) -> np.ndarray:
        xs = left + (np.arange(n) + 0.5) * step
        ys = top - (np.arange(n) + 0.5) * step
        return ((ys[:, None] >= r.y0) & (ys[:, None] <= r.y1)) & ((xs[None, :] >= r.x0) & (xs[None, :] <= r.x1))

    def tile_bytes(self, tile: mercantile.Tile) -> bytes | None:
        """The tile as JPEG bytes (the role's quality), or None outside the city: a tile source."""
        rgb = self.tile_rgb(tile)
        return None if rgb is None else encode_jpeg(rgb, self.renderers[0].look.jpeg_quality)


def parse_spec(spec: str) -> tuple[str, str, int | None]:
    """``synthetic:CITY/ROLE[@SIZE|@full]`` -> (city, role, size_px or None for the Table 1 sizes)."""
    body = spec[len(SPEC_PREFIX):] if spec.startswith(SPEC_PREFIX) else spec
    size: int | None = DEMO_SIZE_PX
    if "@" in body:
        body, _, s = body.partition("@")
        if s == "full":
            size = None
        elif s.isdigit() and int(s) >= MIN_SIZE_PX:
            size = int(s)
        else:
            raise ProviderError(f"bad synthetic size {s!r} in {spec!r}: an integer >= {MIN_SIZE_PX} or 'full'")
    city, _, role = body.partition("/")
    if city not in CITIES or role not in ROLES:
        raise ProviderError(f"bad synthetic provider {spec!r}: use {SPEC_PREFIX}CITY/ROLE with CITY one of "
                            f"{', '.join(CITIES)} and ROLE one of {', '.join(ROLES)}")
    return city, role, size


def synthetic_source(spec: str) -> Callable[[mercantile.Tile], bytes | None]:
    """The tile source (tile -> JPEG bytes) of ``synthetic:CITY/ROLE[@SIZE]``."""
    city, role, size = parse_spec(spec)
    return SyntheticCity(city, role, size).tile_bytes
