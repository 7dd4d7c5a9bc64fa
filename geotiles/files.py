"""Safe file writing and the cache folders: outputs appear whole or not at all.

Every final file the project writes goes through :func:`atomic_output` (or
:func:`atomic_write_bytes`, built on it): the content is written to a temporary
file in the target's own folder, then renamed over the target, so an interrupt or
an error never leaves a partial file behind.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import OutputError


def check_output_path(output: str | Path, overwrite: bool) -> Path:
    """Refuse an output in a missing folder, or an existing file unless ``overwrite``."""
    out = Path(output)
    if not out.parent.is_dir():
        raise OutputError(f"output folder does not exist: {out.parent}")
    if out.exists() and not overwrite:
        raise OutputError(f"output exists: {out} (pass overwrite / --overwrite to replace it)")
    return out


@contextmanager
def atomic_output(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a fresh temporary path beside ``path``; rename it to ``path`` when the block ends.

    The temporary name keeps ``path``'s extension (or ``suffix``), so writers that pick a
    format from the extension (matplotlib, OpenCV, GDAL) still do. If the block raises,
    the temporary file is removed and ``path`` is left as it was. The folder is created
    if missing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix,
                                dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode())


def atomic_copy(src: str | Path, dst: str | Path) -> None:
    """Copy the file ``src`` to ``dst`` atomically."""
    with atomic_output(dst) as tmp:
        shutil.copyfile(src, tmp)


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def cache_dir(kind: str) -> Path:
    """The project's cache folder for ``kind`` (``tiles``, ``weights``).

    ``$DUS_CACHE_DIR/KIND``, else ``$XDG_CACHE_HOME/dus/KIND``, else ``~/.cache/dus/KIND``.
    """
    if os.environ.get("DUS_CACHE_DIR"):
        return Path(os.environ["DUS_CACHE_DIR"]) / kind
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "dus" / kind
