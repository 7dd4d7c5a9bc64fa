"""PyTorch datasets over patch files (see :mod:`geotiles.patches` for the layout).

Files are opened lazily, once per worker process, so a ``DataLoader`` with
several workers never shares an HDF5 handle across a fork.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import h5py
import numpy as np

from .errors import InvalidParameter, PatchFileError, first_line

_FIELDS = ("row", "col", "x", "y", "cx", "cy", "lon", "lat", "source", "split")


class PatchDataset:
    """Samples as dicts from one or more patch files.

    Parameters
    ----------
    paths:
        One patch file or several (their districts are matched by name).
    split:
        ``"train"``, ``"val"`` or None for every patch.
    transform:
        Called on each sample dict (``image`` as an (H, W, 3) uint8 array) before the
        image becomes a (3, H, W) uint8 tensor, e.g. :class:`geotiles.augment.Augment`.
    classes:
        District names in label order; default: the names in the files, in order of appearance.

    Each sample: ``image`` (uint8 tensor, 3 x H x W), ``label`` (int), ``district`` (str),
    ``x``/``y`` (upper-left corner, map CRS), ``cx``/``cy`` (centre), ``lon``/``lat`` (centre,
    degrees), ``row``/``col`` (pixels in the source map), ``source``, ``split``, ``index``.
    """

    def __init__(self, paths: str | Path | Sequence[str | Path], split: str | None = None,
                 transform: Callable[[dict], dict] | None = None, classes: Sequence[str] | None = None,
                 as_tensor: bool = True) -> None:
        self.paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
        self.transform, self.as_tensor = transform, as_tensor
        want = {None: None, "train": 0, "val": 1}
        if split not in want:
            raise InvalidParameter(f"split must be 'train', 'val' or None, got {split!r}")
        index, names, fields = [], [], {}
        for fi, p in enumerate(self.paths):
            try:
                with h5py.File(p, "r") as h5:
                    file_names = [str(n) for n in h5.attrs["district_names"]]
                    labels = h5["label"][:]
                    sides = h5["split"][:]
                    fields[fi] = {k: h5[k][:] for k in _FIELDS}
            except (OSError, KeyError) as exc:
                raise PatchFileError(f"{p} is not a patch file (make one with dus patches): {exc}") from exc
            if len(labels) and (labels.min() < 0 or labels.max() >= len(file_names)):
                raise PatchFileError(f"{p} is damaged: labels run from {labels.min()} to {labels.max()} for "
                                     f"{len(file_names)} district names; rebuild it with dus patches")
            names += [n for n in file_names if n not in names]
            rows = np.arange(len(labels)) if want[split] is None else np.nonzero(sides == want[split])[0]
            index += [(fi, int(r), file_names[labels[r]]) for r in rows]
        self.classes = list(classes) if classes is not None else names
        missing = {n for _, _, n in index} - set(self.classes)
        if missing:
            raise InvalidParameter(f"districts {sorted(missing)} are not among classes {self.classes}")
        self._index = index
        self._fields = fields
        self._files: dict[int, h5py.File] = {}
        self._pid = None

    def __len__(self) -> int:
        return len(self._index)

    @property
    def rows(self) -> np.ndarray:
        """Every sample's row in its patch file (N,) int64."""
        return np.array([r for _, r, _ in self._index], np.int64)

    @property
    def labels(self) -> np.ndarray:
        """Class index of every sample."""
        return np.array([self.classes.index(n) for _, _, n in self._index], np.int64)

    def _file(self, fi: int) -> h5py.File:
        if self._pid != os.getpid():  # a new worker: never reuse a parent's handles
            self._files, self._pid = {}, os.getpid()
        if fi not in self._files:
            self._files[fi] = h5py.File(self.paths[fi], "r")
        return self._files[fi]

    def image(self, i: int) -> np.ndarray:
        """The (H, W, 3) uint8 patch of sample ``i``, no transform; a damaged chunk (its checksum
        fails) or file is a :class:`PatchFileError`."""
        fi, r, _ = self._index[i]
        try:
            return self._file(fi)["patches"][r]
        except (OSError, KeyError) as exc:
            raise PatchFileError(f"{self.paths[fi]} is damaged (patch {r}): {first_line(exc)}; rebuild it with "
                                 "dus patches") from None

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        fi, r, name = self._index[i]
        f = self._fields[fi]
        sample = {"image": self.image(i), "label": self.classes.index(name), "district": name, "index": i}
        for k in _FIELDS:
            v = f[k][r]
            sample[k] = float(v) if k in ("x", "y", "cx", "cy", "lon", "lat") else int(v)
        if self.transform is not None:
            sample = self.transform(sample)
        if self.as_tensor:
            import torch

            sample["image"] = torch.from_numpy(np.ascontiguousarray(sample["image"].transpose(2, 0, 1)))
        return sample

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_files"], state["_pid"] = {}, None
        return state

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}
