"""A feature store's attributes as one typed, checked record (:class:`StoreMeta`).

Parsed once when a store opens (:meth:`StoreMeta.from_attrs`) and written back as HDF5
attributes (:meth:`StoreMeta.to_attrs`). Stores of format versions 1 to 3 read: version 1
has no refinement cells, version 2 no orientation field, and every store before this
record names the ground sampling distance ``ground_m_per_px`` (now ``gsd_m``).
"""

from __future__ import annotations

import json
import math
from dataclasses import MISSING, asdict, dataclass, fields
from typing import Any

from .errors import StoreError

FORMAT = "dus-feature-store"
VERSION = 3  # 2: the refinement cells; 3: the orientation field
#: Attribute names of earlier stores, and the field each now fills.
OLD_NAMES = {"ground_m_per_px": "gsd_m"}


@dataclass(frozen=True)
class StoreMeta:
    """What a feature store records of itself. Pixels are the district map's (``*_px``);
    ``transform`` and ``crs`` are the map's (GDAL order; WKT); ``gsd_m`` its ground metres per
    pixel; ``map`` the absolute path it was built from."""

    district: str
    backbone: dict[str, Any]  # name, weights, preprocessing (see localize.backbones.Backbone.describe)
    tap: str
    window_px: int
    input_px: int
    cell: int  # network px per feature cell of ``tap``
    stride_cells: int
    stride_px: float
    mode: str
    descriptor: str
    crs: str
    transform: tuple[float, float, float, float, float, float]
    width: int
    height: int
    gsd_m: float
    map: str
    version: int = VERSION
    format: str = FORMAT
    seconds: float = 0.0
    refine_tap: str | None = None  # with refinement cells (version 2 on)
    refine_cell_px: float | None = None  # map px per refinement cell
    structure_cell_px: float | None = None  # map px per orientation field cell (version 3)
    faiss: str | None = None  # the FAISS index's kind, if the store has one
    #: (col, row, width, height) px of the district's own map within a halo map (the store's
    #: windows also cover its neighbours' pixels around it; :mod:`geotiles.halo`); None: the map is its own
    district_window: tuple[int, int, int, int] | None = None

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any], where: str = "store") -> StoreMeta:
        """The record of a store's HDF5 attributes (plain values); a missing or malformed one is
        a :class:`StoreError` naming it."""
        a = {OLD_NAMES.get(k, k): v for k, v in attrs.items()}
        known = {f.name: f for f in fields(cls)}
        required = [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]
        missing = [k for k in required if k not in a]
        if missing:
            raise StoreError(f"{where} lacks attribute {missing[0]!r} (made by another tool or damaged)")
        try:
            backbone = json.loads(a["backbone"]) if isinstance(a["backbone"], str) else dict(a["backbone"])
            transform = tuple(float(v) for v in a["transform"])
            values = {k: v for k, v in a.items() if k in known}
            tuples = {k: tuple(int(v) for v in values[k]) for k in ("district_window",) if k in values}
            meta = cls(**{**values, "backbone": backbone, "transform": transform, **tuples,
                          **{k: _cast(known[k].type, values[k]) for k in values
                             if k not in ("backbone", "transform", *tuples)}})
        except (TypeError, ValueError, json.JSONDecodeError) as exc:
            raise StoreError(f"{where} has a malformed attribute: {exc}") from None
        meta.check(where)
        return meta

    def check(self, where: str = "store") -> None:
        if self.format != FORMAT:
            raise StoreError(f"{where} is not a feature store (format {self.format!r})")
        if not 1 <= self.version <= VERSION:
            raise StoreError(f"{where} is of format version {self.version}; this version reads 1 to {VERSION}")
        if len(self.transform) != 6:
            raise StoreError(f"{where} has a transform of {len(self.transform)} values, not 6")
        for name in ("window_px", "input_px", "cell", "stride_cells", "width", "height"):
            if getattr(self, name) < 1:
                raise StoreError(f"{where} has {name} = {getattr(self, name)}")
        for name in ("stride_px", "gsd_m", "refine_cell_px", "structure_cell_px"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise StoreError(f"{where} has {name} = {v}")
        if self.district_window is not None and (len(self.district_window) != 4 or min(self.district_window[2:]) < 1):
            raise StoreError(f"{where} has district_window = {self.district_window}")
        if "backbone" not in self.backbone:
            raise StoreError(f"{where} does not name its backbone")

    def to_attrs(self) -> dict[str, Any]:
        """HDF5 attributes: plain values, the backbone as JSON, no None."""
        d = asdict(self)
        d["backbone"] = json.dumps(self.backbone, sort_keys=True)
        d["transform"] = list(self.transform)
        if self.district_window is not None:
            d["district_window"] = list(self.district_window)
        return {k: v for k, v in d.items() if v is not None}


def _cast(kind: str, v: Any) -> Any:
    """A value as the field's annotation (a string, under postponed annotations) says."""
    if v is None:
        return None
    base = kind.split("|")[0].strip()
    return {"int": int, "float": float, "str": str}.get(base, lambda x: x)(v)
