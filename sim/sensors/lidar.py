"""The lidar as the MuJoCo plant's range/azimuth sensor: the measurements the filters read.

Why its own module: the sensor is what the estimator sees (noise, frame, the localization graph's pairs,
stats); how rays are cast is ``sim/sensors/lidar_rays.py``'s, how hits become detected robots
``sim/sensors/lidar_detection.py``'s.

Measurement (:class:`LidarSensor`): for a detected pair, ``range = |c|`` and ``bearing = atan2(c_y, c_x)``
of the fitted centre ``c`` in the observer's sensor frame; the **world-frame azimuth** the double-integrator
filters expect is ``bearing + ψ``, with ψ the observer's heading from its heading sensor (plus optional
compass noise). Both ends of the measurement are control points (``sim/plants/mujoco/plant.py``): the rays
start at the observer's control point and the fitted centre is the target's. Gaussian noise ``N(0, σ_ρ²)``
and ``N(0, σ_θ²)`` is then added, as in ``sim/sensors/range_azimuth.RangeAzimuthSensor``. The leaders' GPS
and the scan period are the sensor suite's (``sim/sensors/suite.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimator.measurements import RangeAzimuth
from estimator.models import wrap_angle
from sim.plants.mujoco import compiled
from sim.plants.mujoco.physics import Physics
from sim.sensors.lidar_detection import FIT_DAMPING, Detections, detect_hits, detect_robots
from sim.sensors.lidar_rays import Lidar, Scan

PAIR_NOISE_ROBOTS = 64  # up to this many robots, measurement noise is drawn for every ordered pair (see relative)
FRAMES = ("world", "body")  # frames LidarSensor can report azimuths in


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
        The last scan as cast: with a localization graph, only the rays that can reach a listed target, so
        other rays read as misses; :meth:`world_hits` casts the full ring when a recording needs it.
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
        if compiled.ENABLED:  # compile (or load from the cache) the circle fits now rather than in the first scan
            from sim.sensors import lidar_kernel

            two = np.array([2], dtype=np.int64)
            lidar_kernel.fit_circles(np.array([[1.0, 0.0], [1.0, 0.1]]), two, two - 2, 0.1, 1, FIT_DAMPING,
                                     np.empty((1, 2)), np.empty((2, 5)))  # fmt: skip
        self._geom_target = np.append(physics.geom_robot, -1)  # robot row of a geom id (-1: a miss), as detect_robots
        self.set_pairs(pairs)
        self._partial = False  # whether last_scan cast only the graph pairs' rays
        self.std = np.array([range_std, azimuth_std], dtype=np.float64)
        self.compass_std = float(compass_std)
        self.frame = frame
        self.min_hits = int(min_hits)
        self.all_detections = bool(all_detections)
        self._rng = rng
        self.last_scan: Scan | None = None
        self.last_detections: Detections | None = None
        self.scans = 0
        self.pair_scans = 0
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
        # Only the graph's targets are reported: casting only the rays that may hit them gives their hits
        # exactly (Lidar.scan), so the measurements are those of the full scan.
        self._partial = self.lidar.cull and not self.all_detections
        scan = self.lidar.scan(self._pairs if self._partial else None)
        cast = self.lidar.last_cast
        if cast is None:
            found = detect_robots(scan, p.geom_robot, p.chassis_radius, self.min_hits)
            key = found.observer * n + found.target
        else:  # a culled scan: only the rays it cast can have hit anything (detect_robots of the cast rays)
            robot, ray, dist, geom = cast
            target = self._geom_target[geom]
            hit = target >= 0
            found, key = detect_hits(robot[hit], ray[hit], target[hit], dist[hit], n, scan.directions,
                                     p.chassis_radius, self.min_hits)  # fmt: skip
        # Drawn whatever was detected, so the stream stays aligned: one row per ordered pair of robots up to
        # PAIR_NOISE_ROBOTS robots (and with all_detections), one per graph pair above (an N x N draw costs
        # 0.2 s per scan at 1,000 robots; bench/README.md).
        per_pair = self.all_detections or n <= PAIR_NOISE_ROBOTS
        noise = self._rng.normal(size=(n * n if per_pair else self._keys.size, 2)) * self.std
        heading = p.headings() + self.compass_std * self._rng.normal(size=n)
        wanted = self._wanted[key]
        keep = np.ones(len(found), dtype=bool) if self.all_detections else wanted
        self.scans += 1
        self.pair_scans += self.n_pairs  # the graph may change (set_pairs): the fraction is of pair-scans taken
        self.missed += self.n_pairs - int(np.count_nonzero(wanted))
        self.last_scan, self.last_detections = scan, found
        obs, tgt, c, key = found.observer[keep], found.target[keep], found.centre[keep], key[keep]
        bearing = np.arctan2(c[:, 1], c[:, 0])
        if self.frame == "world":
            bearing = bearing + heading[obs]
        z = np.empty((bearing.size, 2))
        z[:, 0], z[:, 1] = np.hypot(c[:, 0], c[:, 1]), bearing
        z += noise[key] if per_pair else noise[np.searchsorted(self._keys, key)]
        z[:, 1] = wrap_angle(z[:, 1])
        return RangeAzimuth(obs, tgt, z)

    def world_hits(self) -> NDArray[np.float32]:
        """(N, R, 2) world-frame points of the last scan's hits [m], NaN where a ray hit nothing.

        Call it before the plant steps again: it rotates the sensor-frame rays by the current headings, and
        when the last scan cast only the graph pairs' rays it casts the whole (culled) ring now, at the same
        state, so the hits are every ray's.
        """
        if self.last_scan is None:
            raise RuntimeError("no scan yet")
        if self._partial:
            self.last_scan, self._partial = self.lidar.scan(), False
        scan, yaw = self.last_scan, self.physics.headings()
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        dx, dy = scan.directions[:, 0], scan.directions[:, 1]
        points = scan.origin[:, None, :2] + scan.dist[..., None] * np.stack([c * dx - s * dy, s * dx + c * dy], -1)
        points[scan.dist < 0] = np.nan
        return points.astype(np.float32)

    def set_pairs(self, pairs: NDArray[np.int64]) -> None:
        """Measure the ``(observer, target)`` rows of ``pairs`` (M, 2) from the next scan on (the localization
        graph, or a reconfigured one)."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        n = self.physics.n_robots
        self._wanted = np.zeros(n * n, dtype=bool)
        self._wanted[pairs[:, 0] * n + pairs[:, 1]] = True
        self.n_pairs = int(self._wanted.sum())
        self._keys = np.flatnonzero(self._wanted)  # (M,) observer * N + target, sorted
        self._pairs = np.column_stack([self._keys // n, self._keys % n])  # (M, 2) distinct graph pairs

    def stats(self) -> dict[str, Any]:
        """Scans taken and localization-graph pairs missed (as a fraction of pair-scans)."""
        total = max(self.pair_scans, 1)
        return {
            "lidar_scans": self.scans,
            "lidar_missed_pairs": self.missed,
            "lidar_missed_fraction": self.missed / total,
        }
