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


# ----------------------------------------------------------------------------------------------------------
# unlabelled returns: blobs of adjacent rays, one circle each ([sensor] association = "gated")

FIT_TOLERANCE = 0.01  # [m] largest |distance to the fitted centre - radius| of a blob's hits that is one robot


@dataclass(frozen=True)
class Blobs:
    """Robots found in a scan without knowing which: blobs of adjacent hit rays, each fitted with one circle.

    Attributes
    ----------
    observer : (B,) int
        Observing robot row of each delivered blob, sorted by observer, then by the blob's lowest ray index.
    centre : (B, 2) float, [m]
        Fitted chassis centre in the observer's sensor frame (x forward).
    hits : (B,) int
        Rays in the blob.
    member : (H,) int
        For each hit given to :func:`segment_blobs`, the delivered blob it belongs to, -1 for none (a blob of
        fewer than ``min_hits`` rays, or one the circle does not fit).
    rejected : int
        Blobs of at least ``min_hits`` rays left out because one circle of the chassis radius does not fit them
        to ``tolerance`` (two robots seen as one, typically).
    """

    observer: NDArray[np.int64]
    centre: NDArray[np.float64]
    hits: NDArray[np.int64]
    member: NDArray[np.int64]
    rejected: int

    def __len__(self) -> int:
        return int(self.observer.size)


def segment_blobs(
    obs: NDArray[np.int64], ray: NDArray[np.int64], dist: NDArray[np.float64], rays: int,
    directions: NDArray[np.float64], radius: float, min_hits: int, jump: float | None = None,
    tolerance: float = FIT_TOLERANCE,
) -> Blobs:  # fmt: skip
    """Unlabelled detections of a scan: its robot-surface hits cut into blobs and one circle fitted to each.

    What a real lidar's detector can do: it knows where each ray stopped and whether the surface looks like a
    robot's chassis (a class, not an identity). A **blob** is a maximal run of hits of one observer on
    consecutive rays (the ring is cyclic: ray ``rays - 1`` is next to ray 0) in which neighbouring hits differ
    in range by at most ``jump``. A ray that hit nothing, or something that is not a robot (an obstacle), is
    not among the hits and so ends a blob. Every hit of one circle of radius R lies between ``ρ_c - R`` and
    ``sqrt(ρ_c² - R²) < ρ_c`` from the sensor (ρ_c the centre's range), so the default ``jump = radius`` never
    splits one robot's hits; two robots whose near sides differ by more are cut apart. A blob of at least
    ``min_hits`` rays gets the least-squares circle of ``radius`` (:func:`fit_circle_centres`, the kernel of
    the labelled detector); it is delivered when every hit lies within ``tolerance`` of that circle, and
    rejected (counted, never reported) otherwise: two robots side by side with no ray between them make one
    blob that no single chassis circle fits. The hits are exact (the measurement noise is added to the fitted
    centre's range and azimuth, ``sim/sensors/lidar.py``), so ``tolerance`` only has to cover the chassis'
    tilt.

    Parameters
    ----------
    obs, ray : (H,) int
        Observer row and ray index of each robot-surface hit, sorted by observer, then ray.
    dist : (H,) float, [m]
        Distance along the ray to the hit.
    rays : int
        Rays per ring.
    directions : (rays, 3) float
        Sensor-frame ray directions (``Scan.directions``).
    radius : float, [m]
        Chassis radius.
    min_hits : int
        Smallest blob that is fitted (>= 2).
    jump : float or None, [m]
        Largest range difference of neighbouring rays within a blob; None: ``radius``.
    tolerance : float, [m]
        Largest ``| |p - c| - radius |`` of a hit of a delivered blob.

    Returns
    -------
    Blobs
    """
    if min_hits < 2:
        raise ValueError(f"min_hits must be >= 2, got {min_hits}")
    jump = float(radius) if jump is None else float(jump)
    obs, ray = np.asarray(obs, dtype=np.int64), np.asarray(ray, dtype=np.int64)
    dist = np.asarray(dist, dtype=np.float64)
    h = obs.size
    member = np.full(h, -1, dtype=np.int64)
    if h == 0:
        return Blobs(EMPTY_ROWS, np.empty((0, 2)), EMPTY_ROWS, member, 0)
    close = np.abs(np.diff(dist)) <= jump
    joined = np.zeros(h, dtype=bool)  # hit i continues the blob of hit i - 1
    joined[1:] = (obs[1:] == obs[:-1]) & (ray[1:] == ray[:-1] + 1) & close
    label = np.cumsum(~joined) - 1  # (H,) blob of each hit, in hit order
    # the ring is cyclic: an observer's blob through ray 0 continues its blob that ends at ray rays - 1
    first = np.flatnonzero(~np.concatenate([[False], obs[1:] == obs[:-1]]))  # each observer's first hit
    last = np.append(first[1:] - 1, h - 1)
    wrap = (ray[first] == 0) & (ray[last] == rays - 1) & (label[first] != label[last])
    wrap &= np.abs(dist[first] - dist[last]) <= jump
    if np.count_nonzero(wrap):
        rename = np.arange(label[-1] + 1)
        rename[label[first[wrap]]] = label[last[wrap]]
        label = rename[label]
    order = np.argsort(label, kind="stable")  # each blob's hits together (a wrapped blob: rays 0.. first)
    sorted_label = label[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_label[1:] != sorted_label[:-1]]))
    counts = np.diff(np.append(starts, h))
    big = counts >= min_hits
    if not np.count_nonzero(big):
        return Blobs(EMPTY_ROWS, np.empty((0, 2)), EMPTY_ROWS, member, 0)
    kept = np.repeat(big, counts)
    order, counts = order[kept], counts[big]
    starts = np.cumsum(counts) - counts
    points = dist[order, None] * directions[ray[order], :2]  # sensor frame, (H', 2)
    centre = _fit_circles(points, counts, starts, radius, FIT_ITERATIONS)
    gap = points - np.repeat(centre, counts, axis=0)
    misfit = np.maximum.reduceat(np.abs(np.hypot(gap[:, 0], gap[:, 1]) - radius), starts)
    good = misfit <= tolerance  # False for NaN too
    rejected = int(good.size - np.count_nonzero(good))
    owner = obs[order[starts]]
    head = np.minimum.reduceat(order, starts)  # each blob's lowest ray (a blob through ray 0: ray 0)
    rows = np.flatnonzero(good)
    rows = rows[np.lexsort((head[rows], owner[rows]))]
    blob_of = np.full(good.size, -1, dtype=np.int64)
    blob_of[rows] = np.arange(rows.size)
    member[order] = np.repeat(blob_of, counts)
    return Blobs(owner[rows], centre[rows], counts[rows], member, rejected)
