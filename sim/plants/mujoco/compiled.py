"""The switch of the compiled (numba) kernels of the MuJoCo closed loop's hot paths.

``drive_kernel.py`` (the drive tick, on MjData's arrays, and the heading sensors' arithmetic) and
``sim/sensors/lidar_kernel.py`` (the lidar's ray plan and circle fits) give the numpy paths' bits at a fraction
of their per-call cost (``tests/test_compiled_kernels.py``): they take about a third of the paper10_mujoco
loop's time off what it spends besides physics (``bench/README.md``). The price is numba's memory: importing
it and loading the kernels from its cache add about 100 MB to the peak RSS of a ``cdcl run``
(paper10_mujoco: 405 against 300 MB with its outputs, 250 against 150 MB without; compiling them, on a fresh
clone's first run, costs more).

The environment variable ``CDCL_COMPILED`` chooses: ``1`` (or unset) the kernels, ``0`` every path in numpy,
without importing numba. Being the environment's, the choice reaches the worker processes of ``cdcl tstar``
and ``cdcl montecarlo`` too. Any other value is refused before a run starts (``check_environment``, called by
``sim.scenario.build.check_run_size``: one line, exit 2). In Python, ``ENABLED`` may also be set directly,
before the plant and the lidar are built; that reaches this process only.
"""

from __future__ import annotations

import os

VARIABLE = "CDCL_COMPILED"


def _from_environment() -> tuple[bool, str | None]:
    """``ENABLED`` from :data:`VARIABLE`, and the message for a value that is neither 0 nor 1 (None if fine)."""
    text = os.environ.get(VARIABLE)
    value = "" if text is None else text.strip()
    if value in ("", "1"):
        return True, None
    if value == "0":
        return False, None
    return True, (
        f"environment variable {VARIABLE}={text!r}: expected 1 (the compiled kernels, the default) or 0 (every "
        "hot path in numpy)"
    )


ENABLED, _ERROR = _from_environment()


def check_environment() -> str | None:
    """The one-line message for a bad ``CDCL_COMPILED`` (read at import), or None when it is 0, 1 or unset."""
    return _ERROR
