"""``dus build``: every stage for every district of a catalog, incremental and resumable.

A stage turns each district into *tasks*; a task makes one artefact file from
the files before it and is recorded in the catalog when it is done. A task
whose artefact is recorded with the same parameters, and whose file is still
there, is skipped: a second build does no work, and a build interrupted part
way resumes where it stopped (a task's output is written to a temporary file
and renamed, so an interrupt leaves nothing half-written).

By default the tasks run in this process (``jobs`` at once, in threads). With a Dask cluster
(``scheduler``, ``workers`` or ``client``) they run on its workers, each map split into blocks
(:mod:`catalog.cluster`); the client still records every artefact itself.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geotiles import interrupts
from localize.registry import DEFAULT_BACKBONE, DEFAULT_TAP

from .errors import CatalogError, CorruptCatalog, NothingToBuild, UnknownStage
from .store import District, DistrictCatalog, projection_of
from .tasks import Blocks, BuildContext, Task, mirrored


@dataclass
class BuildReport:
    """What a build did."""

    built: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def line(self) -> str:
        return f"built {len(self.built)}, up to date {len(self.skipped)}, in {self.seconds:.1f} s"


#: The provider prefix of a district made from local GeoTIFFs (:meth:`DistrictCatalog.add_maps`).
LOCAL_PROVIDER = "file:"
#: Windows and strides of the stages are given in pixels at this zoom and sized on the ground.
WINDOW_ZOOM = 17
#: On a cluster (:mod:`catalog.cluster`): tile rows per fetch block, windows per patch block (a
#: store's blocks are those of its dense pass).
FETCH_TILE_ROWS = 4
PATCHES_PER_BLOCK = 256


def ground_scale(map_path: Path) -> float:
    """Pixels of the map at ``map_path`` per pixel of zoom :data:`WINDOW_ZOOM`, by their ground
    size at the map's latitude: 1 for a zoom-17 map, 0.81 / 5 for a 5 m/px map at 47 N. Windows
    sized with it keep their ground size (500 px: 515 m over Cairo) whatever the resolution."""
    from geotiles.maps import DistrictMap
    from geotiles.tilemath import gsd_m_at

    with DistrictMap(map_path) as m:
        lat = float(m.lonlat(m.width / 2, m.height / 2)[1])
        return gsd_m_at(lat, WINDOW_ZOOM) / m.gsd_m


def on_ground(map_path: Path, params: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    """``params`` with the zoom-17 pixel sizes under ``keys`` sized on the ground
    (:func:`ground_scale`); a nonzero size stays at least 1 px, a window at least the minimum."""
    from geotiles.samplers import MIN_WINDOW_PX

    k = ground_scale(map_path)
    out = {**params, **{key: max(1, round(params[key] * k)) if params[key] else 0 for key in keys}}
    if "window" in keys:
        out["window"] = max(MIN_WINDOW_PX, out["window"])
    return out


def fetch_tasks(ctx: BuildContext, districts: list[District]) -> list[Task]:
    """The fetch stage: one district map per role, cut to the district's polygon.

    ``ctx.mirrors`` maps a provider spec to a URL template serving the same tiles (the demo's
    loopback servers, whose port changes from run to run): the tiles come from the mirror, and
    the artefact and the tile cache are recorded under the spec, so a rerun resumes."""
    return [t for d in districts for t in _fetch_tasks(ctx, d)]


def _fetch_tasks(ctx: BuildContext, d: District) -> list[Task]:
    from shapely.geometry import shape

    from geotiles.downloader import DownloadOptions
    from geotiles.files import cache_dir
    from geotiles.ingest import fetch

    cat, quiet, verify, mirrors = ctx.catalog, ctx.quiet, ctx.verify, ctx.mirrors
    tasks = []
    for role, provider in sorted(d.providers.items()):
        if provider.startswith(LOCAL_PROVIDER):
            # a local map, copied in and recorded by ``dus catalog add``: nothing can rebuild it
            art = d.artefacts.get(f"{role}-map")
            if art is None or art.changed(verify):
                raise CorruptCatalog(f"{d.slug}'s {role} map {art.path if art else role} is missing or changed since "
                                     f"it was added: add it again (dus catalog add)")
            continue
        path = cat.root / d.slug / f"{role}.tif"
        params = {"stage": "fetch", "provider": provider, "zoom": d.zoom, "geometry": d.geometry, "crop": True}

        def run(out: Path, provider=provider) -> dict[str, Any]:
            fetch(mirrored(provider, mirrors.get(provider)), out, area=shape(d.geometry), zoom=d.zoom, crop=True,
                  overwrite=True, quiet=quiet, options=DownloadOptions(cache_dir=cache_dir("tiles")))
            return projection_of(out)

        def blocks(out: Path = path, provider=provider):
            from geotiles.ingest import fetch_band, fetch_bands, merge_bands, plan_fetch

            def plan():  # planned again where it runs: a plan holds the provider's tile source
                from .cluster import worker_provider

                return plan_fetch(worker_provider(provider, mirrors.get(provider)), out,
                                  area=shape(d.geometry), zoom=d.zoom, crop=True, overwrite=True)

            bands = fetch_bands(plan(), FETCH_TILE_ROWS)

            def merge(parts: list[Path], summaries: list, final: Path) -> dict[str, Any]:
                merge_bands(plan(), bands, parts, summaries)
                return projection_of(final)

            return Blocks(len(bands), lambda i, part: fetch_band(plan(), bands[i], part, DownloadOptions(
                cache_dir=cache_dir("tiles"))), merge, ".tif")

        tasks.append(Task(d.slug, f"{role}-map", path, params, ["data", role], run, blocks))
    return tasks


#: Patch parameters of the build's patch stage, per role (the paper's protocol: the reference
#: rendering for training, the query one, jittered, for testing).
PATCH_PARAMS = {
    "reference": {"window": 500, "stride": 100, "jitter": 0, "seed": 0, "resize": 224},
    "query": {"window": 500, "stride": 100, "jitter": 50, "seed": 1, "resize": 224},
}


def patch_tasks(ctx: BuildContext, districts: list[District]) -> list[Task]:
    """The patch stage: each district map cut into labelled 500 px windows (HDF5)."""
    return [t for d in districts for t in _patch_tasks(ctx.catalog, d)]


def _patch_tasks(cat: DistrictCatalog, d: District) -> list[Task]:
    from geotiles.patches import write_patches

    tasks = []
    for role in sorted(d.providers):
        art = d.artefacts.get(f"{role}-map")
        if art is None:
            continue
        p = on_ground(art.path, PATCH_PARAMS.get(role, PATCH_PARAMS["reference"]), ("window", "stride", "jitter"))
        params = {"stage": "patches", "map_sha256": art.sha256, **p}

        def run(out: Path, src=art.path, p=p) -> None:
            write_patches([src], out, names=[d.slug], overwrite=True, **p)

        def blocks(src=art.path, p=p):
            from geotiles.patches import (
                PatchOptions,
                patch_bands,
                planned,
                write_patch_band,
            )

            options = PatchOptions(**p)
            with planned([src], [d.slug], options) as plan:
                bands = patch_bands(plan.count, PATCHES_PER_BLOCK)

            def merge(parts: list[Path], _: list, out: Path) -> None:
                write_patches([src], out, names=[d.slug], overwrite=True, parts=parts, **p)

            return Blocks(len(bands), lambda i, part: write_patch_band([src], part, bands[i], options, [d.slug]),
                          merge, ".h5")

        tasks.append(Task(d.slug, f"{role}-patches", cat.root / d.slug / f"{role}-patches.h5", params,
                          ["data", role, "patches"], run, blocks))
    return tasks


#: The classifier stage: the paper's model on the reference patches of every district,
#: tested on the query patches.
CLASSIFIER_PARAMS = {"backbone": DEFAULT_BACKBONE, "weights": "auto", "window": 500, "views": 1, "seed": 0}


def classifier_tasks(ctx: BuildContext, districts: list[District]) -> list[Task]:
    """One district classifier for the catalog, trained on the reference patches, tested on the query ones."""
    cat, backbone = ctx.catalog, ctx.backbone
    ref = [d.artefacts.get("reference-patches") for d in districts]
    qry = [d.artefacts.get("query-patches") for d in districts]
    if len(districts) < 2 or None in ref:
        return []
    p = {**CLASSIFIER_PARAMS, **({"backbone": backbone} if backbone else {})}
    params = {"stage": "classifier", **p, "districts": [d.slug for d in districts],
              "patches_sha256": [a.sha256 for a in ref]}

    def run(out: Path) -> None:
        from localize.backbones import load_backbone
        from localize.classifier import evaluate_classifier, train_classifier
        from localize.classifierreport import plot_confusion

        b = load_backbone(p["backbone"], p["weights"])
        clf, _ = train_classifier(b, [a.path for a in ref], views=p["views"], seed=p["seed"])
        if None not in qry:
            m = evaluate_classifier(clf, [a.path for a in qry], b)
            clf.meta["test"] = {"protocol": "query rendering, jittered windows", "accuracy": m["accuracy"],
                                "patches": int(sum(v["support"] for v in m["per_district"].values())),
                                "per_district": m["per_district"], "confusion_matrix": m["confusion_matrix"]}
            plot_confusion(m, out.with_name(f"{out.stem}-confusion.png"),
                           f"{p['backbone']}, {p['window']} px, cross-provider: {m['accuracy']:.1%}")
        clf.save(out)

    name = f"classifier-{p['backbone']}-{p['window']}.pt"
    return [Task(None, "classifier", cat.root / name, params, ["model", "classifier"], run)]


def stage_backbone(p: dict[str, Any], on_worker: bool = False):
    """A stage's backbone (``p["backbone"]``, ``p["weights"]``): loaded, or on a cluster's worker
    the one that worker already holds (:func:`catalog.cluster.worker_backbone`)."""
    if on_worker:
        from .cluster import worker_backbone

        return worker_backbone(p["backbone"], p["weights"])
    from localize.backbones import load_backbone

    return load_backbone(p["backbone"], p["weights"])


#: The index stage: a dense, compact feature store of each district's reference map.
INDEX_PARAMS = {"backbone": DEFAULT_BACKBONE, "weights": "auto", "tap": DEFAULT_TAP, "window": 500, "stride": 50,
                "mode": "dense", "descriptor": "compact"}


def store_windows_px(d: District, map_path: Path) -> list[int]:
    """The window (px of the district's map) of each of its stores, in :func:`store_keys`' order."""
    if not d.windows_m:
        return [on_ground(map_path, INDEX_PARAMS, ("window",))["window"]]
    from geotiles.maps import DistrictMap
    from geotiles.samplers import MIN_WINDOW_PX

    with DistrictMap(map_path) as m:
        gsd_m = m.gsd_m
    return [max(MIN_WINDOW_PX, round(w / gsd_m)) for w in d.windows_m]


#: A halo's margin, in store windows: half a window lets a window centre on the border itself,
#: the tenth more one store stride past it (where the neighbour's own store takes over).
HALO_WINDOWS = 0.6


def halo_params(cat: DistrictCatalog, d: District) -> dict[str, Any] | None:
    """What the district's halo map is made of (see :func:`halo_tasks`), or None where it has
    none: no reference map, or no other district's reference map within the margin."""
    from geotiles.halo import halo_bounds, reaches
    from geotiles.maps import DistrictMap

    art = d.artefacts.get("reference-map")
    if art is None:
        return None
    margin = math.ceil(HALO_WINDOWS * max(store_windows_px(d, art.path)))
    others = [(o.slug, o.artefacts.get("reference-map")) for o in cat.districts() if o.slug != d.slug]
    with DistrictMap(art.path) as m:
        bounds, crs = halo_bounds(m, margin), m.crs
    near = {}
    for slug, a in others:
        if a is not None:
            with DistrictMap(a.path) as o:
                if reaches(o, bounds, crs):
                    near[slug] = a.sha256
    if not near:
        return None
    return {"stage": "halo", "map_sha256": art.sha256, "margin_px": margin, "neighbours": near}


def halo_tasks(ctx: BuildContext, districts: list[District]) -> list[Task]:
    """The halo stage: each reference map grown by up to :data:`HALO_WINDOWS` of its largest
    store window towards the districts beside it, and filled there from their reference maps
    (``reference-halo.tif``, :func:`geotiles.halo.write_halo`), so that its stores hold the
    windows across its borders: a drone over a border sees both districts, and a map that ends
    at the border holds no window of that. A district with no other map within the margin has
    no halo (its stores are built on its map)."""
    from geotiles.halo import write_halo

    cat = ctx.catalog
    tasks = []
    for d in districts:
        params = halo_params(cat, d)
        if params is None:
            continue
        own = d.artefacts["reference-map"].path
        maps = [cat.district(s).artefacts["reference-map"].path for s in params["neighbours"]]

        def run(out: Path, own=own, maps=maps, margin=params["margin_px"]) -> None:
            write_halo(own, maps, margin, out, overwrite=True)

        tasks.append(Task(d.slug, "reference-halo", cat.root / d.slug / "reference-halo.tif", params,
                          ["data", "reference"], run))
    return tasks


def index_source(cat: DistrictCatalog, d: District):
    """The map a district's stores are built on: its halo map (:func:`halo_tasks`) where it has
    one, else its reference map (None without one)."""
    params = halo_params(cat, d)
    if params is None:
        return d.artefacts.get("reference-map")
    if not cat.up_to_date(d.slug, "reference-halo", params):
        raise NothingToBuild(f"{d.slug}'s halo map is not built for its neighbours' maps: run dus build -c {cat.root} "
                             "--stage halo (a default build runs it)")
    return d.artefacts["reference-halo"]


def index_tasks(ctx: BuildContext, districts: list[District]) -> list[Task]:
    """The index stage: each district's feature stores (``store-LAYER.h5``), on its halo map
    where it has one (:func:`index_source`)."""
    return [t for d in districts for t in _index_tasks(ctx.catalog, d)]


def store_key(window_m: float | None = None) -> str:
    """The artefact key of a district's feature store: ``store-LAYER`` for the index stage's
    window, ``store-LAYER-Wm`` for a window of W ground metres."""
    return f"store-{INDEX_PARAMS['tap']}" + ("" if window_m is None else f"-{window_m:g}m")


def store_keys(d: District) -> list[str]:
    """The keys of a district's feature stores, largest window first."""
    return [store_key(w) for w in d.windows_m] if d.windows_m else [store_key()]


def _index_tasks(cat: DistrictCatalog, d: District) -> list[Task]:
    art = index_source(cat, d)
    if art is None:
        return []
    ref = d.artefacts["reference-map"].path  # windows are sized on the district's own map
    if not d.windows_m:
        return [_index_task(cat, d, art, on_ground(ref, INDEX_PARAMS, ("window", "stride")), None)]
    tasks = []
    for w, px in zip(d.windows_m, store_windows_px(d, ref)):  # its stride a tenth (the index stage's ratio)
        sized = {**INDEX_PARAMS, "window": px, "stride": max(1, round(px * INDEX_PARAMS["stride"]
                                                                      / INDEX_PARAMS["window"]))}
        tasks.append(_index_task(cat, d, art, sized, w))
    return tasks


def _index_task(cat: DistrictCatalog, d: District, art, p: dict, window_m: float | None) -> Task:
    params = {"stage": "index", "map_sha256": art.sha256, **p}

    def options():
        from localize.featurestore import StoreOptions

        return StoreOptions(tap=p["tap"], window_px=p["window"], stride_px=p["stride"], mode=p["mode"],
                            descriptor=p["descriptor"])

    def run(out: Path, features: dict | None = None) -> None:
        from localize.featurestore import build_store

        build_store(art.path, out, stage_backbone(p, features is not None), options(), district=d.slug,
                    overwrite=True, features=features)

    def blocks():
        from localize.featurestore import (
            read_store_blocks,
            store_blocks,
            write_store_block,
        )

        cut = store_blocks(art.path, options())

        def merge(parts: list[Path], _: list, out: Path) -> None:
            return run(out, read_store_blocks(art.path, parts, options()))

        return Blocks(len(cut), lambda i, part: write_store_block(art.path, part, stage_backbone(p, True), cut[i],
                                                                  options()), merge, ".npz")

    key = store_key(window_m)
    return Task(d.slug, key, cat.root / d.slug / f"{key}.h5", params, ["data", "index"], run,
                blocks if p["mode"] == "dense" else None)


#: The retrieval stage: jittered query-provider windows against every district's store.
RETRIEVAL_PARAMS = {"per_district": 6, "top_k": 10, "refine": True, "seed": 0}


def retrieval_tasks(ctx: BuildContext, districts: list[District]) -> list[Task]:
    """Errors in metres of every district's query windows (``retrieval.json``; GeoJSON positions beside it)."""
    cat = ctx.catalog
    stores = [d.artefacts.get(store_keys(d)[0]) for d in districts]
    qmaps = [d.artefacts.get("query-map") for d in districts]
    if not districts or None in stores or None in qmaps:
        return []
    params = {"stage": "retrieval", **RETRIEVAL_PARAMS, "stores_sha256": [a.sha256 for a in stores]}

    def run(out: Path) -> None:
        from localize.backbones import load_backbone
        from localize.evaluation import evaluate_retrieval
        from localize.evaluationreport import write_evaluation

        write_evaluation(evaluate_retrieval([(s.path, q.path) for s, q in zip(stores, qmaps)],
                                            load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"]),
                                            **RETRIEVAL_PARAMS), out)

    return [Task(None, "retrieval", cat.root / "retrieval.json", params, ["metadata", "evaluation"], run)]


#: The city-index stage: one FAISS index over every district's reference windows.
CITY_INDEX_PARAMS = {"backbone": DEFAULT_BACKBONE, "weights": "auto", "tap": DEFAULT_TAP, "window": 500,
                     "stride": 50, "kind": "auto", "seed": 0}


def city_index_tasks(ctx: BuildContext, districts: list[District]) -> list[Task]:
    """One city index (``city-index-LAYER.h5``) of every district's reference map, coded with one codec."""
    cat = ctx.catalog
    arts = [d.artefacts.get("reference-map") for d in districts]
    if not districts or None in arts:
        return []
    p = CITY_INDEX_PARAMS
    sized = [on_ground(a.path, p, ("window", "stride")) for a in arts]
    params = {"stage": "city-index", **p, "districts": [d.slug for d in districts],
              "maps_sha256": [a.sha256 for a in arts]}

    def city_maps():
        from localize.cityindex import CityMap

        return [CityMap(d.slug, a.path, q["window"], q["stride"]) for d, a, q in zip(districts, arts, sized)]

    def run(out: Path, features: dict | None = None) -> None:
        from localize.cityindex import build_city_index

        build_city_index(city_maps(), out, stage_backbone(p, features is not None), tap=p["tap"], kind=p["kind"],
                         seed=p["seed"], features=features, overwrite=True)

    def blocks():
        from localize.featurestore import (
            StoreOptions,
            read_store_blocks,
            store_blocks,
            write_store_block,
        )

        options = [StoreOptions(tap=p["tap"], window_px=q["window"]) for q in sized]
        work = [(k, b) for k, a in enumerate(arts) for b in store_blocks(a.path, options[k])]

        def block(i: int, part: Path) -> int:
            k, b = work[i]
            write_store_block(arts[k].path, part, stage_backbone(p, True), b, options[k], only_tap=True)
            return k

        def merge(parts: list[Path], owners: list[int], out: Path) -> None:
            features = {d.slug: read_store_blocks(a.path, [f for f, o in zip(parts, owners) if o == k],
                                                  options[k])[p["tap"]]
                        for k, (d, a) in enumerate(zip(districts, arts))}
            return run(out, features)

        return Blocks(len(work), block, merge, ".npz")

    return [Task(None, "city-index", cat.root / f"city-index-{p['tap']}.h5", params, ["data", "index"], run, blocks)]


#: A stage maker: the tasks of a build context's districts (one or more per district, or of the
#: whole catalog for a catalog stage).
StageMaker = Callable[[BuildContext, list[District]], list[Task]]
#: Stages in order; later capabilities add theirs here. A catalog stage (in CATALOG_STAGES) makes
#: tasks of the whole catalog from every district (only the districts asked for, when optional).
STAGES: dict[str, StageMaker] = {"fetch": fetch_tasks, "patches": patch_tasks, "classifier": classifier_tasks,
                                  "halo": halo_tasks, "index": index_tasks, "retrieval": retrieval_tasks,
                                  "city-index": city_index_tasks}
CATALOG_STAGES = {"classifier", "retrieval", "city-index"}
#: Stages built only when asked for (``--stage``): not part of a default build.
OPTIONAL_STAGES = {"city-index"}
#: A stage that another's tasks read, run before it whenever that one runs: the stores are built
#: on the halo maps.
REQUIRES = {"index": "halo"}
#: Stages that may rightly have nothing to do when asked for: a fetch of local maps only, the
#: halos of districts none of which has a neighbour.
MAY_BE_EMPTY = {"fetch", "halo"}


def build(root: str | Path, *, stages: list[str] | None = None, jobs: int = 1, quiet: bool = True,
          log: Callable[[str], None] | None = None, districts: list[str] | None = None,
          backbone: str | None = None, verify: bool = False, mirrors: dict[str, str] | None = None,
          scheduler: str | None = None, workers: int | None = None, client: Any = None) -> BuildReport:
    """Build every stage (or ``stages``) for every district (or ``districts``) of the catalog at ``root``.

    ``backbone`` overrides the classifier stage's (``vgg16``, the paper's). A recorded file is
    trusted when its size and modification time are those recorded, and hashed (sha256)
    otherwise; ``verify`` hashes every file. A file that no longer matches is rebuilt.
    ``mirrors``: see :func:`fetch_tasks`.

    ``scheduler`` (a ``dask.distributed`` address) or ``workers`` (a new ``LocalCluster`` of that
    many processes) runs the tasks on a cluster, split into blocks (:mod:`catalog.cluster`); the
    files are the same as a one-process build's (float features within float16 rounding), and
    ``jobs`` is then unused. Without either, Dask is never imported. ``client``: a
    ``distributed.Client`` already connected, used as is (and left open).
    """
    unknown = [s for s in stages or [] if s not in STAGES]
    if unknown:
        raise UnknownStage(f"unknown stage {unknown[0]!r}: use {', '.join(STAGES)}")
    ctx = BuildContext(DistrictCatalog.open(root), verify=verify, backbone=backbone, mirrors=dict(mirrors or {}),
                       quiet=quiet)
    if client is not None:
        return _build(ctx, stages, districts, jobs, log, client)
    if scheduler is not None or workers is not None:
        from .cluster import cluster_client

        with cluster_client(scheduler, workers) as client:
            return _build(ctx, stages, districts, jobs, log, client)
    return _build(ctx, stages, districts, jobs, log, None)


def _keep_districts(cat: DistrictCatalog, task: Task) -> None:
    """Refuse to replace a catalog-wide artefact built from districts the new one would leave out
    (``--district`` picking fewer): a seven-district city index is not silently made a one-district one."""
    old = cat.city_artefacts().get(task.key) if task.slug is None else None
    if old is None or not old.path.is_file() or "districts" not in task.params:
        return
    had = set(old.provenance.get("parameters", {}).get("districts") or [])
    lost = sorted(had - set(task.params["districts"]))
    if lost:
        raise CatalogError(f"{old.path.name} was built from {len(had)} districts; this build would drop {', '.join(lost)}: "
                           f"build it for every district (no --district), or remove {old.path.name} first")


def _build(ctx: BuildContext, stages: list[str] | None, districts: list[str] | None, jobs: int,
           log: Callable[[str], None] | None, client: Any) -> BuildReport:
    """Make and run every stage's tasks (see :func:`build`)."""
    t0 = time.perf_counter()
    cat = ctx.catalog
    names = stages or [s for s in STAGES if s not in OPTIONAL_STAGES]
    for stage, before in REQUIRES.items():  # a stage's own inputs, built with it when not asked for
        if stage in names and before not in names:
            names = [*names[:names.index(stage)], before, *names[names.index(stage):]]
    report = BuildReport()
    lock = threading.Lock()
    for stage in names:
        if stage in CATALOG_STAGES:
            picked = [cat.district(s) for s in districts] if districts and stage in OPTIONAL_STAGES else cat.districts()
        else:
            picked = [cat.district(slug) for slug in districts or cat.slugs()]
            for d in picked:
                cat.district_dir(d.slug)
        tasks = STAGES[stage](ctx, picked)
        if stages and not tasks and stage not in MAY_BE_EMPTY:
            raise NothingToBuild(f"stage {stage} has nothing to build from in {cat.root} (its inputs are not built: "
                                 f"run dus build -c {cat.root} first, or the stages before {stage})")
        todo = []
        for t in tasks:
            if cat.up_to_date(t.slug, t.key, t.params, verify=ctx.verify):
                report.skipped.append(f"{t.slug or cat.root.name}/{t.key}")
            else:
                _keep_districts(cat, t)
                todo.append(t)

        def record(task: Task, projection: dict[str, Any] | None) -> str:
            with lock:
                if task.slug is None:
                    cat.record_city(task.key, task.path, task.roles, {"parameters": task.params})
                else:
                    cat.record(task.slug, task.key, task.path, task.roles, {"parameters": task.params},
                               projection=projection)
            return f"{task.slug or cat.root.name}/{task.key}"

        def do(task: Task) -> str:
            interrupts.check()
            return record(task, task.run(task.path))

        first = len(report.built)

        def done(name: str) -> None:
            report.built.append(name)
            if log:
                log(f"[{stage}] {len(report.built) - first}/{len(todo)} {name}")

        if client is not None:
            from .cluster import run_tasks

            run_tasks(client, todo, lambda task, projection: done(record(task, projection)))
            continue
        if jobs <= 1:
            # in the main thread: an interrupt stops the running task itself (its temporary file
            # is removed) and never lands inside a pool's bookkeeping
            for t in todo:
                done(do(t))
            continue
        pool = ThreadPoolExecutor(max_workers=jobs)
        futures = [pool.submit(do, t) for t in todo]
        try:
            for fut in as_completed(futures):
                done(fut.result())
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    report.seconds = time.perf_counter() - t0
    return report
