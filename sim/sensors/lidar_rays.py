"""Ray casting for the lidar: the ring of rays each robot casts, planned and cast through ``mj_multiRay``.

Why its own module: this is the only part of the lidar that talks to MuJoCo (with ``sim/plants/mujoco/``,
the only code that imports ``mujoco``); what the hits mean is ``sim/sensors/lidar_detection.py``'s, the
measurements ``sim/sensors/lidar.py``'s.

Each robot casts a ring of ``rays`` horizontal rays (body-frame angles ``2π k / rays``, k = 0..rays-1) from
its ``lidar`` site in one ``mujoco.mj_multiRay`` call: the robot's own base body is excluded
(``bodyexclude``) and only geom groups ``OBSTACLE_GROUP`` and ``BODY_GROUP`` are visible, so wheels and
casters (``WHEEL_GROUP``, which are child bodies that ``bodyexclude`` would not cover) and the floor are
never hit. Occlusion emerges from the geometry: a ray stops at the first visible geom. A scan
(:class:`Scan`) holds, for N robots and K rays, the (N, K) distances [m] and geom ids of the first hits
(-1 for a miss), the (K, 3) sensor-frame ray directions and the (N, 3) world positions of the sensors [m].

At scale (:class:`Lidar`, ``cull``): only the rays that can reach a geom within range are cast (a k-d tree
finds the robots near each sensor), each robot's against a :class:`NearbyScene` that holds only those robots
and the arena's obstacles, since ``mj_multiRay`` tests every body of its model for every ray. The scan is the
full ring's in the composed scene bit for bit; the sensor (``sim/sensors/lidar.py``) casts only the rays
that may hit its localization graph's targets, whose hits are again exactly the full scan's. The ray plan
has a compiled twin (``sim/sensors/lidar_kernel.py``, the same bits).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sim.plants.mujoco import compiled
from sim.plants.mujoco.physics import Physics
from sim.plants.mujoco.scene import BODY_GROUP, OBSTACLE_GROUP

DENSE_ROBOTS = 64  # up to this many robots, all sensor-chassis distances at once beat a k-d tree


def visible_groups(*groups: int) -> NDArray[np.uint8]:
    """The ``geomgroup`` mask of ``mj_ray``/``mj_multiRay`` that sees only ``groups`` (6 flags)."""
    mask = np.zeros(6, dtype=np.uint8)
    mask[list(groups)] = 1
    return mask


LIDAR_GROUPS = visible_groups(OBSTACLE_GROUP, BODY_GROUP)
# obstacle geom types the nearby scene can copy (no mesh, height field or SDF assets)
PRIMITIVES = [
    int(getattr(mujoco.mjtGeom, f"mjGEOM_{t}")) for t in ("SPHERE", "CAPSULE", "ELLIPSOID", "CYLINDER", "BOX")
]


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


def world_directions(
    rot: NDArray[np.float64], directions: NDArray[np.float64], robot: NDArray[np.int64], ray: NDArray[np.int64]
) -> NDArray[np.float64]:
    """(R, 3) world-frame directions of rays ``ray`` of robots ``robot`` (``rot`` (N, 3, 3) sensor -> world,
    ``directions`` (K, 3) sensor frame).

    One expression for the culled and the full scan, so a ray's direction is the same bits whichever other
    rays are computed with it (a culled scan casts exactly the full ring's rays).
    """
    return (rot[robot] @ directions[ray, :, None]).reshape(-1, 3)


class NearbyScene:
    """A ray-casting model that holds only what one robot's rays may hit: the arena's visible obstacles and
    ``slots`` chassis cylinders, each moved onto a nearby robot's chassis before its scan.

    ``mj_multiRay`` tests every body of its model for each ray (a bounding-sphere test, then the geoms'), so
    in the composed scene of N robots a ray costs O(N) (``bench/README.md``). Here it costs O(slots). The
    result is the composed scene's bit for bit: a slot's geom has the chassis's type, size, bounding box
    and radius, its pose is copied from the scene (``geom_xpos``, ``geom_xmat``; the slot body's ``xipos``
    at the geom's centre, so the body test is the slot's bounding sphere), and the ray-geom arithmetic is
    MuJoCo's own; every geom that could be hit within the cutoff is a slot (:meth:`Lidar.scan`), and the
    others only ever fail MuJoCo's culling tests. Slots left over are parked far below the floor, beyond
    any cutoff. ``tests/test_mujoco_lidar.py`` compares the scans bit for bit on a crowd.

    Parameters
    ----------
    model, data : the composed scene (current kinematics).
    chassis_geom : int
        A chassis geom id of the scene (all chassis are alike: ``Physics`` checks it).
    fixed : (F,) int
        Visible geoms of the world body (walls, pillars), copied as they are.
    slots : int
    """

    PARK = -1e6  # [m] z of an unused slot

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, chassis_geom: int, fixed: NDArray[np.int64],
                 slots: int) -> None:  # fmt: skip
        spec = mujoco.MjSpec()
        spec.modelname = "lidar nearby scene"
        for g in fixed:
            spec.worldbody.add_geom(
                type=mujoco.mjtGeom(int(model.geom_type[g])), size=model.geom_size[g].tolist(),
                pos=data.geom_xpos[g].tolist(), quat=self._quat(data.geom_xmat[g]), group=int(model.geom_group[g]),
                rgba=[1.0, 1.0, 1.0, 1.0], contype=0, conaffinity=0,
            )  # fmt: skip
        for k in range(slots):
            body = spec.worldbody.add_body(name=f"slot{k}", pos=[0.0, 0.0, self.PARK])
            body.explicitinertial = True
            body.mass, body.ipos, body.inertia = 1.0, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]
            body.add_geom(type=mujoco.mjtGeom(int(model.geom_type[chassis_geom])),
                          size=model.geom_size[chassis_geom].tolist(), group=int(model.geom_group[chassis_geom]),
                          rgba=[1.0, 1.0, 1.0, 1.0], contype=0, conaffinity=0)  # fmt: skip
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, self.data)
        m = self.model
        self.slots = int(slots)
        self.fixed = np.asarray(fixed, dtype=np.int64)  # scene ids of this model's geoms 0..F-1
        self.slot_geom = np.arange(self.fixed.size, self.fixed.size + slots)
        self.slot_body = m.geom_bodyid[self.slot_geom].copy()
        same = all(
            np.array_equal(getattr(m, f)[self.slot_geom], np.repeat(getattr(model, f)[[chassis_geom]], slots, axis=0))
            for f in ("geom_type", "geom_size", "geom_aabb", "geom_rbound")
        ) and all(
            np.array_equal(getattr(m, f)[: self.fixed.size], getattr(model, f)[self.fixed])
            for f in ("geom_type", "geom_size", "geom_aabb", "geom_rbound", "geom_group")
        )  # fmt: skip
        if not same:
            raise ValueError("the nearby scene's geoms differ from the scene's")
        # what is held while a robot scans: the fixed geoms' poses, copied from the scene
        self.data.geom_xpos[: self.fixed.size] = data.geom_xpos[self.fixed]
        self.data.geom_xmat[: self.fixed.size] = data.geom_xmat[self.fixed]
        if not (np.all(np.diff(self.slot_body) == 1) and self.slot_body[0] == 1):
            raise ValueError("the nearby scene's slot bodies must follow the world body in order")
        f = self.fixed.size
        self._xpos, self._xmat = self.data.geom_xpos[f : f + slots], self.data.geom_xmat[f : f + slots]  # views
        self._xipos = self.data.xipos[1 : 1 + slots]
        self._xpos[:] = self._xipos[:] = [0.0, 0.0, self.PARK]
        self._held = 0  # slots in use

    @staticmethod
    def _quat(xmat: NDArray[np.float64]) -> list[float]:
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.asarray(xmat, dtype=np.float64))
        return q.tolist()

    def hold(self, geom_xpos: NDArray[np.float64], geom_xmat: NDArray[np.float64]) -> None:
        """Put slots 0..C-1 on chassis at ``geom_xpos`` (C, 3) with ``geom_xmat`` (C, 9), park the rest."""
        c = geom_xpos.shape[0]
        self._xpos[:c] = geom_xpos
        self._xmat[:c] = geom_xmat
        self._xipos[:c] = geom_xpos
        if self._held > c:
            self._xpos[c : self._held] = self._xipos[c : self._held] = [0.0, 0.0, self.PARK]
        self._held = c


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
        others are misses by construction), each robot's against a :class:`NearbyScene` that holds only the
        geoms it may hit: the scan is the full ring's bit for bit and far cheaper (``bench/README.md``).
        False casts the full ring in the composed scene (the reference). Culling needs a planar ring,
        bounded geoms and primitive obstacles on the world body; otherwise it is switched off.
    nearby : bool or None
        Cast the culled rays into nearby scenes (True) or the composed scene (False, cheaper for few robots);
        None: nearby scenes above :data:`DENSE_ROBOTS` robots. The scans are the same.
    """

    def __init__(
        self,
        physics: Physics,
        rays: int,
        max_range: float,
        elevation: float = 0.0,
        geomgroup: NDArray[np.uint8] = LIDAR_GROUPS,
        cull: bool = True,
        nearby: bool | None = None,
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
        material_alpha = m.mat_rgba[np.maximum(m.geom_matid, 0), 3] if m.nmat else 1.0
        alpha = np.where(m.geom_matid >= 0, material_alpha, m.geom_rgba[:, 3])
        seen = (group >= 0) & (group < 6) & (alpha != 0)  # mj_ray skips transparent geoms (and materials) too
        seen[seen] = self.geomgroup[group[seen]].astype(bool)
        # Culling reasons in the ring's plane, so it needs a planar ring and bounded geoms (a plane has
        # rbound 0: it is everywhere).
        self.cull = bool(cull) and elevation == 0.0 and bool(np.all(m.geom_rbound[seen] > 0))
        self._seen = np.flatnonzero(seen)  # (G,) geoms a ray may hit
        chassis = np.isin(self._seen, physics.chassis_geom)
        self._chassis, self._fixed = self._seen[chassis], self._seen[~chassis]  # k-d tree / paired with all
        self._reach = float(m.geom_rbound[self._chassis].max(initial=0.0)) + 1e-9  # [m] see candidates()
        self._geom_body = m.geom_bodyid.astype(np.int64)
        self._robot_body = np.asarray(physics.base_body, dtype=np.int64)
        self._scenes: dict[int, NearbyScene] = {}  # by slot count, powers of two
        self.nearby = physics.n_robots > DENSE_ROBOTS if nearby is None else bool(nearby)
        primitive = np.isin(m.geom_type[self._fixed], PRIMITIVES)
        if self.cull and (np.any(self._geom_body[self._fixed] != 0) or not np.all(primitive)):
            self.cull = False  # the nearby scene copies obstacles once: they must be the world's primitives
        # MjData's arrays never move and the model's do not change: views and copies kept, since every
        # attribute access builds a new wrapper (a scan runs 10 times per simulated second)
        d = physics.data
        self._site_xpos, self._site_xmat, self._geom_xpos = d.site_xpos, d.site_xmat, d.geom_xpos
        self._rbound = m.geom_rbound.copy()
        self._row_bounds = np.arange(physics.n_robots + 1)
        self._pair_cache: tuple[Any, NDArray[np.int64], NDArray[np.int64]] | None = None
        self.last_cast: tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.int32]] | None
        self.last_cast = None  # (robot, ray, dist, geom) of the rays the last culled scan cast
        if self.cull and compiled.ENABLED and compiled.numpy_math_is_libm():  # compile (or load) it now
            from sim.sensors import lidar_kernel

            none, site = np.empty(0, dtype=np.int64), physics.lidar_site
            lidar_kernel.plan_rays(none, none, self._geom_xpos, self._site_xpos[site],
                                   self._site_xmat[site].reshape(-1, 3, 3), self._rbound, self.rays, self.max_range,
                                   True, np.zeros((physics.n_robots, self.rays), dtype=bool),
                                   np.zeros(physics.n_robots))  # fmt: skip

    def candidates(self, pairs: NDArray[np.int64] | None = None) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(robot row, geom id) pairs whose geom a ray of the robot may hit within range, sorted by robot.

        A ray of length at most ``max_range`` that meets a geom's bounding sphere (centre ``c``, radius ``rb``)
        starts within ``max_range + rb`` of ``c`` (triangle inequality), so a geom farther from the sensor
        cannot be hit. Robots' chassis are found with a k-d tree over their centres (query radius ``max_range``
        plus the largest chassis ``rb``, plus a 1e-9 m margin for rounding): O(N log N) time and O(N + pairs)
        memory, never an N x G array (:meth:`_chassis_within`). Other visible geoms (the arena's obstacles,
        few and possibly large) are paired with every robot. With ``pairs`` (``(M, 2)`` observer, target rows)
        only those targets' chassis are returned (no obstacle): the rays that may hit them.
        """
        p = self.physics
        if pairs is not None:
            return self._pair_candidates(pairs, self._site_xpos[p.lidar_site])
        robot, geom = self._chassis_within(np.full(p.n_robots, self.max_range))
        if self._fixed.size:
            robot = np.concatenate([robot, np.repeat(np.arange(p.n_robots), self._fixed.size)])
            geom = np.concatenate([geom, np.tile(self._fixed, p.n_robots)])
            order = np.lexsort((geom, robot))
            robot, geom = robot[order], geom[order]
        return robot, geom

    def _chassis_within(self, radius: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(robot, chassis geom) pairs, sorted by robot then geom, of every other robot's chassis whose centre
        lies within ``radius[i]`` plus the largest chassis ``rb`` (and 1e-9 m) of robot i's sensor: all that
        its rays can hit nearer than ``radius[i]``. A k-d tree above :data:`DENSE_ROBOTS` robots."""
        d, p = self.physics.data, self.physics
        origin, centre = d.site_xpos[p.lidar_site], d.geom_xpos[self._chassis]
        reach = radius + self._reach
        if p.n_robots <= DENSE_ROBOTS:
            robot, j = np.nonzero(np.linalg.norm(centre[None, :, :] - origin[:, None, :], axis=2) <= reach[:, None])
        else:
            near = cKDTree(centre).sparse_distance_matrix(cKDTree(origin), float(reach.max(initial=0.0)),
                                                          output_type="ndarray")  # fmt: skip
            robot, j = near["j"].astype(np.int64), near["i"].astype(np.int64)
            keep = near["v"] <= reach[robot]
            robot, j = robot[keep], j[keep]
            order = np.lexsort((j, robot))  # self._chassis is sorted: j order is geom order
            robot, j = robot[order], j[order]
        geom = self._chassis[j]
        keep = self._geom_body[geom] != self._robot_body[robot]  # bodyexclude: a robot never sees itself
        return robot[keep], geom[keep]

    def needed_rays(self, pairs: NDArray[np.int64] | None = None) -> NDArray[np.bool_]:
        """(N, K) rays that may hit a visible geom within range (of ``pairs``' targets only, when given).

        The others are misses by construction (:meth:`candidates`). A planar ring meets the bounding sphere
        (radius ``rb``, centre at horizontal distance ``h`` and sensor-frame azimuth ``φ``) only within the
        azimuths ``φ ± asin(rb / h)``: each candidate (robot, geom) adds that interval of ray indices.
        Conservative by a margin of 1e-9 ray spacings.
        """
        return self._plan(pairs)[0]

    def _plan(self, pairs: NDArray[np.int64] | None) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
        """:meth:`needed_rays` and, per robot, the farthest a needed ray must see [m]: ``max_range``, or with
        ``pairs`` the largest ``|c - o| + rb`` over the robot's listed targets (no hit on them lies farther)."""
        return self._plan_at(pairs, self._site_xpos[self.physics.lidar_site],
                             self._site_xmat[self.physics.lidar_site].reshape(-1, 3, 3))  # fmt: skip

    def _pair_candidates(
        self, pairs: NDArray[np.int64], origin: NDArray[np.float64]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """:meth:`candidates` of ``pairs`` (the same arrays): the order and the ``bodyexclude`` filter depend
        on ``pairs`` alone, so they are worked out once per ``pairs`` array and only the range test is left."""
        cache = self._pair_cache
        if cache is None or cache[0] is not pairs:
            robot, geom = pairs[:, 0], self.physics.chassis_geom[pairs[:, 1]]
            keep = self._geom_body[geom] != self._robot_body[robot]  # bodyexclude: a robot never sees itself
            order = np.lexsort((geom[keep], robot[keep]))
            cache = self._pair_cache = (pairs, robot[keep][order], geom[keep][order])
        robot, geom = cache[1], cache[2]
        gap = self._geom_xpos[geom] - origin[robot]
        far = np.sqrt(np.add.reduce(gap * gap, axis=1)) > self.max_range + self._reach  # np.linalg.norm's
        return robot[~far], geom[~far]

    def _plan_at(
        self, pairs: NDArray[np.int64] | None, origin: NDArray[np.float64], rot: NDArray[np.float64]
    ) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
        """:meth:`_plan` with the sensors' positions ``origin`` (N, 3) and rotations ``rot`` (N, 3, 3)."""
        n, k = self.physics.n_robots, self.rays
        robot, geom = self.candidates() if pairs is None else self._pair_candidates(pairs, origin)
        if compiled.ENABLED and compiled.numpy_math_is_libm():  # the same bits compiled (lidar_kernel.py)
            from sim.sensors import lidar_kernel

            needed, cutoff = np.zeros((n, k), dtype=bool), np.zeros(n)
            if lidar_kernel.plan_rays(robot, geom, self._geom_xpos, origin, rot, self._rbound, k, self.max_range,
                                      pairs is not None, needed, cutoff):  # fmt: skip
                return needed, (np.full(n, self.max_range) if pairs is None else cutoff)
        return self._plan_numpy(robot, geom, origin, rot, pairs is not None)

    def _plan_numpy(
        self, robot: NDArray[np.int64], geom: NDArray[np.int64], origin: NDArray[np.float64],
        rot: NDArray[np.float64], with_cutoff: bool,
    ) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:  # fmt: skip
        """:meth:`_plan_at` of the candidates ``(robot, geom)`` in numpy."""
        n, k = self.physics.n_robots, self.rays
        local = np.einsum("mi,mij->mj", self._geom_xpos[geom] - origin[robot], rot[robot])  # (M, 3) sensor frame
        x, y = local[:, 0], local[:, 1]
        h = np.hypot(x, y)
        rb = self._rbound[geom]
        inside = h <= rb  # the sphere surrounds the sensor's axis: any ray may hit it
        spacing = k / (2.0 * np.pi)
        half = np.arcsin(np.minimum(rb / np.maximum(h, 1e-12), 1.0)) * spacing
        phi = np.arctan2(y, x) * spacing  # in ray spacings
        lo = np.ceil(phi - half - 1e-9).astype(np.int64)
        hi = np.floor(phi + half + 1e-9).astype(np.int64)
        count = np.where(inside, k, hi - lo + 1)
        count[h - rb > self.max_range] = 0
        lo[inside] = 0
        some = count > 0
        robot, lo, count = robot[some], lo[some], count[some]
        ends = np.cumsum(count)
        first = np.repeat(lo - (ends - count), count)  # ray index of each needed ray, less its position
        needed = np.zeros((n, k), dtype=bool)
        needed[np.repeat(robot, count), (first + np.arange(ends[-1] if ends.size else 0)) % k] = True
        if not with_cutoff:
            return needed, np.full(n, self.max_range)
        cutoff = np.zeros(n)
        far = local[some]
        reach = np.sqrt(np.add.reduce(far * far, axis=1)) + rb[some] + 1e-9  # |local|; rounding margin
        np.maximum.at(cutoff, robot, np.minimum(reach, self.max_range))
        return needed, cutoff

    def _scenes_for(self, slots: NDArray[np.int64]) -> list[NearbyScene]:
        """For each robot, the nearby scene of the smallest power-of-two slot count (at least 8) that holds its
        ``slots``: a ray costs O(bodies of its scene), so a robot with few neighbours does not pay for the
        most crowded."""
        size = np.maximum(8, 1 << np.ceil(np.log2(np.maximum(slots, 1))).astype(np.int64))
        for s in np.unique(size).tolist():
            if s not in self._scenes:
                p = self.physics
                self._scenes[s] = NearbyScene(p.model, p.data, int(p.chassis_geom[0]), self._fixed, s)
        return [self._scenes[s] for s in size.tolist()]

    def scan(self, pairs: NDArray[np.int64] | None = None) -> Scan:
        """Cast every robot's ring at the current state (kinematics must be current).

        With ``pairs`` (``(M, 2)`` observer, target rows; culling only) only the rays that may hit those
        targets are cast, each robot's with ``mj_multiRay``'s cutoff at the farthest point of its listed
        targets (:meth:`_plan`); the listed targets' hits are exactly the full scan's: every ray that hits one
        in the full scan is cast, and a geom the cutoff drops has no hit nearer than that point, so it can be
        neither the ray's first hit in the full scan nor hide a target. Other rays may read differently (a
        miss, or a farther hit): what the localization graph needs, at a fraction of the cost.
        """
        m, d, p = self.physics.model, self.physics.data, self.physics
        origin = self._site_xpos[p.lidar_site]  # (N, 3)
        rot = self._site_xmat[p.lidar_site].reshape(-1, 3, 3)  # sensor -> world
        n, k = p.n_robots, self.rays
        self.last_cast = None
        if self.cull:
            dist, geom = np.full((n, k), -1.0), np.full((n, k), -1, dtype=np.int32)
            needed, cutoff = self._plan_at(pairs, origin, rot)
            robot, ray = np.nonzero(needed)  # sorted by robot
            bounds = np.searchsorted(robot, self._row_bounds)
            vec = world_directions(rot, self.directions, robot, ray)  # (R, 3)
            dist_needed, geom_needed = np.empty(ray.size), np.empty(ray.size, dtype=np.int32)
            scanning = np.flatnonzero(bounds[1:] != bounds[:-1])
            if not self.nearby:  # few robots: the composed scene is small, and one fewer step per robot
                starts, cutoffs, flat = bounds.tolist(), cutoff.tolist(), vec.reshape(-1)
                for i in scanning.tolist():
                    a, b = starts[i], starts[i + 1]
                    mujoco.mj_multiRay(
                        m, d, origin[i], flat[3 * a : 3 * b], self.geomgroup, 1, self._bodies[i], geom_needed[a:b],
                        dist_needed[a:b], None, b - a, cutoffs[i],
                    )  # fmt: skip
            else:
                near_robot, near_geom = self._chassis_within(cutoff)  # what each robot's rays may hit, by robot
                held = np.searchsorted(near_robot, np.arange(n + 1))
                xpos, xmat = d.geom_xpos[near_geom], d.geom_xmat[near_geom]
                for i, scene in zip(scanning.tolist(), self._scenes_for(np.diff(held)[scanning]), strict=True):
                    a, b, c, e = bounds[i], bounds[i + 1], held[i], held[i + 1]
                    scene.hold(xpos[c:e], xmat[c:e])
                    mujoco.mj_multiRay(
                        scene.model, scene.data, origin[i], vec[a:b].reshape(-1), self.geomgroup, 1, -1,
                        geom_needed[a:b], dist_needed[a:b], None, int(b - a), cutoff[i],
                    )  # fmt: skip
                # the nearby scenes' geom ids back to the composed scene's: their fixed geoms first, then slots
                nf = self._fixed.size
                fixed, slot = (geom_needed >= 0) & (geom_needed < nf), geom_needed >= nf
                geom_needed[fixed] = self._fixed[geom_needed[fixed]]
                geom_needed[slot] = near_geom[np.repeat(held[:-1], np.diff(bounds))[slot] + geom_needed[slot] - nf]
            far = dist_needed > self.max_range  # (the rays not cast are misses already)
            if np.count_nonzero(far):
                dist_needed[far], geom_needed[far] = -1.0, -1
            dist[robot, ray], geom[robot, ray] = dist_needed, geom_needed
            self.last_cast = (robot, ray, dist_needed, geom_needed)
            return Scan(dist, geom, self.directions, origin)  # fancy indexing: origin is a new array
        else:
            if pairs is not None:
                raise ValueError("scan(pairs) needs the culling lidar (cull=True)")
            dist, geom = np.empty((n, k)), np.empty((n, k), dtype=np.int32)
            vec = world_directions(rot, self.directions, np.repeat(np.arange(n), k), np.tile(np.arange(k), n))
            vec = vec.reshape(n, k, 3)
            for i, body in enumerate(self._bodies):
                mujoco.mj_multiRay(
                    m, d, origin[i], vec[i].reshape(-1), self.geomgroup, 1, body, geom[i], dist[i], None, k,
                    self.max_range,
                )  # fmt: skip
        far = dist > self.max_range
        if far.any():
            dist[far], geom[far] = -1.0, -1
        return Scan(dist, geom, self.directions, origin.copy())
