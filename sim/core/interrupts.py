"""Ctrl-C and SIGTERM that cannot be lost: a process-wide flag behind the ``KeyboardInterrupt``.

Python delivers a signal by raising in whatever code runs at that moment. When that code is a callback called
from C (numba's JIT compiler calls ctypes callbacks while it compiles the lidar's kernels, for example), the
exception is printed as "Exception ignored" and dropped, and the run goes on as if nothing happened. So the
handlers :func:`install` sets also raise a flag that stays up: the episode loop (:func:`check` each step) and
a run folder's commit look at it, so an interrupt that was swallowed still stops the run and nothing is
written. The unraisable hook stays quiet about a dropped ``KeyboardInterrupt`` (the flag carries it) and,
once the flag is up, about the destructors of objects the interrupt left half built (llvmlite's, at exit):
the user asked to stop and is told "interrupted", not a page of other people's tracebacks.
"""

from __future__ import annotations

import ctypes
import signal
import sys
import threading
from typing import Any

_raised = threading.Event()


def _handler(signum: int, frame: Any) -> None:
    _raised.set()
    raise KeyboardInterrupt


def _quiet_about_interrupts(info: Any) -> None:
    if isinstance(info.exc_value, KeyboardInterrupt) or _raised.is_set():
        return  # the flag carries the interrupt; what follows it is the fallout of half-built objects
    sys.__unraisablehook__(info)


def install() -> None:
    """SIGINT and SIGTERM raise ``KeyboardInterrupt`` and leave the flag up (call from the main thread)."""
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    sys.unraisablehook = _quiet_about_interrupts


def pending() -> bool:
    """Whether an interrupt arrived since :func:`install` (or the last :func:`clear`)."""
    return _raised.is_set()


def check() -> None:
    """Raise ``KeyboardInterrupt`` when an interrupt arrived, even one whose exception was dropped."""
    if _raised.is_set():
        raise KeyboardInterrupt


def handled() -> None:
    """Tell the interpreter the interrupt was handled, so the process exits with the code it returns (130).

    CPython 3.11 marks an interrupt "unhandled" when a ``KeyboardInterrupt`` leaves any ``exec`` or ``eval`` of
    a string (numba compiles the functions it generates that way) and, at the end of ``python -m``, kills
    itself with SIGINT (exit -2 to its parent) whatever the program did with the exception afterwards (the
    exit-on-uncaught-Ctrl-C rule of bpo-1054041, meant for interrupts nobody caught). The mark is a C global
    of 3.11; where it is not there (another version), nothing is done.
    """
    try:
        ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt").value = 0
    except (ValueError, AttributeError):
        pass


def clear() -> None:
    """Lower the flag (for a library caller that handled the interrupt and goes on)."""
    _raised.clear()
