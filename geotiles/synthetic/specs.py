"""The city's districts: styles, real centres and sizes (the paper's Table 1)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import mercantile

from ..errors import ProviderError
from ..tilemath import LngLatBbox, mercator_m_per_px

#: The synthetic cities this project renders: ``synthetic7``, the seven districts at their real
#: places (kilometres apart, as the paper's are); ``adjoining7``, the same seven packed edge to
#: edge (three to a row, west to east, from the north), so flights cross district boundaries.
CITIES = ("synthetic7", "adjoining7")
#: Where the adjoining city's grid is centred (lon, lat) and how many districts make a row.
ADJOINING_CENTRE = (31.30, 30.06)
ADJOINING_COLUMNS = 3
#: Default district edge for the built-in demo, in pixels at zoom 17.
DEMO_SIZE_PX = 1024
#: The smallest district edge the city renders, in pixels at zoom 17.
MIN_SIZE_PX = 256
#: Districts are sized in pixels at this zoom, as the paper's Table 1 is.
SPEC_ZOOM = 17


@dataclass(frozen=True)
class DistrictSpec:
    """A district of the city: its style, real centre (degrees) and size in zoom-17 pixels."""

    slug: str
    name: str
    style: str
    lon: float
    lat: float
    width_px: int
    height_px: int

    def resized(self, width_px: int, height_px: int) -> DistrictSpec:
        """The same district with another size, centre unchanged."""
        return replace(self, width_px=width_px, height_px=height_px)

    @property
    def bbox(self) -> LngLatBbox:
        """Lon/lat bounds, from the centre and the size in Web Mercator pixels at zoom 17."""
        cx, cy = mercantile.xy(self.lon, self.lat)
        half_w = 0.5 * self.width_px * mercator_m_per_px(SPEC_ZOOM)
        half_h = 0.5 * self.height_px * mercator_m_per_px(SPEC_ZOOM)
        w, s = mercantile.lnglat(cx - half_w, cy - half_h)
        e, n = mercantile.lnglat(cx + half_w, cy + half_h)
        return LngLatBbox(w, s, e, n)


#: The paper's seven districts at their real places, at the sizes of its Table 1 (zoom 17,
#: width x height in pixels as the paper prints them). The table's metre column is those
#: pixels times 1.19 m (Web Mercator metres), except Fatimid Cairo's 1945 m, a misprint.
CAIRO7: tuple[DistrictSpec, ...] = (
    DistrictSpec("sheikh-zayed", "Sheikh Zayed City", "compounds", 30.985, 30.045, 4413, 7917),
    DistrictSpec("nasr-city", "Nasr City", "grid", 31.345, 30.058, 3328, 4096),
    DistrictSpec("heliopolis", "Heliopolis", "radial", 31.325, 30.095, 3328, 2304),
    DistrictSpec("fatimid-cairo", "Fatimid Cairo", "historic", 31.262, 30.048, 1024, 1280),
    DistrictSpec("manshiet-naser", "Manshiet Naser", "informal", 31.287, 30.029, 1792, 1792),
    DistrictSpec("al-khsus", "Al-Khsus", "alleys", 31.312, 30.160, 2819, 2048),
    DistrictSpec("fifth-settlement", "5th Settlement", "rows", 31.440, 30.010, 4096, 4352),
)


def city_districts(city: str = "synthetic7", size_px: int | None = DEMO_SIZE_PX) -> list[DistrictSpec]:
    """The districts of ``city``: square ``size_px`` districts, or the Table 1 sizes if None."""
    if city not in CITIES:
        raise ProviderError(f"unknown synthetic city {city!r} (known: {', '.join(CITIES)})")
    specs = list(CAIRO7) if size_px is None else [d.resized(size_px, size_px) for d in CAIRO7]
    if city == "adjoining7":
        specs = _adjoining(specs)
    return specs


def _adjoining(specs: list[DistrictSpec]) -> list[DistrictSpec]:
    """The districts packed edge to edge on a grid (columns as wide as their widest district,
    rows as tall as their tallest), centred on :data:`ADJOINING_CENTRE`."""
    n = ADJOINING_COLUMNS
    rows = [specs[i:i + n] for i in range(0, len(specs), n)]
    col_w = [max(r[j].width_px for r in rows if j < len(r)) for j in range(n)]
    row_h = [max(d.height_px for d in r) for r in rows]
    step = mercator_m_per_px(SPEC_ZOOM)
    cx, cy = mercantile.xy(*ADJOINING_CENTRE)
    left, top = cx - step * sum(col_w) / 2, cy + step * sum(row_h) / 2
    out = []
    for i, r in enumerate(rows):
        for j, d in enumerate(r):
            x = left + step * (sum(col_w[:j]) + d.width_px / 2)
            y = top - step * (sum(row_h[:i]) + d.height_px / 2)
            lon, lat = mercantile.lnglat(x, y)
            out.append(replace(d, lon=lon, lat=lat))
    return out
