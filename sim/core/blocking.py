"""A long C call that Ctrl-C can still stop: run in a worker thread while the main thread waits in slices.

Python runs a signal handler in the main thread between bytecodes, so while the main thread is inside one long
C call (LAPACK's dense eigenvalues of a 5,000-agent formation take minutes) SIGINT and SIGTERM wait for it to
return. :func:`interruptible` makes the call in a daemon thread (numpy releases the GIL in LAPACK) and joins it
``SLICE_S`` at a time: an interrupt raises ``KeyboardInterrupt`` in the main thread within a slice, and the
abandoned call ends with the process.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")
SLICE_S = 0.1  # [s] longest wait between two looks at a pending interrupt


def interruptible(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)``, made in a daemon thread; its exception is raised here, and an interrupt stops the wait."""
    out: dict[str, Any] = {}

    def call() -> None:
        try:
            out["value"] = fn(*args)
        except BaseException as err:  # handed to the caller's thread
            out["error"] = err

    worker = threading.Thread(target=call, name=getattr(fn, "__name__", "call"), daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(SLICE_S)
    if "error" in out:
        raise out["error"]
    return out["value"]
