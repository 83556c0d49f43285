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

Who says which robot a return is (``association``): ``"oracle"``, the sensor, from the geom each ray hit
(the simulator's knowledge: hits grouped per target robot, ``detect_robots``); ``"gated"``, nobody. The
sensor then delivers every robot-like blob each observer sees, formed without the geom -> robot map (blobs
of adjacent rays with one circle fitted to each, ``lidar_detection.segment_blobs``), with ``target = -1``
and a running number in ``tag``; the estimator associates them (``estimator/association.py``). The geom ids
are read only afterwards, to record what each delivered blob really was in :attr:`LidarSensor.truth_log`
(the robot all of its rays hit, -1 for a blob of more than one) for scoring after the run
(``sim/sensors/association_score.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimator.measurements import RangeAzimuth
from estimator.models import wrap_angle
from sim.plants.mujoco import compiled
from sim.plants.mujoco.physics import Physics
from sim.sensors.association_score import TruthLog
from sim.sensors.compass import Compass
from sim.sensors.lidar_detection import FIT_DAMPING, Blobs, Detections, detect_hits, detect_robots, segment_blobs
from sim.sensors.lidar_rays import Lidar, Scan
from sim.sensors.range_azimuth import ASSOCIATIONS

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
    compass : sim.sensors.compass.Compass
        The robots' heading sensor; its reading of the scan's step turns bearings into world-frame azimuths.
    frame : {"world", "body"}
        Frame of the reported azimuth: ``"world"`` adds the observer's heading-sensor yaw to the bearing (what
        the double-integrator filters expect); ``"body"`` reports the bearing in the observer's frame (x
        forward), for filters that estimate the headings themselves (the unicycle model).
    association : {"oracle", "gated"}
        Labelled returns, or unlabelled blobs (module docstring). With ``"gated"`` every blob of an observer
        is delivered (of every robot with ``all_detections``, else of the robots with localization-graph
        pairs); which of them are graph pairs is the association's to find out.

    Attributes
    ----------
    lidar : Lidar
    last_scan : Scan or None
        The last scan as cast: with a localization graph, only the rays that can reach a listed target, so
        other rays read as misses; :meth:`world_hits` casts the full ring when a recording needs it.
    last_detections : Detections or None
    scans : int
    missed : int
        Localization-graph pairs not detected, summed over scans (occluded, out of range, too few hits; gated:
        no delivered blob was that target).
    truth_log : TruthLog or None
        Gated: what each delivered blob really was (the simulator's record; the estimator never reads it).
    last_truth : (M,) int or None
        Gated: the true target row of each blob of the last batch (-1: not one robot).
    last_blobs : Blobs or None
        Gated: the last scan's blobs.
    blobs, rejected_blobs, mixed_blobs : int
        Gated: blobs delivered, blobs left out because one circle does not fit them, delivered blobs whose
        rays hit more than one robot (scored as wrong whatever they are associated with).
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
        compass: Compass,
        frame: str,
        association: str = "oracle",
    ) -> None:
        if association not in ASSOCIATIONS:
            raise ValueError(f"association: expected one of {', '.join(ASSOCIATIONS)}, got {association!r}")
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
        self.association = association
        # what a gated detector may know of a hit: whether the surface is a robot's chassis (a class, no id)
        self._robot_surface = self._geom_target >= 0
        self.truth_log = TruthLog() if association == "gated" else None
        self.last_truth: NDArray[np.int64] | None = None
        self.last_blobs: Blobs | None = None
        self.blobs = self.rejected_blobs = self.mixed_blobs = 0
        self.all_detections = bool(all_detections)  # (set_pairs reads it)
        self.set_pairs(pairs)
        self._partial = False  # whether last_scan cast only the graph pairs' rays
        self.std = np.array([range_std, azimuth_std], dtype=np.float64)
        self.compass = compass
        self.frame = frame
        self.min_hits = int(min_hits)
        self._rng = rng
        self._rng_blobs = rng.spawn(1)[0] if association == "gated" else None  # (spawning draws nothing)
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

        ``r`` (the true positions, which :class:`RangeAzimuthSensor` uses) is not read: the rays see the
        physics; ``k`` is the step of the compass reading.
        """
        if self.association == "gated":
            return self._unlabelled(k)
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
        heading = self.compass.read(k)  # the reading this step's drive and filter see too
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

    def _unlabelled(self, k: int) -> RangeAzimuth:
        """:meth:`relative` with ``association="gated"``: every blob each observer sees, ``target = -1``."""
        p = self.physics
        n = p.n_robots
        self._partial = False  # every ray that can hit something within range is cast
        scan = self.lidar.scan()
        cast = self.lidar.last_cast
        if cast is None:  # the full ring: every ray, misses (dist -1) included
            robot, ray = np.nonzero(scan.dist >= 0)
            dist, geom = scan.dist[robot, ray], scan.geom[robot, ray]
        else:  # culled: only the rays cast can have hit anything, sorted by robot, then ray
            robot, ray, dist, geom = cast
            robot, ray = robot.astype(np.int64), ray.astype(np.int64)
        on = self._robot_surface[geom] & self._observes[robot]  # a robot's chassis, seen by an observer
        robot, ray, dist, geom = robot[on], ray[on], dist[on], geom[on]
        blobs = segment_blobs(robot, ray, dist, self.lidar.rays, scan.directions, p.chassis_radius, self.min_hits)
        # the simulator's side: what each blob really was, from the geoms its rays hit (never delivered)
        whose = self._geom_target[geom]
        inside = blobs.member >= 0
        m = len(blobs)
        lo, hi = np.full(m, n, dtype=np.int64), np.full(m, -1, dtype=np.int64)
        np.minimum.at(lo, blobs.member[inside], whose[inside])
        np.maximum.at(hi, blobs.member[inside], whose[inside])
        truth = np.where(lo == hi, lo, -1)  # all its rays on one robot, or -1
        obs = blobs.observer
        wanted = np.zeros(m, dtype=bool)
        one = truth >= 0
        wanted[one] = self._wanted[obs[one] * n + truth[one]]
        # the noise of a blob of one robot is the oracle's row for that (observer, robot) pair, drawn as the
        # oracle draws it, so the stream stays aligned and a run whose associations are all right is the
        # oracle's; the rest (blobs of more robots, a robot's second blob, pairs the oracle draws none for)
        # draw from a generator of their own
        per_pair = self.all_detections or n <= PAIR_NOISE_ROBOTS
        table = self._rng.normal(size=(n * n if per_pair else self._keys.size, 2)) * self.std
        key = obs * n + np.maximum(truth, 0)
        order = np.lexsort((np.arange(m), key))
        first = np.zeros(m, dtype=bool)  # the first blob of each (observer, robot)
        first[order] = np.concatenate([[True], key[order][1:] != key[order][:-1]])[:m]
        row = key if per_pair else np.minimum(np.searchsorted(self._keys, key), max(self._keys.size - 1, 0))
        listed = one & first & (True if per_pair else (self._keys.size > 0) & (self._keys[row] == key))
        noise = np.empty((m, 2))
        noise[listed] = table[row[listed]]
        noise[~listed] = self._rng_blobs.normal(size=(m - int(np.count_nonzero(listed)), 2)) * self.std
        heading = self.compass.read(k)
        self.scans += 1
        self.pair_scans += self.n_pairs
        self.missed += self.n_pairs - int(np.unique(obs[wanted] * n + truth[wanted]).size)
        self.blobs += m
        self.rejected_blobs += blobs.rejected
        self.mixed_blobs += int(m - np.count_nonzero(one))
        self.last_scan, self.last_blobs, self.last_detections, self.last_truth = scan, blobs, None, truth
        c = blobs.centre
        bearing = np.arctan2(c[:, 1], c[:, 0])
        if self.frame == "world":
            bearing = bearing + heading[obs]
        z = np.empty((m, 2))
        z[:, 0], z[:, 1] = np.hypot(c[:, 0], c[:, 1]), bearing
        z += noise
        z[:, 1] = wrap_angle(z[:, 1])
        tag = self.truth_log.issue(k, obs, truth, wanted)
        return RangeAzimuth(obs, np.full(m, -1, dtype=np.int64), z, tag=tag)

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
        # gated: whose blobs are delivered (any robot's with all_detections, else those with graph pairs)
        self._observes = np.zeros(n, dtype=bool)
        self._observes[self._pairs[:, 0]] = True
        if self.all_detections:
            self._observes[:] = True

    def stats(self) -> dict[str, Any]:
        """Scans taken and localization-graph pairs missed (as a fraction of pair-scans); gated: the blobs
        delivered, rejected (no circle fits) and mixed (more than one robot's rays)."""
        total = max(self.pair_scans, 1)
        out = {
            "lidar_scans": self.scans,
            "lidar_missed_pairs": self.missed,
            "lidar_missed_fraction": self.missed / total,
        }
        if self.association == "gated":
            out.update(lidar_blobs=self.blobs, lidar_blobs_rejected=self.rejected_blobs,
                       lidar_blobs_mixed=self.mixed_blobs)  # fmt: skip
        return out
