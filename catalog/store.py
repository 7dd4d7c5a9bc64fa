"""The district catalog, stored as a self-contained STAC catalog (pystac).

Layout of a catalog folder::

    CATALOG/catalog.json              the STAC Catalog
    CATALOG/<slug>/<slug>.json        one STAC Item per district
    CATALOG/<slug>/reference.tif ...  its artefacts, recorded as the Item's assets

Each Item carries the district's polygon (lon/lat), its providers per role
(``dus:providers``: ``reference`` is the map the drone carries, ``query`` stands
in for drone footage), its zoom, and, once fetched, the projection extension
(EPSG code, transform, shape) of its reference map. Each asset records path,
``file:size``, ``file:checksum`` (sha256 multihash) and ``dus:provenance``
(provider, zoom, date, tool version, parameters). Files are written atomically.
"""

from __future__ import annotations

import datetime as dt
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pystac
from pystac.extensions.file import FileExtension
from pystac.extensions.projection import ProjectionExtension
from shapely.geometry import box, mapping, shape

from geotiles import __version__
from geotiles.files import atomic_write_bytes, dumps_json, sha256_file
from geotiles.text import check_label

from .errors import (
    CatalogError,
    CatalogExists,
    CatalogNotFound,
    CorruptCatalog,
    DistrictNotFound,
    InvalidSlug,
)
from .presets import DistrictTemplate, preset_districts

_SLUG = re.compile(r"^[a-z0-9](?:[a-z0-9-]{0,62}[a-z0-9])?$")
MEDIA = {
    ".tif": pystac.MediaType.GEOTIFF,
    ".h5": "application/x-hdf5",
    ".pt": "application/octet-stream",
    ".json": pystac.MediaType.JSON,
    ".geojson": pystac.MediaType.GEOJSON,
}


def projection_of(path: str | Path) -> dict[str, Any]:
    """The projection extension's fields (code, transform, shape) of a raster file."""
    import rasterio

    with rasterio.open(path) as ds:
        epsg = ds.crs.to_epsg()
        return {"code": f"EPSG:{epsg}" if epsg else ds.crs.to_wkt(), "transform": list(ds.transform)[:6],
                "shape": [ds.height, ds.width]}


def _relative_link(link: dict) -> dict:
    """A catalog link made relative to the catalog folder: item links as ``./SLUG/SLUG.json``
    (catalogs written before hrefs were relative held absolute paths, which break on a move)."""
    href = str(link.get("href", ""))
    if link.get("rel") == "item" and (href.startswith("/") or "://" in href):
        p = Path(href.split("://", 1)[-1])
        return {**link, "href": f"./{p.parent.name}/{p.name}"}
    return link


def _is_link(link: object) -> bool:
    if not isinstance(link, dict):
        raise CorruptCatalog("a catalog link is not an object")
    return link.get("rel") not in ("self", "root")


def _share(a, b) -> float:
    """The share of ``a``'s area (lon/lat degrees, fine for a ratio over one district) that ``b`` covers."""
    return float(a.intersection(b).area / a.area) if a.area else 0.0


def local_maps_overlap(maps: dict[str, str | Path], geometry: dict | None = None) -> dict[str, float]:
    """Check a district's local maps (``{role: GeoTIFF}``, a ``reference`` among them) before they
    are added: each opens, its size is within the limit and its first and last blocks decode
    (:meth:`geotiles.maps.DistrictMap.check_readable`), every other map overlaps the reference one,
    and ``geometry`` (lon/lat), if given, lies on it. Returns the share of each other map, and of
    the polygon, that the reference map covers."""
    from geotiles.maps import DistrictMap

    outlines = {}
    for role, path in maps.items():
        with DistrictMap(path) as m:
            m.check_readable()
            if role == "reference":
                m.check_square_pixels(role)  # its stores' windows are square in pixels
            outlines[role] = shape(m.outline())
    ref = outlines["reference"]
    shares = {}
    for role, o in outlines.items():
        if role != "reference":
            shares[role] = _share(o, ref)
            if not shares[role]:
                raise CatalogError(f"the {role} map {Path(maps[role]).name} does not overlap the reference map "
                                   f"{Path(maps['reference']).name}: give two maps of the same place")
    if geometry is not None:
        shares["polygon"] = _share(shape(geometry), ref)
        if not shares["polygon"]:
            raise CatalogError("the district's polygon lies off the reference map: give one over the map")
    return shares


def common_area(maps: dict[str, str | Path], geometry: dict | None = None):
    """Where every map (and ``geometry``, if given) has valid pixels: a shapely geometry, lon/lat;
    a :class:`CatalogError` where they share none."""
    from geotiles.maps import DistrictMap

    area = shape(geometry) if geometry is not None else None
    for path in maps.values():
        with DistrictMap(path) as m:
            o = m.valid_outline()
        if o is None:
            raise CatalogError(f"{Path(path).name} has no valid pixel")
        area = shape(o) if area is None else area.intersection(shape(o))
    if area is None or area.is_empty or area.area == 0:
        raise CatalogError("the maps share no area with valid pixels: give maps of the same place")
    return area


def check_windows_m(windows_m: list[float]) -> tuple[float, ...]:
    """Store window sizes on the ground (m), each in the ``window_m`` range of
    :data:`geotiles.quantities.RANGES`, distinct, largest first."""
    from geotiles.quantities import check_quantity

    out = [check_quantity("window_m", w, error=CatalogError) for w in windows_m]
    if len(set(out)) != len(out):
        raise CatalogError(f"store windows given twice: {sorted(out)}")
    return tuple(sorted(out, reverse=True))


def check_slug(slug: str) -> str:
    """Return ``slug`` if it is safe as a folder name (lowercase letters, digits, inner dashes)."""
    if not isinstance(slug, str) or not _SLUG.fullmatch(slug):
        raise InvalidSlug(f"bad slug {slug!r}: use 1-64 lowercase letters, digits and inner dashes (no dots or slashes)")
    return slug


@dataclass
class Artefact:
    """One recorded file of a district."""

    key: str
    path: Path
    sha256: str
    size: int
    provenance: dict[str, Any]
    mtime_ns: int | None = None  # when it was recorded: a file with another mtime is hashed again

    def changed(self, verify: bool = False) -> bool:
        """Whether the file is gone or differs from what was recorded: size first, then the sha256
        when the modification time moved (always with ``verify``)."""
        try:
            st = self.path.stat()
        except OSError:
            return True
        if st.st_size != self.size:
            return True
        if verify or self.mtime_ns is None or st.st_mtime_ns != self.mtime_ns:
            return sha256_file(self.path) != self.sha256
        return False


@dataclass
class District:
    """One district as the catalog holds it."""

    slug: str
    name: str
    geometry: dict  # GeoJSON Polygon, lon/lat
    bbox: tuple[float, float, float, float]
    providers: dict[str, str]
    zoom: int
    style: str | None
    artefacts: dict[str, Artefact]
    flight_area: dict | None = None  # where every map has valid pixels (lon/lat), when recorded
    windows_m: tuple[float, ...] = ()  # store window sizes on the ground (m) [default: the index stage's]

    def to_dict(self) -> dict:
        return {
            "slug": self.slug, "name": self.name, "bbox": list(self.bbox), "zoom": self.zoom,
            "providers": self.providers, "style": self.style, "geometry": self.geometry,
            "flight_area": self.flight_area, "windows_m": list(self.windows_m),
            "artefacts": {k: {"path": str(a.path), "sha256": a.sha256, "size": a.size, "provenance": a.provenance}
                          for k, a in self.artefacts.items()},
        }


class DistrictCatalog:
    """A folder of districts and the artefacts built from them."""

    def __init__(self, root: Path, stac: pystac.Catalog) -> None:
        self.root = Path(root)
        self.stac = stac

    # -- creation and loading -----------------------------------------------
    @classmethod
    def init(cls, root: str | Path, preset: str | None = None, *, full: bool = False, size_px: int | None = None,
             providers: dict[str, str] | None = None, windows_m: list[float] | None = None) -> DistrictCatalog:
        """Create a catalog folder, empty or from a preset (``cairo7``, ``synthetic7``); ``windows_m``:
        the ground sizes (m) of every preset district's store windows (see :meth:`add_maps`)."""
        windows = check_windows_m(windows_m or [])
        root = Path(root)
        if (root / "catalog.json").exists():
            raise CatalogExists(f"a catalog already exists at {root}")
        templates = preset_districts(preset, full, size_px, providers) if preset else []
        if not root.parent.is_dir():
            raise CatalogNotFound(f"parent folder does not exist: {root.parent}")
        root.mkdir(exist_ok=True)
        stac = pystac.Catalog(
            id=f"dus-{preset or 'custom'}",
            description=f"Deep Urban Signatures districts ({preset or 'custom'}) and their artefacts",
            title=f"dus {preset or 'custom'} catalog",
            extra_fields={"dus:preset": preset, "dus:version": __version__},
            catalog_type=pystac.CatalogType.SELF_CONTAINED,
        )
        cat = cls(root, stac)
        for t in templates:
            item = cat._add(t)
            if windows:
                item.properties["dus:windows_m"] = list(windows)
        cat.save()
        return cat

    @classmethod
    def open(cls, root: str | Path) -> DistrictCatalog:
        """Open an existing catalog folder."""
        root = Path(root)
        path = root / "catalog.json"
        if not path.is_file():
            raise CatalogNotFound(f"no catalog at {root} (create one: dus catalog init {root} --preset synthetic7)")
        try:
            doc = json.loads(path.read_bytes())
            if not isinstance(doc, dict) or not isinstance(doc.get("links", []), list):
                raise CorruptCatalog(f"catalog at {root} is damaged: not a STAC catalog")
            doc["links"] = [_relative_link(link) for link in doc.get("links", []) if _is_link(link)]
            stac = pystac.Catalog.from_dict(doc, href=str(path.resolve()), migrate=False)
            stac.set_root(stac)
            stac.catalog_type = pystac.CatalogType.SELF_CONTAINED
            list(stac.get_items())  # resolve every item now, so damage is found here
        except CorruptCatalog:
            raise
        except Exception as exc:  # pystac's errors are plain Exceptions; a damaged file raises any of many
            raise CorruptCatalog(f"catalog at {root} is damaged: {type(exc).__name__}: {exc}") from exc
        return cls(root, stac)

    # -- districts ------------------------------------------------------------
    def _add(self, t: DistrictTemplate, geometry: dict | None = None) -> pystac.Item:
        check_slug(t.slug)
        check_label(t.name, "district name")
        if next(self.stac.get_items(t.slug), None) is not None:
            raise CatalogExists(f"district {t.slug!r} is already in the catalog")
        geom = geometry or mapping(box(*t.bbox))
        props: dict[str, Any] = {"title": t.name, "dus:zoom": t.zoom, "dus:providers": t.providers}
        if t.style:
            props["dus:style"] = t.style
        if t.size_px:
            props["dus:size_px_at_zoom17"] = list(t.size_px)
        item = pystac.Item(
            id=t.slug, geometry=json.loads(json.dumps(geom)), bbox=list(shape(geom).bounds),
            datetime=dt.datetime.now(dt.timezone.utc).replace(microsecond=0), properties=props,
        )
        self.stac.add_item(item)
        return item

    def add_district(self, slug: str, name: str, geometry: dict, providers: dict[str, str], zoom: int,
                     style: str | None = None) -> District:
        """Add a district from a lon/lat (Multi)Polygon geometry and its providers per role."""
        from geotiles.areas import area_from_geojson
        from geotiles.tilemath import validate_zoom

        area = area_from_geojson(geometry)
        validate_zoom(zoom)
        t = DistrictTemplate(slug, name, tuple(area.bounds), dict(providers), zoom, style)
        self._add(t, mapping(area))
        self.save()
        return self.district(slug)

    def add_maps(self, slug: str, name: str, maps: dict[str, str | Path], geometry: dict | None = None, *,
                 common: bool = False, windows_m: list[float] | None = None) -> District:
        """Add a district from local GeoTIFFs, one per role (``reference``, ``query``).

        Each map is checked (georeferenced, RGB), copied into the district's folder as
        ``<role>.tif`` and recorded as its ``<role>-map`` artefact, so the build starts from
        it instead of fetching tiles. The district's polygon is ``geometry`` (lon/lat), else,
        with ``common``, where every map has valid pixels, else the reference map's extent; its
        zoom is the coarsest whose pixels are as fine as the map's. Where every map (and the
        polygon) has valid pixels is recorded as the district's flight area. ``windows_m``: the
        ground sizes (m) of the district's feature stores' windows, one store each [default:
        the index stage's window].
        """
        from geotiles.files import atomic_copy
        from geotiles.maps import DistrictMap
        from geotiles.tilemath import zoom_for_gsd

        check_slug(slug)
        if "reference" not in maps:
            raise CatalogError("a district from local maps needs a reference map")
        local_maps_overlap(maps, geometry)  # each map checked before anything is written
        windows = check_windows_m(windows_m or [])
        area = common_area(maps, geometry)
        with DistrictMap(maps["reference"]) as ref:
            lat = float(ref.lonlat(ref.width / 2, ref.height / 2)[1])
            zoom = zoom_for_gsd(lat, ref.gsd_m)
            geom = geometry or (mapping(area) if common else ref.outline())
        t = DistrictTemplate(slug, name, tuple(shape(geom).bounds),
                             {role: f"file:{Path(p).name}" for role, p in maps.items()}, zoom)
        item = self._add(t, geom)
        item.properties["dus:flight_area"] = json.loads(json.dumps(mapping(area)))
        if windows:
            item.properties["dus:windows_m"] = list(windows)
        self.save()
        folder = self.district_dir(slug)
        for role, src in sorted(maps.items()):
            out = folder / f"{role}.tif"
            atomic_copy(src, out)
            self.record(slug, f"{role}-map", out, ["data", role],
                        {"parameters": {"stage": "fetch", "provider": f"file:{Path(src).name}", "zoom": zoom,
                                        "geometry": json.loads(json.dumps(geom)), "crop": False}},
                        projection=projection_of(out))
        return self.district(slug)

    def _item(self, slug: str) -> pystac.Item:
        item = next(self.stac.get_items(slug), None)
        if item is None:
            known = ", ".join(self.slugs()) or "none"
            raise DistrictNotFound(f"no district {slug!r} in {self.root} (known: {known})")
        return item

    def slugs(self) -> list[str]:
        return [i.id for i in self.stac.get_items()]

    def districts(self) -> list[District]:
        return [self.district(s) for s in self.slugs()]

    def district(self, slug: str) -> District:
        item = self._item(slug)
        try:
            return self._district(slug, item)
        except (TypeError, ValueError, AttributeError, KeyError, IndexError) as exc:
            raise CorruptCatalog(f"district {slug!r} of {self.root} is damaged: {type(exc).__name__}: {exc}") from exc

    def _district(self, slug: str, item: pystac.Item) -> District:
        p = item.properties
        arts = {}
        for key, asset in item.assets.items():
            checksum = asset.extra_fields.get("file:checksum", "")
            arts[key] = Artefact(
                key, self.root / slug / Path(asset.href).name, checksum[4:] if checksum.startswith("1220") else checksum,
                int(asset.extra_fields.get("file:size", 0)), asset.extra_fields.get("dus:provenance", {}),
                asset.extra_fields.get("dus:mtime_ns"),
            )
        return District(slug, p.get("title", slug), item.geometry, tuple(item.bbox), p.get("dus:providers", {}),
                        int(p.get("dus:zoom", 17)), p.get("dus:style"), arts, p.get("dus:flight_area"),
                        tuple(float(w) for w in p.get("dus:windows_m", [])))

    def flight_area(self):
        """Where a flight can be localized: the union of every district's area where all its maps
        have valid pixels (its polygon where none was recorded), a shapely geometry (lon/lat)."""
        from shapely.ops import unary_union

        parts = [shape(d.flight_area or d.geometry) for d in self.districts()]
        if not parts:
            raise CatalogError(f"{self.root} holds no districts: add one with dus catalog add")
        return unary_union(parts)

    def files(self) -> list[Path]:
        """Every file the catalog reads: ``catalog.json``, each district's item, and every recorded
        artefact (maps, patches, stores, models): what no command's output may be."""
        self._normalize()
        out = [self.root / "catalog.json"]
        for item in self.stac.get_items():
            out.append(Path(item.get_self_href()))
            out += [a.path for a in self.district(item.id).artefacts.values()]
        return out + [a.path for a in self.city_artefacts().values()]

    def district_dir(self, slug: str) -> Path:
        d = self.root / check_slug(slug)
        d.mkdir(exist_ok=True)
        return d

    # -- artefacts --------------------------------------------------------------
    def record(self, slug: str, key: str, path: str | Path, roles: list[str], provenance: dict[str, Any],
               projection: dict[str, Any] | None = None, title: str | None = None) -> Artefact:
        """Record a built file as an asset of the district (checksum and size computed here)."""
        item = self._item(slug)
        path = Path(path)
        st = path.stat()
        digest, size = sha256_file(path), st.st_size
        asset = pystac.Asset(href=f"./{path.name}", media_type=MEDIA.get(path.suffix), roles=roles,
                             title=title or key)
        item.add_asset(key, asset)
        fx = FileExtension.ext(asset, add_if_missing=True)
        fx.size = size
        fx.checksum = "1220" + digest  # multihash: sha2-256, 32 bytes
        prov = {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "tool_version": __version__,
                **provenance}
        asset.extra_fields["dus:provenance"] = prov
        asset.extra_fields["dus:mtime_ns"] = st.st_mtime_ns
        if projection:
            px = ProjectionExtension.ext(asset, add_if_missing=True)
            px.code, px.transform, px.shape = projection["code"], projection["transform"], projection["shape"]
            if "reference" in roles:
                ix = ProjectionExtension.ext(item, add_if_missing=True)
                ix.code, ix.transform, ix.shape = projection["code"], projection["transform"], projection["shape"]
        self.save_item(item)
        return self.district(slug).artefacts[key]

    def record_city(self, key: str, path: str | Path, roles: list[str], provenance: dict[str, Any]) -> Artefact:
        """Record a file built from every district (a classifier, a report) on the catalog itself.

        The file lies in the catalog folder; it is listed under ``dus:artefacts``.
        """
        path = Path(path)
        arts = dict(self.stac.extra_fields.get("dus:artefacts") or {})
        st = path.stat()
        arts[key] = {"href": f"./{path.name}", "roles": roles, "file:size": st.st_size,
                     "file:checksum": "1220" + sha256_file(path), "dus:mtime_ns": st.st_mtime_ns,
                     "dus:provenance": {"date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                                        "tool_version": __version__, **provenance}}
        self.stac.extra_fields["dus:artefacts"] = json.loads(json.dumps(arts))
        self._normalize()
        self._write(self.root / "catalog.json", self.stac.to_dict(transform_hrefs=True, include_self_link=False))
        return self.city_artefacts()[key]

    def city_artefacts(self) -> dict[str, Artefact]:
        """Files built from every district, by key."""
        out = {}
        for key, a in (self.stac.extra_fields.get("dus:artefacts") or {}).items():
            out[key] = Artefact(key, self.root / Path(a["href"]).name, a["file:checksum"][4:], int(a["file:size"]),
                                a.get("dus:provenance", {}), a.get("dus:mtime_ns"))
        return out

    def up_to_date(self, slug: str | None, key: str, params: dict[str, Any], verify: bool = False) -> bool:
        """Whether ``key`` (of district ``slug``, or of the catalog when None) was built with
        ``params`` and its file is still the one recorded (:meth:`Artefact.changed`)."""
        arts = self.city_artefacts() if slug is None else self.district(slug).artefacts
        art = arts.get(key)
        if art is None or not art.path.is_file():
            return False
        if art.provenance.get("parameters") != json.loads(json.dumps(params)):
            return False
        return not art.changed(verify)

    # -- saving -------------------------------------------------------------------
    def _normalize(self) -> None:
        self.stac.normalize_hrefs(str(self.root.resolve()))

    def save_item(self, item: pystac.Item) -> None:
        """Write one item atomically (and the catalog, which links it)."""
        self._normalize()
        self._write(Path(item.get_self_href()), item.to_dict(transform_hrefs=True, include_self_link=False))
        self._write(self.root / "catalog.json", self.stac.to_dict(transform_hrefs=True, include_self_link=False))

    def save(self) -> None:
        """Write the catalog and every item, each atomically."""
        self._normalize()
        for item in self.stac.get_items():
            self._write(Path(item.get_self_href()), item.to_dict(transform_hrefs=True, include_self_link=False))
        self._write(self.root / "catalog.json", self.stac.to_dict(transform_hrefs=True, include_self_link=False))

    @staticmethod
    def _write(path: Path, doc: dict) -> None:
        atomic_write_bytes(path, (dumps_json(doc, indent=2) + "\n").encode())

    def validate(self) -> int:
        """Validate the catalog and every item against the STAC schemas; returns the item count."""
        self.stac.validate()
        n = 0
        for item in self.stac.get_items():
            item.validate()
            n += 1
        return n
