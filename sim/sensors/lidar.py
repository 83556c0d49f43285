"""Ray-cast lidar on the MuJoCo plant, and the range/azimuth sensor the filters read.

Each robot casts a ring of ``rays`` horizontal rays (body-frame angles ``2π k / rays``, k = 0..rays-1) from
its ``lidar`` site in one ``mujoco.mj_multiRay`` call: the robot's own base body is excluded
(``bodyexclude``) and only geom groups ``OBSTACLE_GROUP`` and ``BODY_GROUP`` are visible, so wheels and
casters (``WHEEL_GROUP``, which are child bodies that ``bodyexclude`` would not cover) and the floor are
never hit. Occlusion emerges from the geometry: a ray stops at the first visible geom.

Detection (:func:`detect_robots`): hits on another robot's chassis cylinder are grouped by (observer,
target) and the centre of the circle of known radius through them is fitted by Gauss-Newton least squares
(vectorised over all pairs at once), in the observer's sensor frame. With fewer than ``min_hits`` hits a
target is not reported.

Measurement (:class:`LidarSensor`): for a detected pair, ``range = |c|`` and ``bearing = atan2(c_y, c_x)``
of the fitted centre ``c`` in the observer's sensor frame; the **world-frame azimuth** the double-integrator
filters expect is ``bearing + ψ``, with ψ the observer's heading from its heading sensor (plus optional
compass noise). Both ends of the measurement are control points (``sim/plants/mujoco/plant.py``): the rays
start at the observer's control point and the fitted centre is the target's. Gaussian noise ``N(0, σ_ρ²)``
and ``N(0, σ_θ²)`` is then added, as in ``sim/sensors/range_azimuth.RangeAzimuthSensor``. The leaders' GPS
and the scan period are the sensor suite's (``sim/sensors/suite.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from estimator.measurements import RangeAzimuth
from estimator.models import wrap_angle
from sim.plants.mujoco.physics import Physics
from sim.plants.mujoco.scene import BODY_GROUP, OBSTACLE_GROUP

FIT_ITERATIONS = 4  # Gauss-Newton steps: from the start below, exact hits are then fitted to < 1e-9 m
FIT_DAMPING = 1e-12  # [m^2] Levenberg term for pairs whose hits barely span the circle


def visible_groups(*groups: int) -> NDArray[np.uint8]:
    """The ``geomgroup`` mask of ``mj_ray``/``mj_multiRay`` that sees only ``groups`` (6 flags)."""
    mask = np.zeros(6, dtype=np.uint8)
    mask[list(groups)] = 1
    return mask


LIDAR_GROUPS = visible_groups(OBSTACLE_GROUP, BODY_GROUP)
FRAMES = ("world", "body")  # frames LidarSensor can report azimuths in


@dataclass(frozen=True)
class Scan:
    """One lidar scan of every robot.

    Attributes
    ----------
    dist : (N, K) float, [m]
        Distance along each ray to the first visible geom; -1 where nothing was hit within range.
    geom : (N, K) int
        Geom id hit by each ray; -1 for a miss.
    directions : (K, 3) float
        Ray directions in the sensor frame (unit vectors).
    origin : (N, 3) float, [m]
        World position of each lidar site.
    """

    dist: NDArray[np.float64]
    geom: NDArray[np.int32]
    directions: NDArray[np.float64]
    origin: NDArray[np.float64]


def ring_directions(rays: int, elevation: float = 0.0) -> NDArray[np.float64]:
    """(rays, 3) unit sensor-frame directions at azimuths ``2π k / rays`` and ``elevation`` [rad]."""
    a = 2.0 * np.pi * np.arange(rays) / rays
    ce = np.cos(elevation)
    return np.column_stack([ce * np.cos(a), ce * np.sin(a), np.full(rays, np.sin(elevation))])


class Lidar:
    """A ring of rays cast from every robot's lidar site, one ``mj_multiRay`` call per robot.

    Parameters
    ----------
    physics : Physics
    rays : int
        Rays per scan (the angular resolution is ``2π / rays``).
    max_range : float
        Longest reported distance, in metres (``mj_multiRay``'s cutoff is approximate, so longer hits are
        dropped here).
    elevation : float
        Tilt of the ring above the sensor's horizontal plane, in radians (0 for a planar lidar; tests tilt
        it down to aim at wheels).
    geomgroup : (6,) uint8
        Visible geom groups; :data:`LIDAR_GROUPS` by default.
    cull : bool
        Cast only the rays that can reach the bounding sphere of a visible geom within ``max_range`` (the
        others are misses by construction, so the scan is the same and cheaper: ``bench/README.md`` gives
        the ratio on paper10). False casts the full ring.
    """

    def __init__(
        self,
        physics: Physics,
        rays: int,
        max_range: float,
        elevation: float = 0.0,
        geomgroup: NDArray[np.uint8] = LIDAR_GROUPS,
        cull: bool = True,
    ) -> None:
        if rays < 1 or not max_range > 0:
            raise ValueError(f"rays must be >= 1 and max_range > 0, got {rays} and {max_range}")
        self.physics = physics
        self.rays = int(rays)
        self.max_range = float(max_range)
        self.directions = ring_directions(self.rays, elevation)
        self.geomgroup = np.asarray(geomgroup, dtype=np.uint8)
        self._bodies = [int(b) for b in physics.base_body]
        m = physics.model
        group = m.geom_group
        seen = (group >= 0) & (group < 6) & (m.geom_rgba[:, 3] != 0)  # mj_ray skips transparent geoms too
        seen[seen] = self.geomgroup[group[seen]].astype(bool)
        # Culling reasons in the ring's plane, so it needs a planar ring and bounded geoms (a plane has
        # rbound 0: it is everywhere).
        self.cull = bool(cull) and elevation == 0.0 and bool(np.all(m.geom_rbound[seen] > 0))
        self._seen = np.flatnonzero(seen)  # (G,) geoms a ray may hit
        self._own = m.geom_bodyid[self._seen][None, :] == physics.base_body[:, None]  # (N, G) excluded

    def needed_rays(self) -> NDArray[np.bool_]:
        """(N, K) rays that may hit a visible geom within range: the others are misses by construction.

        A planar ring meets the bounding sphere (radius ``rb``, centre at horizontal distance ``h`` and
        sensor-frame azimuth ``φ``) only within the azimuths ``φ ± asin(rb / h)``: each (robot, geom) adds
        that interval of ray indices. Conservative by a margin of 1e-9 ray spacings.
        """
        d, m = self.physics.data, self.physics.model
        n, k = self.physics.n_robots, self.rays
        origin = d.site_xpos[self.physics.lidar_site]  # (N, 3)
        rot = d.site_xmat[self.physics.lidar_site].reshape(-1, 3, 3)
        local = (d.geom_xpos[self._seen][None, :, :] - origin[:, None, :]) @ rot  # (N, G, 3) sensor frame
        h = np.hypot(local[..., 0], local[..., 1])
        rb = m.geom_rbound[self._seen][None, :]
        inside = h <= rb  # the sphere surrounds the sensor's axis: any ray may hit it
        half = np.arcsin(np.minimum(rb / np.maximum(h, 1e-12), 1.0))
        phi = np.arctan2(local[..., 1], local[..., 0]) * (k / (2.0 * np.pi))  # in ray spacings
        lo = np.ceil(phi - half * (k / (2.0 * np.pi)) - 1e-9).astype(np.int64)
        hi = np.floor(phi + half * (k / (2.0 * np.pi)) + 1e-9).astype(np.int64)
        count = np.where(inside, k, hi - lo + 1)
        count[(h - rb > self.max_range) | self._own] = 0
        lo = np.where(inside, 0, lo)
        robot = np.repeat(np.arange(n)[:, None], count.shape[1], axis=1)[count > 0]
        lo, count = lo[count > 0], count[count > 0]
        offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        needed = np.zeros((n, k), dtype=bool)
        needed[np.repeat(robot, count), (np.repeat(lo, count) + offset) % k] = True
        return needed

    def scan(self) -> Scan:
        """Cast every robot's ring at the current state (kinematics must be current)."""
        m, d, p = self.physics.model, self.physics.data, self.physics
        origin = d.site_xpos[p.lidar_site]  # (N, 3)
        rot = d.site_xmat[p.lidar_site].reshape(-1, 3, 3)  # sensor -> world
        n, k = p.n_robots, self.rays
        if self.cull:
            dist, geom = np.full((n, k), -1.0), np.full((n, k), -1, dtype=np.int32)
            robot, ray = np.nonzero(self.needed_rays())  # sorted by robot
            bounds = np.searchsorted(robot, np.arange(n + 1))
            vec = (rot[robot] @ self.directions[ray, :, None]).reshape(-1, 3)  # (R, 3) world frame
            dist_needed, geom_needed = np.empty(ray.size), np.empty(ray.size, dtype=np.int32)
            for i, body in enumerate(self._bodies):
                a, b = bounds[i], bounds[i + 1]
                if b > a:
                    mujoco.mj_multiRay(
                        m, d, origin[i], vec[a:b].reshape(-1), self.geomgroup, 1, body, geom_needed[a:b],
                        dist_needed[a:b], None, int(b - a), self.max_range,
                    )  # fmt: skip
            dist[robot, ray], geom[robot, ray] = dist_needed, geom_needed
        else:
            dist, geom = np.empty((n, k)), np.empty((n, k), dtype=np.int32)
            vec = self.directions @ rot.transpose(0, 2, 1)  # (N, K, 3) world frame, C-contiguous rows
            for i, body in enumerate(self._bodies):
                mujoco.mj_multiRay(
                    m, d, origin[i], vec[i].reshape(-1), self.geomgroup, 1, body, geom[i], dist[i], None, k,
                    self.max_range,
                )  # fmt: skip
        far = dist > self.max_range
        if far.any():
            dist[far], geom[far] = -1.0, -1
        return Scan(dist, geom, self.directions, origin.copy())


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
    starts = np.cumsum(counts) - counts
    mean = np.add.reduceat(points, starts, axis=0) / counts[:, None]
    centre = mean * (1.0 + radius / np.hypot(mean[:, 0], mean[:, 1]))[:, None]
    for _ in range(iterations):
        d = points - np.repeat(centre, counts, axis=0)  # (H, 2)
        rho = np.hypot(d[:, 0], d[:, 1])
        jac = d / -rho[:, None]  # ∂|p - c| / ∂c, (H, 2)
        terms = np.concatenate([jac * jac, jac[:, :1] * jac[:, 1:], jac * (rho - radius)[:, None]], axis=1)
        a, c, b, gx, gy = (np.add.reduceat(terms, starts, axis=0) + [FIT_DAMPING, FIT_DAMPING, 0, 0, 0]).T
        centre = centre - np.column_stack([c * gx - b * gy, a * gy - b * gx]) / (a * c - b * b)[:, None]
    return centre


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
    key = obs * n + target[obs, ray]
    order = np.argsort(key, kind="stable")
    key, obs, ray = key[order], obs[order], ray[order]
    starts = np.flatnonzero(np.diff(key, prepend=-1))  # first hit of each (observer, target)
    pairs, counts = key[starts], np.diff(starts, append=key.size)
    keep = counts >= min_hits
    if not np.all(keep):
        hit_kept = np.repeat(keep, counts)
        obs, ray, pairs, counts = obs[hit_kept], ray[hit_kept], pairs[keep], counts[keep]
    if pairs.size == 0:
        empty = np.empty(0, dtype=np.int64)
        return Detections(empty, empty, np.empty((0, 2)), empty)
    points = scan.dist[obs, ray, None] * scan.directions[ray, :2]  # sensor frame, (H, 2)
    centre = fit_circle_centres(points, counts, radius)
    return Detections(pairs // n, pairs % n, centre, counts.astype(np.int64))


class LidarSensor:
    """Every robot's lidar, as range/azimuth measurements of the robots it detects.

    The relative sensor of the MuJoCo plant (``sim/sensors/suite.py`` adds the leaders' GPS and the scan
    period): the same output as :class:`~sim.sensors.range_azimuth.RangeAzimuthSensor`, so the
    double-integrator filters run unchanged. The lidar reads the physics by ray casting, nothing else.

    Parameters
    ----------
    physics : Physics
        The plant's physics (``MujocoPlant.physics``).
    pairs : (M, 2) int
        ``(observer row, target row)`` of the localization graph; only these are reported unless
        ``all_detections``.
    range_std, azimuth_std : float
        Measurement noise σ_ρ [m] and σ_θ [rad] added to each reported measurement.
    rng : numpy.random.Generator
        Used for all noise of this sensor.
    rays : int
        Rays per scan.
    max_range : float
        Longest return, in metres.
    min_hits : int
        Rays that must hit a robot for it to be reported (>= 2).
    all_detections : bool
        Report every robot any robot detects, not only the localization graph's pairs.
    compass_std : float
        σ of the heading reading added to the body-frame bearing [rad] (0: the heading sensor is exact).
    frame : {"world", "body"}
        Frame of the reported azimuth: ``"world"`` adds the observer's heading-sensor yaw to the bearing (what
        the double-integrator filters expect); ``"body"`` reports the bearing in the observer's frame (x
        forward), for filters that estimate the headings themselves (the unicycle model).

    Attributes
    ----------
    lidar : Lidar
    last_scan : Scan or None
    last_detections : Detections or None
    scans : int
    missed : int
        Localization-graph pairs not detected, summed over scans (occluded, out of range, too few hits).
    """

    def __init__(
        self,
        physics: Physics,
        pairs: NDArray[np.int64],
        *,
        range_std: float,
        azimuth_std: float,
        rng: np.random.Generator,
        rays: int,
        max_range: float,
        min_hits: int,
        all_detections: bool,
        compass_std: float,
        frame: str,
    ) -> None:
        if frame not in FRAMES:
            raise ValueError(f"frame: expected one of {', '.join(FRAMES)}, got {frame!r}")
        if min_hits < 2:
            raise ValueError(f"min_hits must be >= 2, got {min_hits}")
        self.physics = physics
        self.lidar = Lidar(physics, rays, max_range)
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        n = physics.n_robots
        self._wanted = np.zeros(n * n, dtype=bool)
        self._wanted[pairs[:, 0] * n + pairs[:, 1]] = True
        self.n_pairs = int(self._wanted.sum())
        self.std = np.array([range_std, azimuth_std], dtype=np.float64)
        self.compass_std = float(compass_std)
        self.frame = frame
        self.min_hits = int(min_hits)
        self.all_detections = bool(all_detections)
        self._rng = rng
        self.last_scan: Scan | None = None
        self.last_detections: Detections | None = None
        self.scans = 0
        self.missed = 0

    @property
    def rays(self) -> int:
        """Rays per scan (the width of :meth:`world_hits`)."""
        return self.lidar.rays

    def relative(self, r: NDArray[np.float64] | None = None, k: int = 0) -> RangeAzimuth:
        """Scan now and return the range/azimuth measurements (azimuth in ``frame``), with noise.

        ``r`` and ``k`` (the true positions and the step, which :class:`RangeAzimuthSensor` uses) are not
        read: the rays see the physics.
        """
        p = self.physics
        n = p.n_robots
        scan = self.lidar.scan()
        found = detect_robots(scan, p.geom_robot, p.chassis_radius, self.min_hits)
        # drawn for every ordered pair and robot, whatever was detected: the stream stays aligned
        noise = self._rng.normal(size=(n * n, 2)) * self.std
        heading = p.headings() + self.compass_std * self._rng.normal(size=n)
        key = found.observer * n + found.target
        keep = np.ones(len(found), dtype=bool) if self.all_detections else self._wanted[key]
        self.scans += 1
        self.missed += self.n_pairs - int(np.count_nonzero(self._wanted[key]))
        self.last_scan, self.last_detections = scan, found
        obs, tgt, c, key = found.observer[keep], found.target[keep], found.centre[keep], key[keep]
        bearing = np.arctan2(c[:, 1], c[:, 0])
        if self.frame == "world":
            bearing = bearing + heading[obs]
        z = np.column_stack([np.hypot(c[:, 0], c[:, 1]), bearing])
        z += noise[key]
        z[:, 1] = wrap_angle(z[:, 1])
        return RangeAzimuth(obs, tgt, z)

    def world_hits(self) -> NDArray[np.float32]:
        """(N, R, 2) world-frame points of the last scan's hits [m], NaN where a ray hit nothing.

        Call it before the plant steps again: it rotates the sensor-frame rays by the current headings.
        """
        if self.last_scan is None:
            raise RuntimeError("no scan yet")
        scan, yaw = self.last_scan, self.physics.headings()
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        dx, dy = scan.directions[:, 0], scan.directions[:, 1]
        points = scan.origin[:, None, :2] + scan.dist[..., None] * np.stack([c * dx - s * dy, s * dx + c * dy], -1)
        points[scan.dist < 0] = np.nan
        return points.astype(np.float32)

    def stats(self) -> dict[str, Any]:
        """Scans taken and localization-graph pairs missed (as a fraction of pair-scans)."""
        total = max(self.scans * self.n_pairs, 1)
        return {
            "lidar_scans": self.scans,
            "lidar_missed_pairs": self.missed,
            "lidar_missed_fraction": self.missed / total,
        }
