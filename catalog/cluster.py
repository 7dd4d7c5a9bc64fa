"""``dus build`` on a ``dask.distributed`` cluster: tasks split into blocks, one writer per file.

Imported only when a build names a scheduler or a number of workers; the default build
runs in one process and never imports Dask.

A task that can be split (:class:`catalog.tasks.Blocks`) runs as one Dask task per block of its map (tile
rows of a fetch, consecutive windows of the patch cutter, feature blocks with their halo of
a store), each writing its own *part file* into a scratch folder beside the artefact
(``.NAME.PID.xxxx.part/``, PID the client's), then one merge task, the only writer of the
artefact, builds it from the parts and renames it into place. The client alone writes the
catalog. Every part is written to a temporary name and renamed, so a worker that dies part
way leaves nothing that a retry (Dask reschedules its tasks) or the merge could mistake for
a finished part. The catalog, its maps and the caches must be on a file system every worker
sees (one machine, NFS, a cluster's shared disk).
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import signal
import threading
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from geotiles.files import temp_path

from .errors import ClusterError
from .tasks import Blocks, Task, mirrored

if TYPE_CHECKING:  # pragma: no cover
    from distributed import Client


@contextmanager
def cluster_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Client]:
    """A client of the cluster at ``scheduler`` (``tcp://host:8786``), or of a new
    ``LocalCluster`` of ``workers`` processes with one thread each (closed afterwards)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ClusterError("dask.distributed is not installed: pip install 'dask[distributed]'") from None
    if (scheduler is None) == (workers is None):
        raise ClusterError("give exactly one of a scheduler address and a number of workers")
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ClusterError(f"no Dask scheduler at {scheduler}: {exc}") from None
        try:
            yield client
        finally:
            client.close()
        return
    if workers < 1:  # type: ignore[operator]
        raise ClusterError(f"workers must be >= 1, got {workers}")
    # one thread per worker: the nanny sets OMP/MKL threads to 1, so torch does not oversubscribe.
    # The workers start with Ctrl-C ignored (an ignored signal stays ignored in the processes they
    # start): a terminal's SIGINT reaches the whole process group, and only the client is to act on
    # it, closing the cluster; the cluster's own shutdown chatter is silenced with it.
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if threading.current_thread() is threading.main_thread() \
        else None
    # the processes it starts see this: an interrupted cluster leaves multiprocessing's semaphores
    # to its resource tracker, which would warn of them at exit
    os.environ.setdefault("PYTHONWARNINGS", "ignore:resource_tracker:UserWarning")
    try:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.CRITICAL)
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
    with cluster, Client(cluster) as client:
        yield client


@functools.lru_cache(maxsize=4)
def worker_backbone(name: str, weights: str):
    """One frozen backbone per worker process, shared by the block tasks that run in it."""
    from localize.backbones import load_backbone

    return load_backbone(name, weights)


@functools.lru_cache(maxsize=16)
def worker_provider(spec: str, mirror: str | None = None):
    """One provider per worker process (a synthetic one renders its scene once, not once per block)."""
    return mirrored(spec, mirror)


def run_tasks(client: Client, tasks: list[Task], done: Callable[[Task, dict[str, Any] | None], None]) -> None:
    """Run ``tasks`` on the cluster, blocks first, and call ``done(task, projection)`` on the client
    as each artefact is written. On any error or interrupt every task is cancelled and the part
    folders removed; artefacts already written stay (and were passed to ``done``)."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    finals, folders, every = {}, {}, []
    try:
        for n, t in enumerate(tasks):
            name = f"{t.slug or 'catalog'}-{t.key}-{token}"
            blocks: Blocks | None = t.blocks() if t.blocks else None
            if blocks is None:
                fut = client.submit(t.run, t.path, key=f"dus-{name}", pure=False)
            else:
                folder = folders[n] = temp_path(t.path, suffix="", folder=True)
                parts = [folder / f"{i:05d}{blocks.suffix}" for i in range(blocks.count)]
                results = [client.submit(blocks.run, i, p, key=f"dus-{name}-block-{i}", pure=False)
                           for i, p in enumerate(parts)]
                every.extend(results)
                fut = client.submit(blocks.merge, parts, results, t.path, key=f"dus-{name}-merge", pure=False)
            finals[fut] = n
            every.append(fut)
        for fut in as_completed(list(finals)):
            n = finals[fut]
            projection = fut.result()
            if n in folders:
                shutil.rmtree(folders.pop(n), ignore_errors=True)
            done(tasks[n], projection)
    finally:
        client.cancel(every, force=True)
        for folder in folders.values():
            shutil.rmtree(folder, ignore_errors=True)
