"""What the notebooks and the reproduction report read: a catalog (the demo's unless told), its
districts' maps and results, a flight and its track.

:func:`demo_catalog` opens the catalog a notebook names, running the demo to make it when it
is the demo's and absent, so a notebook runs on a fresh clone. The paper's own figures, which
everything is set beside, are :data:`PAPER`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from geotiles.synthetic import DEMO_SIZE_PX

from .errors import CatalogNotFound
from .store import DistrictCatalog

#: The paper's figures (Amer et al., Deep Urban Signatures): 7 Cairo districts, Google tiles as
#: the reference map and Bing tiles as the query, zoom 17 (1.19 Web Mercator m/px), VGG16.
PAPER: dict[str, Any] = {
    "classification_accuracy_500px": 0.912,
    "retrieval_mean_error_m": {"block4_pool": 200.75, "block5_pool": 388.6},
    "feature_maps": {"block4_pool": "14x14x512", "block5_pool": "7x7x512"},
    "memory_gb": 4.2,
    "seconds_per_query": 1.0,
    "window_px": 500,
    "stride_px": 50,
    "note": "errors in Web Mercator metres of zoom-17 pixels (1.19 m/px), not geodesic metres; the largest "
            "district could not be indexed",
}


def demo_catalog(path: str | Path = "demo-out/catalog", *, size_px: int = DEMO_SIZE_PX, flight: bool = False,
                 log=print) -> DistrictCatalog:
    """Open the catalog at ``path``; if it is absent and ``path`` is a demo's ``catalog`` folder,
    run the demo (``size_px`` districts: by default the demo's own, which every notebook's
    default parameters fit; with its flight when ``flight``) to make it first."""
    path = Path(path)
    if (path / "catalog.json").is_file():
        return DistrictCatalog.open(path)
    if path.name != "catalog":
        raise CatalogNotFound(f"no catalog at {path}: make one with dus demo or dus catalog init + dus build")
    from .demo import run_demo

    log(f"no catalog at {path}: running the demo into {path.parent} ({size_px} px districts)")
    run_demo(path.parent, size_px=size_px, flight=flight, log=log)
    return DistrictCatalog.open(path)


def demo_flight(root: str | Path = "demo-out", *, log=print) -> DistrictCatalog:
    """The flight catalog of a demo folder (``flight-catalog/``, beside ``flight/`` and
    ``track.csv``): opened when there, else made: the demo's flight stage alone when the folder
    holds a demo without its flight (``dus demo --no-flight``, or a notebook's), the whole demo
    when it holds none."""
    root = Path(root)
    done = (root / "flight-catalog" / "catalog.json").is_file() and (root / "track.csv").is_file()
    if not done:
        if (root / "catalog" / "catalog.json").is_file():
            from .demo import claim_demo_folder, flight_stage

            claim_demo_folder(root)
            log(f"{root} holds a demo without its flight: flying it")
            flight_stage(root, log=log)
        else:
            demo_catalog(root / "catalog", flight=True, log=log)
    return DistrictCatalog.open(root / "flight-catalog")


def fitting_windows(maps: list[str | Path], windows: list[int], log=print) -> list[int]:
    """The ``windows`` (px) that every map holds whole, the others named with what to change."""
    from geotiles.maps import DistrictMap

    sides = []
    for p in maps:
        with DistrictMap(p) as m:
            sides.append(min(m.width, m.height))
    side = min(sides, default=0)
    keep = [w for w in windows if w <= side]
    if len(keep) < len(windows):
        log(f"windows {[w for w in windows if w > side]} px left out: the smallest district map is {side} px "
            f"(lower WINDOWS, or use a catalog of larger districts)")
    return keep


def retrieval_results(cat: DistrictCatalog) -> dict:
    """The catalog's ``retrieval.json`` (``dus build``'s retrieval stage), or {} when not built."""
    art = cat.city_artefacts().get("retrieval")
    return json.loads(art.path.read_text()) if art and art.path.is_file() else {}


def classifier_meta(cat: DistrictCatalog) -> dict:
    """The description (``.json``) of the catalog's district classifier, or {} when not built."""
    art = cat.city_artefacts().get("classifier")
    side = art.path.with_suffix(".json") if art else None
    return json.loads(side.read_text()) if side and side.is_file() else {}
