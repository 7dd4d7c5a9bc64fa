"""Interrupts that are not lost: Ctrl-C (SIGINT) remembered as well as raised.

Python raises :class:`KeyboardInterrupt` where the main thread happens to be; if that is
inside a callback from C (a GDAL or HDF5 hook, a destructor), the exception is printed
and swallowed. Long loops (``dus build``'s tasks) call :func:`check` between steps, so an
interrupt stops them at the next step at the latest.
"""

from __future__ import annotations

import signal
import threading

_requested = threading.Event()


def _handler(signum, frame) -> None:
    _requested.set()
    raise KeyboardInterrupt


def install() -> None:
    """Remember SIGINT (and raise :class:`KeyboardInterrupt`, as Python does); main thread only.
    A new install forgets an earlier run's interrupt."""
    _requested.clear()
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _handler)


def check() -> None:
    """Raise :class:`KeyboardInterrupt` if an interrupt was requested since :func:`install`."""
    if _requested.is_set():
        raise KeyboardInterrupt
