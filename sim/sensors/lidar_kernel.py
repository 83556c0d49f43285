"""The lidar's circle fits (``sim/sensors/lidar.py``, ``_fit_circles``) and ray plan (``Lidar._plan_at``),
compiled.

Four Gauss-Newton rounds over every (observer, target) pair of a scan are some eighty numpy calls on arrays
of a few dozen hits; at 10 scans per simulated second that was a sixth of the lidar's cost in the MuJoCo
closed loop (``bench/bench_mujoco_episode.py``). :func:`fit_circles` is the same arithmetic in the same
order, so its centres are numpy's bits: numba compiles ``+ - * /`` to the IEEE operations numpy performs
(no fast-math, no fused multiply-add) and ``hypot`` to the same C library call, and the group sums
reproduce ``np.add.reduceat``'s order (the first row plus numpy's pairwise sum of the rest, see
:func:`_pairwise`). Groups of more than ``PAIRWISE_BLOCK + 1`` hits (a target almost touching its observer)
are left to numpy: the kernel returns False. :func:`plan_rays` is the ray plan's two dozen calls per scan
(which rays can reach a candidate's bounding sphere, and how far each robot's rays must see) in one.
``CDCL_COMPILED=0`` (``sim.plants.mujoco.compiled``) runs both in numpy.

Compiled on first use and cached next to this file (or in the user's cache folder); where neither can be
written, each process compiles it again (about a second).
"""

from __future__ import annotations

import numpy as np

from estimator.numba_jit import jit_cached as _jit

PAIRWISE_BLOCK = 128  # numpy's PW_BLOCKSIZE: up to this many terms its pairwise sum is not split


@_jit
def _pairwise(a, start, n, col):
    """numpy's pairwise sum of ``a[start:start + n, col]`` for ``n <= PAIRWISE_BLOCK`` (``pairwise_sum``
    of numpy's ``loops_utils.h``): a plain loop from 0 below 8 terms, else 8 interleaved partial sums."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[start + i, col]
        return res
    r0, r1, r2, r3 = a[start, col], a[start + 1, col], a[start + 2, col], a[start + 3, col]
    r4, r5, r6, r7 = a[start + 4, col], a[start + 5, col], a[start + 6, col], a[start + 7, col]
    i = 8
    end = n - n % 8
    while i < end:
        k = start + i
        r0 += a[k, col]
        r1 += a[k + 1, col]
        r2 += a[k + 2, col]
        r3 += a[k + 3, col]
        r4 += a[k + 4, col]
        r5 += a[k + 5, col]
        r6 += a[k + 6, col]
        r7 += a[k + 7, col]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[start + i, col]
        i += 1
    return res


@_jit
def _group_sum(a, start, count, col):
    """``np.add.reduceat(a, starts, axis=0)[j, col]`` of the group at ``start`` with ``count`` rows."""
    if count == 1:
        return a[start, col]
    return a[start, col] + _pairwise(a, start + 1, count - 1, col)


@_jit
def fit_circles(points, counts, starts, radius, iterations, damping, centre, terms):
    """``_fit_circles(points, counts, starts, radius, iterations)`` into ``centre`` (P, 2); ``terms`` (H, 5)
    is scratch. ``damping`` is ``FIT_DAMPING``. Returns False, having fitted nothing, when a group is too
    large for :func:`_pairwise`."""
    n_groups = counts.size
    for j in range(n_groups):
        if counts[j] > PAIRWISE_BLOCK + 1:
            return False
    for j in range(n_groups):
        s, m = starts[j], counts[j]
        mx, my = _group_sum(points, s, m, 0) / m, _group_sum(points, s, m, 1) / m
        f = 1.0 + radius / np.hypot(mx, my)
        centre[j, 0], centre[j, 1] = mx * f, my * f
    for _ in range(iterations):
        for j in range(n_groups):
            cx, cy = centre[j, 0], centre[j, 1]
            for i in range(starts[j], starts[j] + counts[j]):
                dx, dy = points[i, 0] - cx, points[i, 1] - cy
                rho = np.hypot(dx, dy)
                jx, jy = dx / -rho, dy / -rho
                res = rho - radius
                terms[i, 0] = jx * jx
                terms[i, 1] = jy * jy
                terms[i, 2] = jx * jy
                terms[i, 3] = jx * res
                terms[i, 4] = jy * res
        for j in range(n_groups):
            s, m = starts[j], counts[j]
            a = _group_sum(terms, s, m, 0) + damping
            c = _group_sum(terms, s, m, 1) + damping
            b = _group_sum(terms, s, m, 2) + 0.0
            gx = _group_sum(terms, s, m, 3) + 0.0
            gy = _group_sum(terms, s, m, 4) + 0.0
            det = a * c - b * b
            centre[j, 0] = centre[j, 0] - (c * gx - b * gy) / det
            centre[j, 1] = centre[j, 1] - (a * gy - b * gx) / det
    return True


@_jit
def plan_rays(robot, geom, geom_xpos, origin, rot, rbound, rays, max_range, with_cutoff, needed, cutoff):
    """``Lidar._plan_at``'s arithmetic for the candidates ``(robot, geom)``: marks ``needed`` (N, rays), which
    must come in all False, and, with ``with_cutoff``, raises ``cutoff`` (N,), which must come in zero.

    The same operations in the same order as the numpy path, so the needed rays and the cutoffs are its bits:
    the sensor-frame offset sums ``einsum``'s three products in index order from zero, ``hypot``, ``arcsin`` and
    ``arctan2`` are the C library's, and ``|local|`` adds its squares left to right as ``np.add.reduce`` does
    below eight terms. Returns False, having marked nothing, when an input, or the offset or its squared
    length, is not finite (NaN, inf or an overflow; every input enters that length): the numpy path then gives
    NaN's own answer. ``Lidar._plan_at`` calls it only where numpy's ``arcsin`` and ``arctan2`` are the C
    library's (``compiled.numpy_math_is_libm``)."""
    spacing = rays / (2.0 * np.pi)
    for m in range(robot.size):
        i, g = robot[m], geom[m]
        gx, gy, gz = geom_xpos[g, 0] - origin[i, 0], geom_xpos[g, 1] - origin[i, 1], geom_xpos[g, 2] - origin[i, 2]
        x = 0.0 + gx * rot[i, 0, 0] + gy * rot[i, 1, 0] + gz * rot[i, 2, 0]  # from zero, as einsum: no -0
        y = 0.0 + gx * rot[i, 0, 1] + gy * rot[i, 1, 1] + gz * rot[i, 2, 1]
        z = 0.0 + gx * rot[i, 0, 2] + gy * rot[i, 1, 2] + gz * rot[i, 2, 2]
        if not (np.isfinite(x * x + y * y + z * z) and np.isfinite(rbound[g])):
            needed[:] = False  # what earlier candidates marked: nothing is handed back half done
            cutoff[:] = 0.0
            return False
        h = np.hypot(x, y)
        rb = rbound[g]
        if h - rb > max_range:
            continue
        if h <= rb:  # the sphere surrounds the sensor's axis: any ray may hit it
            lo, count = 0, rays
        else:
            half = np.arcsin(min(rb / max(h, 1e-12), 1.0)) * spacing
            phi = np.arctan2(y, x) * spacing
            lo = np.int64(np.ceil(phi - half - 1e-9))
            count = np.int64(np.floor(phi + half + 1e-9)) - lo + 1
            if count <= 0:
                continue
        for j in range(count):
            needed[i, (lo + j) % rays] = True
        if with_cutoff:
            reach = min(np.sqrt(x * x + y * y + z * z) + rb + 1e-9, max_range)
            if reach > cutoff[i]:
                cutoff[i] = reach
    return True
