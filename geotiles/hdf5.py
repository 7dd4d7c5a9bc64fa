"""HDF5 files written safely, and datasets with per-chunk checksums.

:func:`hdf5_writer` opens a new file so that a write that fails (the disk full) fails once, as
an exception, and leaves nothing behind: HDF5 would otherwise keep trying to flush its caches
into the full file as its objects are freed, and crash the process at exit.

Every dataset a stage writes (patch files, feature stores, city indexes) goes through
:func:`checked_dataset`, which chunks it and turns on HDF5's Fletcher-32 filter: a damaged
chunk fails its read instead of being used (h5py raises ``OSError``, which each reader turns
into its own typed error).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np


def checked_dataset(group: h5py.Group, name: str, data=None, *, shape=None, dtype=None, chunks=True,
                    **kwargs) -> h5py.Dataset:
    """``group.create_dataset`` with Fletcher-32 checksums (chunked; ``chunks=True`` lets h5py choose).
    A scalar or empty dataset, which HDF5 cannot chunk, is written plain."""
    arr = None if data is None else np.asarray(data)
    size_shape = arr.shape if arr is not None else shape
    if size_shape is None or len(size_shape) == 0 or int(np.prod(size_shape)) == 0:
        return group.create_dataset(name, data=arr, shape=shape, dtype=dtype, **kwargs)
    return group.create_dataset(name, data=arr, shape=shape, dtype=dtype, chunks=chunks, fletcher32=True, **kwargs)


@contextmanager
def hdf5_writer(path: str | Path) -> Iterator[h5py.File]:
    """A new HDF5 file at ``path`` for writing, closed when the block ends. If the block or the
    close fails, the file's descriptor is pointed at the null device before HDF5 is let go of it,
    so the flushes still pending succeed (into nothing) and the exception is all that remains;
    the caller removes the file (:func:`geotiles.files.atomic_output` does)."""
    h5 = h5py.File(path, "w")
    fd = h5.id.get_vfd_handle()
    try:
        yield h5
        h5.close()
    except BaseException:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, fd)
        finally:
            os.close(null)
        try:
            h5.close()
        except Exception:  # noqa: BLE001 - already failing: the first error is the one to report
            pass
        raise
