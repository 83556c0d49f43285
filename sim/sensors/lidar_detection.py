"""Detection for the lidar: a scan's hits turned into the robots each robot sees, by circle fits.

Why its own module: what the rays hit (``sim/sensors/lidar_rays.py``) and what the filters are told
(``sim/sensors/lidar.py``) are separate jobs; this one is plain array arithmetic, no MuJoCo call.

Hits on another robot's chassis cylinder are grouped by (observer, target) and the centre of the circle of
known radius [m] through them is fitted by Gauss-Newton least squares (vectorised over all pairs at once;
compiled in ``sim/sensors/lidar_kernel.py``, the same bits), in the observer's sensor frame (x forward).
With fewer than ``min_hits`` hits a target is not reported. :class:`Detections` holds, for M detected
pairs, the (M,) observer and target rows, the (M, 2) fitted centres [m] and the (M,) hit counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.plants.mujoco import compiled
from sim.sensors.lidar_rays import Scan

FIT_ITERATIONS = 4  # Gauss-Newton steps: from the start below, exact hits are then fitted to < 1e-9 m
FIT_DAMPING = 1e-12  # [m^2] Levenberg term for pairs whose hits barely span the circle


@dataclass(frozen=True)
class Detections:
    """Robots found in a scan.

    Attributes
    ----------
    observer, target : (M,) int
        Robot rows, sorted by (observer, target).
    centre : (M, 2) float, [m]
        Fitted centre of the target's chassis circle in the observer's sensor frame (x forward).
    hits : (M,) int
        Rays that hit the target.
    """

    observer: NDArray[np.int64]
    target: NDArray[np.int64]
    centre: NDArray[np.float64]
    hits: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.observer.size)


def fit_circle_centres(
    points: NDArray[np.float64], counts: NDArray[np.int64], radius: float, iterations: int = FIT_ITERATIONS
) -> NDArray[np.float64]:
    """Least-squares centres of circles of known ``radius`` through groups of points, all at once.

    Minimises ``Σ_k (|p_k - c_j| - radius)²`` over the points of each group j by Gauss-Newton, started
    ``radius`` behind the group's mean as seen from the origin (the observer sees the near side).

    Parameters
    ----------
    points : (H, 2) float, [m]
        Points in the observer's frame (the observer at the origin), grouped: the first ``counts[0]``
        belong to circle 0, the next ``counts[1]`` to circle 1, ...
    counts : (P,) int
        Points per circle, each >= 2.
    radius : float, [m]
    iterations : int

    Returns
    -------
    (P, 2) float, [m]
    """
    return _fit_circles(points, counts, np.cumsum(counts) - counts, radius, iterations)


FIT_DAMPING_ROW = np.array([FIT_DAMPING, FIT_DAMPING, 0.0, 0.0, 0.0])  # added to the sums (a, c, b, gx, gy)


def _fit_circles(
    points: NDArray[np.float64], counts: NDArray[np.int64], starts: NDArray[np.int64], radius: float,
    iterations: int,
) -> NDArray[np.float64]:  # fmt: skip
    """:func:`fit_circle_centres` with the groups' first rows ``starts`` given: compiled
    (``sim/sensors/lidar_kernel.py``, the same bits) when ``sim.plants.mujoco.compiled.ENABLED``."""
    if compiled.ENABLED and points.dtype == np.float64 and counts.dtype == np.int64 and starts.dtype == np.int64:
        from sim.sensors import lidar_kernel

        centre, scratch = np.empty((counts.size, 2)), np.empty((points.shape[0], 5))
        if lidar_kernel.fit_circles(points, counts, starts, float(radius), int(iterations), FIT_DAMPING, centre,
                                    scratch):  # fmt: skip
            return centre
    mean = np.add.reduceat(points, starts, axis=0) / counts[:, None]
    centre = mean * (1.0 + radius / np.hypot(mean[:, 0], mean[:, 1]))[:, None]
    group = np.repeat(np.arange(counts.size), counts)  # circle of each point
    # the normal equations' terms per point, columns: jx², jy², jx jy, jx r, jy r (r the residual)
    terms = np.empty((points.shape[0], 5))
    squares, cross, gradient = terms[:, :2], terms[:, 2:3], terms[:, 3:]
    step = np.empty((counts.size, 2))
    step_x, step_y = step[:, 0], step[:, 1]
    for _ in range(iterations):
        d = points - centre[group]  # (H, 2)
        rho = np.hypot(d[:, 0], d[:, 1])
        jac = d / -rho[:, None]  # ∂|p - c| / ∂c, (H, 2)
        np.multiply(jac, jac, out=squares)
        np.multiply(jac[:, :1], jac[:, 1:], out=cross)
        np.multiply(jac, (rho - radius)[:, None], out=gradient)
        a, c, b, gx, gy = (np.add.reduceat(terms, starts, axis=0) + FIT_DAMPING_ROW).T
        np.subtract(c * gx, b * gy, out=step_x)
        np.subtract(a * gy, b * gx, out=step_y)
        centre = centre - step / (a * c - b * b)[:, None]
    return centre


EMPTY_ROWS = np.empty(0, dtype=np.int64)


def detect_hits(
    obs: NDArray[np.int64], ray: NDArray[np.int64], target: NDArray[np.int64], dist: NDArray[np.float64],
    n: int, directions: NDArray[np.float64], radius: float, min_hits: int,
) -> tuple[Detections, NDArray[np.int64]]:  # fmt: skip
    """:func:`detect_robots` of the hits ``(obs, ray)`` (in scan order: by observer, then ray) on robot rows
    ``target`` at distances ``dist``, and the detections' keys ``observer * n + target``."""
    key = obs * n + target
    order = np.argsort(key, kind="stable")
    key, ray, dist = key[order], ray[order], dist[order]
    hits = key.size
    if hits == 0:
        return Detections(EMPTY_ROWS, EMPTY_ROWS, np.empty((0, 2)), EMPTY_ROWS), EMPTY_ROWS
    first = np.empty(hits, dtype=bool)  # first hit of each (observer, target)
    first[0] = True
    np.not_equal(key[1:], key[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    counts = np.empty(starts.size, dtype=np.int64)
    counts[:-1] = starts[1:] - starts[:-1]
    counts[-1] = hits - starts[-1]
    pairs = key[starts]
    if np.count_nonzero(counts < min_hits):
        keep = counts >= min_hits
        hit_kept = np.repeat(keep, counts)
        ray, dist, pairs, counts = ray[hit_kept], dist[hit_kept], pairs[keep], counts[keep]
        if pairs.size == 0:
            return Detections(EMPTY_ROWS, EMPTY_ROWS, np.empty((0, 2)), EMPTY_ROWS), EMPTY_ROWS
        starts = np.cumsum(counts) - counts
    points = dist[:, None] * directions[ray, :2]  # sensor frame, (H, 2)
    centre = _fit_circles(points, counts, starts, radius, FIT_ITERATIONS)
    return Detections(pairs // n, pairs % n, centre, counts), pairs


def detect_robots(scan: Scan, geom_robot: NDArray[np.int64], radius: float, min_hits: int = 2) -> Detections:
    """Robots in ``scan``: hits grouped per (observer, target), circle of ``radius`` [m] fitted to each.

    Parameters
    ----------
    scan : Scan
    geom_robot : (ngeom,) int
        Robot row of each chassis geom, -1 for every other geom (``Physics.geom_robot``).
    radius : float, [m]
        Chassis radius.
    min_hits : int
        Targets hit by fewer rays are not reported (>= 2: one point does not fix a centre).
    """
    if min_hits < 2:
        raise ValueError(f"min_hits must be >= 2, got {min_hits}")
    n = scan.dist.shape[0]
    target = np.append(geom_robot, -1)[scan.geom]  # a miss (geom -1) reads the appended -1
    obs, ray = np.nonzero(target >= 0)
    return detect_hits(obs, ray, target[obs, ray], scan.dist[obs, ray], n, scan.directions, radius, min_hits)[0]
