"""The switch of the compiled (numba) kernels of the MuJoCo closed loop's hot paths.

``drive_kernel.py`` (the drive tick, on MjData's arrays, and the heading sensors' arithmetic) and
``sim/sensors/lidar_kernel.py`` (the lidar's ray plan and circle fits) give the numpy paths' bits at a fraction
of their per-call cost (``tests/test_compiled_kernels.py``): they take about a third of the paper10_mujoco
loop's time off what it spends besides physics (``bench/README.md``). The price is numba's memory: importing
it and loading the kernels from its cache add about 100 MB to the peak RSS of a ``cdcl run``
(paper10_mujoco: 405 against 300 MB with its outputs, 250 against 150 MB without; compiling them, on a fresh
clone's first run, costs more).

The environment variable ``CDCL_COMPILED`` chooses: ``1`` (or unset) the kernels, ``0`` the plant's and the
lidar's paths in numpy, which then do not import numba (the split-CI estimators' kernel,
``estimator/double_integrator/split_ci_kernel.py``, is not governed by this switch: it is always compiled). Being the
environment's, the choice reaches the local worker processes of ``cdcl tstar`` and ``cdcl montecarlo`` too,
but not Dask workers on other machines (``--scheduler``), which read their own. Any other value is refused
before a run starts (``check_environment``, called by ``sim.compose.check_run_size``: one line,
exit 2). In Python, ``ENABLED`` may also be set directly, before the plant and the lidar are built; that
reaches this process only.

The drive tick's headings (arctan2, cosine, sine) and the ray plan (arcsin, arctan2) call the C library's
functions. numpy's are the C library's on this project's x86-64 machines, but numpy brings its own SIMD
versions on some CPUs (AVX-512 builds), which can differ in the last bit: :func:`numpy_math_is_libm` checks,
once per process, and where it fails those two kernels stand aside and numpy does the work, so the bits stay
numpy's everywhere.
"""

from __future__ import annotations

import functools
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
        f"environment variable {VARIABLE}={text!r}: expected 1 (the compiled kernels, the default) or 0 (the "
        "MuJoCo plant's and lidar's hot paths in numpy)"
    )


ENABLED, _ERROR = _from_environment()


def check_environment() -> str | None:
    """The one-line message for a bad ``CDCL_COMPILED`` (read at import), or None when it is 0, 1 or unset."""
    return _ERROR


@functools.cache
def numpy_math_is_libm() -> bool:
    """Whether numpy's float64 ``arctan2``, ``arcsin``, ``cos`` and ``sin`` give the C library's bits here (what
    the compiled kernels call), on 4,096 values each: a SIMD version differs on a good share of any sample."""
    import math

    import numpy as np

    rng = np.random.default_rng(20261217)
    y, x = rng.normal(size=(2, 4096))
    a, u = np.arctan2(y, x), rng.uniform(-1.0, 1.0, 4096)
    pairs = ((a, [math.atan2(p, q) for p, q in zip(y.tolist(), x.tolist(), strict=True)]),
             (np.arcsin(u), [math.asin(v) for v in u.tolist()]), (np.cos(a), [math.cos(v) for v in a.tolist()]),
             (np.sin(a), [math.sin(v) for v in a.tolist()]))  # fmt: skip
    return all(np.array_equal(got, np.array(want)) for got, want in pairs)
