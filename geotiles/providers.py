"""Imagery providers: presets, URL templates, local tile pyramids and the synthetic city.

A provider is named by a *spec* string, resolved by :func:`resolve_provider`:

``google``, ``bing``, ``esri``
    Presets (see :data:`PRESETS`, with each provider's terms of use).
``https://host/{z}/{x}/{y}.png``
    Any URL template. Placeholders: ``{z}`` zoom, ``{x}`` column, ``{y}`` row
    counted from the north (XYZ), ``{-y}`` row counted from the south (TMS),
    ``{q}`` Bing quadkey, ``{s}`` a subdomain (see ``subdomains``).
``/path/to/DIR``
    A local pyramid ``DIR/{z}/{x}/{y}.ext`` (any image extension).
``synthetic:CITY/ROLE``
    The built-in synthetic city, rendered in-process (``synthetic:synthetic7/reference``).
``Esri.WorldImagery``, ``OpenStreetMap.Mapnik``, ...
    Any provider xyzservices knows, by its name (:func:`xyz_provider`): its URL template,
    subdomains, zoom limit and attribution; the same names ``dus view --basemap`` takes.

An HTTP provider has a URL template; any other carries a *tile source* (a callable
tile -> bytes, see :mod:`geotiles.sources`) that the downloader calls instead. To add
a kind of provider, give :func:`resolve_provider` a way to build its source.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import mercantile

from .errors import ProviderError
from .sources import TileSource, directory_source, is_pyramid
from .tilemath import quadkey, tms_y

_PLACEHOLDER = re.compile(r"\{(z|x|y|-y|q|s)\}")


@dataclass(frozen=True)
class Provider:
    """One imagery source.

    Attributes
    ----------
    name:
        Short name (a preset's name, or the spec itself).
    template:
        URL template (HTTP providers), or the spec the provider was made from.
    source:
        For non-HTTP providers, the tile source the downloader reads (None for HTTP).
    subdomains:
        Values that ``{s}`` cycles through.
    tile_size:
        Tile edge in pixels.
    terms:
        The provider's terms of use, in one sentence, with a link.
    """

    name: str
    template: str
    source: TileSource | None = field(default=None, compare=False, hash=False, repr=False)
    subdomains: tuple[str, ...] = ()
    tile_size: int = 256
    terms: str = ""
    max_zoom: int = 23
    headers: dict[str, str] = field(default_factory=dict, hash=False, compare=False)
    #: names the tiles in a cache instead of the template (a mirror at a changing address)
    cache_name: str | None = field(default=None, compare=False)

    @property
    def is_http(self) -> bool:
        return self.source is None

    def url(self, tile: mercantile.Tile) -> str:
        """The URL of ``tile`` (HTTP providers)."""
        values = {
            "z": str(tile.z),
            "x": str(tile.x),
            "y": str(tile.y),
            "-y": str(tms_y(tile)),
            "q": quadkey(tile),
            "s": self.subdomains[(tile.x + tile.y) % len(self.subdomains)] if self.subdomains else "",
        }
        return _PLACEHOLDER.sub(lambda m: values[m.group(1)], self.template)

    @property
    def cache_key(self) -> str:
        """A short stable name for this provider's tiles in a cache folder."""
        key = self.cache_name or self.template
        digest = hashlib.sha256(key.encode()).hexdigest()[:12]
        return f"{re.sub(r'[^A-Za-z0-9_-]+', '_', self.cache_name or self.name)[:32]}-{digest}"


#: Built-in presets. Each provider's terms govern what you may do with its tiles:
#: read them before you fetch, and keep the attribution with any map you make.
PRESETS: dict[str, Provider] = {
    "google": Provider(
        name="google",
        template="https://mt{s}.google.com/vt/lyrs=s&x={x}&y={y}&z={z}",
        subdomains=("0", "1", "2", "3"),
        max_zoom=21,
        terms=(
            "Google Maps/Earth Additional Terms of Service "
            "(https://www.google.com/help/terms_maps/): no bulk download or caching beyond "
            "what the terms allow; imagery (c) Google and its data providers."
        ),
    ),
    "bing": Provider(
        name="bing",
        template="https://ecn.t{s}.tiles.virtualearth.net/tiles/a{q}.jpeg?g=1",
        subdomains=("0", "1", "2", "3"),
        max_zoom=20,
        terms=(
            "Microsoft Bing Maps Terms of Use (https://www.microsoft.com/maps/product/terms): "
            "a Bing Maps key and its usage limits apply; imagery (c) Microsoft and its suppliers."
        ),
    ),
    "esri": Provider(
        name="esri",
        template="https://server.arcgisonline.com/ArcGIS/rest/services/World_Imagery/MapServer/tile/{z}/{y}/{x}",
        max_zoom=23,
        terms=(
            "Esri Master License Agreement and World Imagery terms "
            "(https://www.esri.com/en-us/legal/terms/full-master-agreement): attribution "
            "'Esri, Maxar, Earthstar Geographics, and the GIS User Community' required."
        ),
    ),
}


def _path_template_source(template: str) -> TileSource:
    """A source for a local path template such as ``/tiles/{z}/{x}/{y}.png``."""
    probe = Provider(name="path", template=template)

    def source(tile: mercantile.Tile) -> bytes | None:
        try:
            return Path(probe.url(tile)).read_bytes()
        except (FileNotFoundError, NotADirectoryError):
            return None

    return source


def resolve_provider(spec: str) -> Provider:
    """Turn a provider spec (preset, URL template, directory, synthetic) into a :class:`Provider`.

    Raises
    ------
    ProviderError
        For an unknown preset, a template with no usable placeholders, or a
        directory that holds no pyramid.
    """
    if not spec or not spec.strip():
        raise ProviderError("empty provider spec")
    spec = spec.strip()
    if spec in PRESETS:
        return PRESETS[spec]
    if spec.startswith("synthetic:"):
        from .synthetic import synthetic_source

        return Provider(name=spec.replace(":", "-").replace("/", "-").replace("@", "-"), template=spec,
                        source=synthetic_source(spec), terms="Synthetic imagery generated by this project (no terms).")
    if "://" in spec and not spec.startswith("file://"):
        found = set(_PLACEHOLDER.findall(spec))
        if not ("q" in found or ({"z", "x"} <= found and ({"y", "-y"} & found))):
            raise ProviderError(
                f"URL template {spec!r} must hold {{z}}, {{x}} and {{y}} (or {{-y}}), or {{q}}"
            )
        if "s" in found:
            # A bare template with {s} gets the common a/b/c subdomains.
            return Provider(name=spec, template=spec, subdomains=("a", "b", "c"))
        return Provider(name=spec, template=spec)
    path = Path(spec[len("file://"):] if spec.startswith("file://") else spec)
    if _PLACEHOLDER.search(str(path)):
        return Provider(name=path.name, template=str(path), source=_path_template_source(str(path)))
    if path.is_dir():
        if not is_pyramid(path):
            raise ProviderError(f"{path} holds no tile pyramid (expected DIR/{{z}}/{{x}}/{{y}}.png or similar)")
        return Provider(name=path.name or "directory", template=str(path), source=directory_source(path))
    if "." in spec and "/" not in spec and not path.exists():
        return xyz_provider(spec)
    raise ProviderError(
        f"unknown provider {spec!r}: use a preset ({', '.join(PRESETS)}), a URL template "
        "with {z}/{x}/{y}, a tile directory, synthetic:CITY/ROLE, or an xyzservices name (Esri.WorldImagery)"
    )


def xyz_provider(name: str) -> Provider:
    """The xyzservices provider of that name (``Esri.WorldImagery``; case and dots do not
    matter), as a :class:`Provider` with its template, subdomains, zoom limit and attribution.

    Raises
    ------
    ProviderError
        For a name xyzservices does not know, or a provider that needs an API key.
    """
    import warnings

    try:
        import xyzservices.providers as xyz
    except ImportError:
        raise ProviderError("web-map providers by name need xyzservices: pip install xyzservices") from None
    try:
        with warnings.catch_warnings():  # a few providers warn of keys on every lookup
            warnings.simplefilter("ignore")
            p = xyz.query_name(name)
    except ValueError:
        raise ProviderError(f"unknown provider {name!r}: xyzservices knows none of that name") from None
    if p.requires_token():
        raise ProviderError(f"provider {p.name} needs an API key: give its URL template with the key instead")
    subs = tuple(p.get("subdomains", ()))
    template = p.build_url(fill_subdomain=False) if subs else p.build_url()
    return Provider(name=p.name, template=template, subdomains=subs, max_zoom=int(p.get("max_zoom", 19)),
                    terms=str(p.get("attribution", p.name)))
