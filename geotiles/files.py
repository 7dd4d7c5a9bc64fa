"""Safe file writing and the cache folders: outputs appear whole or not at all.

Every final file the project writes goes through :func:`atomic_output` (or
:func:`atomic_write_bytes`, built on it): the content is written to a temporary
file in the target's own folder, then renamed over the target, so an interrupt or
an error never leaves a partial file behind.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .errors import NoSpace, OutputError

#: Temporary names: ``.{target name}.{pid}.{random}.part{suffix}``; the pid lets a later run on the
#: same target tell a dead run's leftovers from a live run's work in progress.
_TEMP_RE = r"\.{name}\.(?P<pid>\d+)\.[A-Za-z0-9_]+\.part"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def default_mode(folder: bool = False) -> int:
    """The mode a plain ``open()`` (or ``mkdir``) would give under the current umask."""
    return (0o777 if folder else 0o666) & ~_umask()


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(path: str | Path) -> list[Path]:
    """Remove the temporary files and folders a killed run left beside ``path``; returns them.

    Only names this module makes for ``path`` (``.NAME.PID.xxxx.part...``) whose process is gone.
    """
    path = Path(path)
    pattern = re.compile(_TEMP_RE.format(name=re.escape(path.name)))
    gone = []
    if not path.parent.is_dir():
        return gone
    for p in path.parent.iterdir():
        m = pattern.match(p.name)
        if m and not _alive(int(m["pid"])):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            gone.append(p)
    return gone


def temp_path(path: str | Path, suffix: str | None = None, folder: bool = False) -> Path:
    """Create and return a fresh temporary file (or folder) beside ``path``, with the user's
    normal mode (not ``mkstemp``'s 0600), after removing leftovers of killed runs."""
    path = Path(path)
    remove_stale_temps(path)
    prefix = f".{path.name}.{os.getpid()}."
    sfx = ".part" + (path.suffix if suffix is None else suffix)
    if folder:
        name = tempfile.mkdtemp(prefix=prefix, suffix=sfx, dir=path.parent)
    else:
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=sfx, dir=path.parent)
        os.close(fd)
    os.chmod(name, default_mode(folder))
    return Path(name)


def check_output_path(output: str | Path, overwrite: bool) -> Path:
    """Refuse an output in a missing folder, or an existing file unless ``overwrite``."""
    out = Path(output)
    if not out.parent.is_dir():
        raise OutputError(f"output folder does not exist: {out.parent}")
    if out.exists() and not overwrite:
        raise OutputError(f"output exists: {out} (pass overwrite / --overwrite to replace it)")
    return out


def free_bytes(folder: str | Path) -> int:
    """Bytes free to an unprivileged writer on the file system of ``folder``."""
    st = os.statvfs(folder)
    return st.f_bavail * st.f_frsize


def check_space(path: str | Path, needed_bytes: int) -> None:
    """Refuse to start a write of about ``needed_bytes`` into ``path``'s folder when it lacks the room."""
    folder = Path(path).parent
    free = free_bytes(folder)
    if needed_bytes > free:
        raise NoSpace(f"no space left on {folder}: {Path(path).name} needs about {needed_bytes / 1e6:.1f} MB, "
                      f"{free / 1e6:.1f} MB are free")


def _no_space(exc: BaseException, free: int) -> bool:
    """Whether ``exc`` is a write that found the disk full: OSError ENOSPC, or a library's wrapping
    of it anywhere in its chain, or a write error while under 1 MiB was ``free`` (GDAL says only
    "Write failed")."""
    e: BaseException | None = exc
    while e is not None:
        if getattr(e, "errno", None) == errno.ENOSPC or "No space left on device" in str(e):
            return True
        e = e.__cause__ or e.__context__
    return isinstance(exc, (OSError, RuntimeError)) and free < 1 << 20


@contextmanager
def atomic_output(path: str | Path, suffix: str | None = None, needed_bytes: int | None = None) -> Iterator[Path]:
    """Yield a fresh temporary path beside ``path``; rename it to ``path`` when the block ends.

    The temporary name keeps ``path``'s extension (or ``suffix``), so writers that pick a
    format from the extension (matplotlib, OpenCV, GDAL) still do. If the block raises,
    the temporary file is removed and ``path`` is left as it was. The folder is created
    if missing. ``needed_bytes`` (an estimate of the output's size) is checked against the free
    space first; a disk that fills up during the write is a :class:`~geotiles.errors.NoSpace`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if needed_bytes is not None:
        check_space(path, needed_bytes)
    tmp = temp_path(path, suffix)
    try:
        yield tmp
        if tmp.exists():
            os.chmod(tmp, default_mode())  # writers that replace the file (h5py, GDAL) reset it
        os.replace(tmp, path)
    except BaseException as exc:
        free = free_bytes(path.parent)
        if tmp.is_file():
            os.truncate(tmp, 0)  # its room back now, even while a library still holds it open
        if _no_space(exc, free):
            raise NoSpace(f"no space left on {path.parent} while writing {path.name}: free some space, or write "
                          "elsewhere; nothing was written") from None
        raise
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def temp_folder(path: str | Path) -> Iterator[Path]:
    """A scratch folder beside ``path`` (removed when the block ends, or by the next run if killed)."""
    tmp = temp_path(path, suffix="", folder=True)
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def printable(path: str | Path) -> str:
    """A path as text that prints and encodes anywhere: bytes of a name that is not UTF-8 (Python's
    surrogate escapes) written as ``\\xff``."""
    return str(path).encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name the same existing file (links and relative paths included)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_not_input(outputs: str | Path | Iterable[str | Path], inputs: Iterable[str | Path | None]) -> None:
    """Refuse any output that is one of the inputs, or lies inside an input folder (a folder the
    command reads whole, such as a flight's frames): ``-o INPUT --overwrite`` would destroy it.

    The one rule every command uses for its outputs; ``inputs`` must name what the command reads
    implicitly too (a flight's ``cameras.csv`` and ``poses.geojson``, a catalog's files)."""
    outs = [outputs] if isinstance(outputs, (str, Path)) else list(outputs)
    ins = [Path(i) for i in inputs if i is not None]
    for out in outs:
        o = Path(out).resolve()
        for i in ins:
            r = i.resolve()
            if same_file(out, i) or o == r or (i.is_dir() and r in o.parents):
                raise OutputError(f"output {out} is also an input ({i}): write it somewhere else")


def check_output_dir(out_dir: str | Path, overwrite: bool) -> Path:
    """Refuse an output folder that already holds files unless ``overwrite`` (same rule as files)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"output folder is a file: {out}")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputError(f"output folder is not empty: {out} (pass --overwrite to replace its files)")
    return out


def finite_json(value: Any) -> Any:
    """``value`` with every NaN/inf float (numpy's too) made None, and numpy scalars made Python's."""
    if isinstance(value, dict):
        return {str(k): finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    if hasattr(value, "item") and hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if hasattr(value, "tolist") and hasattr(value, "dtype"):
        return finite_json(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps_json(value: Any, **kwargs: Any) -> str:
    """Strict JSON (RFC 8259): non-finite numbers become null, never ``NaN``."""
    return json.dumps(finite_json(value), allow_nan=False, **kwargs)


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
