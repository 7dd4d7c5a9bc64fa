"""Catalog presets: the paper's seven Cairo districts, and the same seven as a synthetic city."""

from __future__ import annotations

from dataclasses import dataclass

from geotiles.synthetic import CAIRO7, DEMO_SIZE_PX, ROLES, SPEC_PREFIX, city_districts

from .errors import UnknownPreset


@dataclass(frozen=True)
class DistrictTemplate:
    """What a preset says of one district."""

    slug: str
    name: str
    bbox: tuple[float, float, float, float]  # west, south, east, north (degrees)
    providers: dict[str, str]
    zoom: int
    style: str | None = None
    size_px: tuple[int, int] | None = None


PRESETS = ("cairo7", "synthetic7", "adjoining7")
#: What a district's providers stand for: ``reference`` is the map the drone carries,
#: ``query`` stands in for drone footage (the synthetic city renders the same two).
__all__ = ["PRESETS", "ROLES", "DistrictTemplate", "preset_districts"]


def preset_districts(
    preset: str, full: bool = False, size_px: int | None = None, providers: dict[str, str] | None = None
) -> list[DistrictTemplate]:
    """The districts of a preset.

    ``cairo7``: the real districts at Table 1 sizes (zoom 17), Google as reference, Bing as query.
    ``synthetic7``: the synthetic city at the same places (``adjoining7``: packed edge to edge); ``size_px`` (default the demo size) or,
    with ``full``, Table 1 sizes. ``providers`` overrides the role -> provider map (the demo points
    it at its loopback servers).
    """
    if preset == "cairo7":
        specs, prov = list(CAIRO7), {"reference": "google", "query": "bing"}
    elif preset in ("synthetic7", "adjoining7"):
        size = None if full else (size_px or DEMO_SIZE_PX)
        specs = city_districts(preset, size)
        tag = "full" if size is None else str(size)
        prov = {r: f"{SPEC_PREFIX}{preset}/{r}@{tag}" for r in ROLES}
    else:
        raise UnknownPreset(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
    prov = {**prov, **(providers or {})}
    return [
        DistrictTemplate(d.slug, d.name, tuple(d.bbox), dict(prov), 17, d.style, (d.width_px, d.height_px))
        for d in specs
    ]
