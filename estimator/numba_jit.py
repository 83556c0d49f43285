"""One way to compile the project's numba kernels (``estimator/double_integrator/split_ci_kernel.py``,
``sim/plants/mujoco/drive_kernel.py``, ``sim/sensors/lidar_kernel.py``).

``njit`` with numpy's error model, so that ``x / 0`` gives inf or NaN as in the numpy paths the kernels must
match, cached next to the source (or in the user's cache folder). Where neither can be written (a read-only
install), numba refuses the cache when the function is decorated; the kernel is then compiled again in each
process instead (about a second).
"""

from __future__ import annotations

from numba import njit


def jit_cached(function):
    """``function`` compiled with ``njit(cache=True, error_model="numpy")``, uncached if no cache can be kept."""
    try:
        return njit(cache=True, error_model="numpy")(function)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return njit(error_model="numpy")(function)
