"""The compiled hot paths of the MuJoCo closed loop give numpy's bits (``sim/plants/mujoco/compiled.py``).

Each kernel is checked, bit for bit, against its numpy path, and the numpy paths (rewritten in fewer calls
for the same reason) against a second implementation written here the way the code read before: the drive
tick from ``to_body``/``wheel_speeds``/``body_rates``/``lookahead_velocity``, the heading from the
quaternion, the circle fits from ``np.repeat``/``np.concatenate``/``np.add.reduceat``. Inputs are random,
with the wheel-speed and torque limits cutting in some ticks and robots, and circle groups of every size
from 2 hits to past the kernel's pairwise-sum block (where it hands the fit back to numpy). The lidar's ray
plan is checked against its numpy path on random candidates and on the knife edges of its 1e-9 margin, and
the drive tick on MjData's arrays (``physics_tick``) against the long way round on two identical plants.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from estimator.diffdrive import DiffDriveGeometry, body_rates, lookahead_velocity, to_body, wheel_speeds
from sim.plants.mujoco import drive_kernel
from sim.plants.mujoco.drive import DiffDriveDrive
from sim.sensors import lidar_detection, lidar_kernel, lidar_rays

GEOMETRY = DiffDriveGeometry(wheel_radius=0.1, track=0.42, lookahead=0.15, max_wheel_speed=20.0)
H = 0.02  # [s] a 50-Hz drive tick


class ReferenceDrive:
    """The drive tick as it was written before the compiled path: the functions of estimator.diffdrive."""

    def __init__(self, pdot0, band):
        self.pdot_des, self.band = pdot0.copy(), band
        n = pdot0.shape[0]
        self.speed_ticks, self.torque_ticks = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)

    def tick(self, a, heading, setpoints, now):
        g, h, b = GEOMETRY, H, GEOMETRY.lookahead
        c, s = np.cos(heading), np.sin(heading)
        v, side = to_body(self.pdot_des, c, s)
        target = wheel_speeds(v, side / b, g)
        peak = np.abs(target).max(axis=1)
        over = peak > g.max_wheel_speed
        if over.any():
            target = target * np.where(over, g.max_wheel_speed / np.maximum(peak, 1e-300), 1.0)[:, None]
            self.speed_ticks += over
        reachable = np.minimum(np.maximum(target, now - self.band), now + self.band)
        torque = (reachable != target).any(axis=1)
        self.torque_ticks += torque
        cut = over | torque
        v, omega = body_rates(reachable, g)
        if cut.any():
            self.pdot_des = np.where(cut[:, None], lookahead_velocity(heading, v, omega, b), self.pdot_des)
        along, across = to_body(a, c, s)
        accel = wheel_speeds(along + b * omega * omega, (across - v * omega) / b, g) + (reachable - setpoints) / h
        self.pdot_des = self.pdot_des + h * a
        return accel, torque


def same_bits(x, y) -> bool:
    x, y = np.asarray(x), np.asarray(y)
    return x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes()


@pytest.mark.parametrize("speed", [0.2, 2.5])  # [m/s]: within the wheel speed limits, and beyond them
def test_the_drive_tick_compiled_and_in_numpy_is_the_reference(speed, monkeypatch):
    rng = np.random.default_rng(11)
    n, ticks = 40, 60
    pdot0 = rng.normal(0.0, speed, (n, 2))
    band = rng.uniform(0.5, 5.0, (n, 2))  # the torque limit cuts in some ticks and robots
    fast = DiffDriveDrive(GEOMETRY, H, pdot0, torque_band=band, compiled=True)
    slow = DiffDriveDrive(GEOMETRY, H, pdot0, torque_band=band, compiled=False)
    ref = ReferenceDrive(pdot0, band)
    numpy_ticks = []
    original = DiffDriveDrive._tick_numpy

    def counted(self, *args):
        numpy_ticks.append(self.compiled)
        return original(self, *args)

    monkeypatch.setattr(DiffDriveDrive, "_tick_numpy", counted)
    cut_somewhere = 0
    for _ in range(ticks):
        a = rng.normal(0.0, 2.0 * speed, (n, 2))
        heading = rng.uniform(-np.pi, np.pi, n)
        setpoints, now = rng.normal(0.0, 2.0, (n, 2)), rng.normal(0.0, 2.0, (n, 2))  # [rad/s]
        want, torque = ref.tick(a, heading, setpoints, now)
        for drive in (fast, slow):
            got = drive.tick(a, heading, setpoints, now)
            assert same_bits(got, want)
            assert same_bits(drive.pdot_des, ref.pdot_des)
            assert np.array_equal(drive.last_torque_limited, torque)
            assert np.array_equal(drive.torque_saturated_ticks, ref.torque_ticks)
            assert np.array_equal(drive.speed_saturated_ticks, ref.speed_ticks)
        cut_somewhere += int(torque.any())
    assert 0 < cut_somewhere  # the torque limit was exercised
    kernel_ticks = ticks - sum(numpy_ticks)  # ticks of `fast` that the kernel took
    if speed < 1.0:
        assert ref.speed_ticks.sum() == 0 and kernel_ticks == ticks  # every tick compiled
    else:
        assert ref.speed_ticks.sum() > 0 and 0 <= kernel_ticks < ticks  # at the speed limit: numpy's tick


def test_a_nan_or_inf_in_one_robot_leaves_the_others_as_the_reference():
    """NaN spreads through max(): one robot's NaN target must not switch the speed limit off for the rest.
    Robot 0 has a NaN heading (then a NaN command, then an infinite one), robot 1 asks for 2.5 times its
    wheel speed limit; a scalar torque band, as the plant passes it."""
    n = 4
    pdot0 = np.array([[0.3, 0.0], [5.0, 0.0], [0.2, 0.1], [0.0, 0.0]])
    fast = DiffDriveDrive(GEOMETRY, H, pdot0, torque_band=3.0, compiled=True)
    slow = DiffDriveDrive(GEOMETRY, H, pdot0, torque_band=3.0, compiled=False)
    ref = ReferenceDrive(pdot0, 3.0)
    rng = np.random.default_rng(2)
    for bad in ("heading", "nan u", "inf u"):
        heading = rng.uniform(-np.pi, np.pi, n)
        a = rng.normal(0.0, 0.5, (n, 2))
        if bad == "heading":
            heading[0] = np.nan
        else:
            a[0, 0] = np.nan if bad == "nan u" else np.inf
        setpoints, now = rng.normal(0.0, 2.0, (n, 2)), rng.normal(0.0, 2.0, (n, 2))
        with np.errstate(invalid="ignore"):
            want, torque = ref.tick(a, heading, setpoints, now)
            for drive in (fast, slow):
                got = drive.tick(a, heading, setpoints, now)
                np.testing.assert_array_equal(got, want)  # NaN where the reference has NaN
                assert same_bits(got[1:], want[1:]) and same_bits(drive.pdot_des[1:], ref.pdot_des[1:])
                assert np.array_equal(drive.speed_saturated_ticks, ref.speed_ticks)
                assert np.array_equal(drive.last_torque_limited, torque)
    assert ref.speed_ticks[1] > 0  # robot 1 was held to its limit in spite of robot 0


def test_the_heading_arguments_are_the_quaternion_formula():
    rng = np.random.default_rng(5)
    n = 25
    sensordata = rng.normal(size=8 * n)
    columns = rng.permutation(8 * n)[: 4 * n].reshape(4, n)  # rows w, x, y, z of each robot's quaternion
    y, x = np.empty(n), np.empty(n)
    drive_kernel.heading_arguments(sensordata, columns, columns[[3, 2, 2, 3]].copy(), y, x)
    w, qx, qy, qz = sensordata[columns]
    assert same_bits(y, 2.0 * (w * qz + qx * qy))
    assert same_bits(x, 1.0 - 2.0 * (qy * qy + qz * qz))


def reference_fit(points, counts, radius, iterations):
    """fit_circle_centres as it was written before the compiled path."""
    starts = np.cumsum(counts) - counts
    mean = np.add.reduceat(points, starts, axis=0) / counts[:, None]
    centre = mean * (1.0 + radius / np.hypot(mean[:, 0], mean[:, 1]))[:, None]
    for _ in range(iterations):
        d = points - np.repeat(centre, counts, axis=0)
        rho = np.hypot(d[:, 0], d[:, 1])
        jac = d / -rho[:, None]
        terms = np.concatenate([jac * jac, jac[:, :1] * jac[:, 1:], jac * (rho - radius)[:, None]], axis=1)
        damping = [lidar_detection.FIT_DAMPING, lidar_detection.FIT_DAMPING, 0, 0, 0]
        a, c, b, gx, gy = (np.add.reduceat(terms, starts, axis=0) + damping).T
        centre = centre - np.column_stack([c * gx - b * gy, a * gy - b * gx]) / (a * c - b * b)[:, None]
    return centre


def arcs(rng, counts, radius):
    """Noisy hits on the near side of circles of ``radius`` 0.5-12 m away, grouped as ``counts``."""
    out = []
    for m in counts:
        centre = rng.uniform(0.5, 12.0) * np.array([np.cos(t := rng.uniform(-np.pi, np.pi)), np.sin(t)])
        angle = t + np.pi + rng.uniform(-1.2, 1.2, m)  # the side facing the observer at the origin
        out.append(centre + radius * np.column_stack([np.cos(angle), np.sin(angle)]) + rng.normal(0, 0.01, (m, 2)))
    return np.concatenate(out)


@pytest.mark.parametrize("sizes", [range(2, 40), range(120, 136), [2, 3, 200, 5]])
def test_the_circle_fits_compiled_and_in_numpy_are_the_reference(sizes, monkeypatch):
    rng = np.random.default_rng(len(sizes))
    radius = 0.2
    counts = np.array(list(sizes), dtype=np.int64)
    points = arcs(rng, counts, radius)
    want = reference_fit(points, counts, radius, lidar_detection.FIT_ITERATIONS)
    assert same_bits(lidar_detection.fit_circle_centres(points, counts, radius), want)  # compiled, or handed back
    centre = np.empty((counts.size, 2))
    took = lidar_kernel.fit_circles(points, counts, np.cumsum(counts) - counts, radius,
                                    lidar_detection.FIT_ITERATIONS, lidar_detection.FIT_DAMPING, centre,
                                    np.empty((points.shape[0], 5)))  # fmt: skip
    assert took == (counts.max() <= lidar_kernel.PAIRWISE_BLOCK + 1)
    if took:
        assert same_bits(centre, want)
    monkeypatch.setattr(lidar_detection.compiled, "ENABLED", False)
    assert same_bits(lidar_detection.fit_circle_centres(points, counts, radius), want)  # the numpy path


def random_rotations(rng, n, planar):
    """(n, 3, 3) sensor -> world rotations: yaw only (a level robot), or any (a tipped one)."""
    if planar:
        yaw = rng.uniform(-np.pi, np.pi, n)
        c, s, z, o = np.cos(yaw), np.sin(yaw), np.zeros(n), np.ones(n)
        return np.stack([c, -s, z, s, c, z, z, z, o], axis=1).reshape(n, 3, 3)
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return np.ascontiguousarray(q)


def plan_case(rng, planar, n=30, geoms=60, m=400):
    """Random candidates: sensors and geoms scattered over 30 m, bounding spheres 0.05-3 m (some around a
    sensor), pairs drawn with repeats, some out of range, some straight behind a sensor (the ±π seam)."""
    origin = rng.uniform(0.0, 30.0, (n, 3)) * [1.0, 1.0, 0.01]
    xpos = rng.uniform(0.0, 30.0, (geoms, 3)) * [1.0, 1.0, 0.01]
    rot = random_rotations(rng, n, planar)
    inner = np.arange(n // 3)  # geom g centred next to sensor g: the sensor is inside its sphere
    robot = np.concatenate([rng.integers(0, n, m), inner])
    geom = np.concatenate([rng.integers(n // 3, geoms, m), inner])
    order = np.argsort(robot, kind="stable")
    robot, geom = robot[order], geom[order]
    xpos[inner] = origin[inner] + [0.05, 0.0, 0.0]
    behind = rng.choice(np.flatnonzero(geom >= n // 3), 20, replace=False)  # on the sensor's -x axis: ±π
    xpos[geom[behind]] = origin[robot[behind]] - 4.0 * rot[robot[behind], :, 0]
    rbound = rng.uniform(0.05, 3.0, geoms)
    return robot, geom, xpos, origin, rot, rbound


@pytest.mark.parametrize("planar", [True, False])
@pytest.mark.parametrize("rays", [360, 7])
def test_the_ray_plan_compiled_is_the_numpy_plan(planar, rays):
    rng = np.random.default_rng(rays + planar)
    for max_range in (6.0, 40.0):
        robot, geom, xpos, origin, rot, rbound = case = plan_case(rng, planar)
        n = origin.shape[0]
        owner = SimpleNamespace(physics=SimpleNamespace(n_robots=n), rays=rays, _geom_xpos=xpos, _rbound=rbound,
                                max_range=max_range)  # fmt: skip
        for with_cutoff in (True, False):
            want = lidar_rays.Lidar._plan_numpy(owner, robot, geom, origin, rot, with_cutoff)
            needed, cutoff = np.zeros((n, rays), dtype=bool), np.zeros(n)
            assert lidar_kernel.plan_rays(*case[:5], rbound, rays, max_range, with_cutoff, needed, cutoff)
            assert same_bits(needed, want[0])
            if with_cutoff:
                assert same_bits(cutoff, want[1])
            else:
                assert not cutoff.any()
        assert 0 < np.count_nonzero(needed) < needed.size and np.all(needed.sum(axis=1)[: n // 3] == rays)


def test_a_ray_plan_with_a_nan_is_handed_back_to_numpy():
    rng = np.random.default_rng(2)
    robot, geom, xpos, origin, rot, rbound = plan_case(rng, True)
    n = origin.shape[0]
    for bad in (xpos, origin, rot, rbound):
        bad.reshape(-1)[-1] = np.nan
        needed, cutoff = np.zeros((n, 360), dtype=bool), np.zeros(n)
        assert not lidar_kernel.plan_rays(robot, np.append(geom[:-1], xpos.shape[0] - 1), xpos, origin, rot, rbound,
                                          360, 6.0, True, needed, cutoff)  # fmt: skip
        assert not needed.any() and not cutoff.any()
        bad.reshape(-1)[-1] = 1.0


def test_the_ray_plan_compiled_is_the_numpy_plan_on_its_knife_edges():
    # one level sensor at the origin facing +x; geoms 0-3 put an interval end 5e-10 ray spacings inside the
    # plan's 1e-9 margin or 5e-10 outside it, 4 sits on its sphere's surface (h = rb: every ray), 5 exactly
    # max_range beyond it (still planned), 6-7 straight behind on either side of arctan2's seam
    rays, max_range, spacing = 360, 6.0, 360 / (2.0 * np.pi)
    h, rb = 3.0, 0.4
    half = np.arcsin(rb / h) * spacing
    phi = [17 + half + 5e-10, 17 + half + 1.5e-9, 40 - half - 5e-10, 40 - half - 1.5e-9]
    xpos = [[h * np.cos(a / spacing), h * np.sin(a / spacing), 0.0] for a in phi]
    xpos += [[rb, 0.0, 0.0], [max_range + rb, 0.0, 0.0], [-h, 1e-300, 0.0], [-h, -1e-300, 0.0]]
    xpos, m = np.array(xpos), len(xpos)
    rbound, origin, rot = np.full(m, rb), np.zeros((1, 3)), np.eye(3)[None].copy()
    owner = SimpleNamespace(physics=SimpleNamespace(n_robots=1), rays=rays, _geom_xpos=xpos, _rbound=rbound,
                            max_range=max_range)  # fmt: skip
    plans = []
    for g in range(m):  # each geom alone, so that its own interval ends decide
        robot, geom = np.zeros(1, dtype=np.int64), np.array([g], dtype=np.int64)
        want = lidar_rays.Lidar._plan_numpy(owner, robot, geom, origin, rot, True)
        needed, cutoff = np.zeros((1, rays), dtype=bool), np.zeros(1)
        assert lidar_kernel.plan_rays(robot, geom, xpos, origin, rot, rbound, rays, max_range, True, needed, cutoff)
        assert same_bits(needed, want[0]) and same_bits(cutoff, want[1]), g
        plans.append(np.flatnonzero(needed[0]))
    width = int(np.floor(2 * half))  # rays in an interval of 2 half-widths that starts on a ray
    assert [p[0] for p in plans[:2]] == [17, 18] and [p[-1] for p in plans[2:4]] == [40, 39]
    assert plans[0].size == width + 1 and plans[4].size == rays and plans[5].size > 0
    behind = np.arange(int(np.ceil(180 - half - 1e-9)), int(np.floor(180 + half + 1e-9)) + 1) % rays
    assert np.array_equal(plans[6], np.sort(behind)) and np.array_equal(plans[7], plans[6])


def test_the_drive_tick_on_the_physics_arrays_is_the_long_way_round():
    # Two identical 12-robot plants, one ticking through drive_kernel.physics_tick (headings, setpoints and
    # speeds read and controls written in one call), one the long way (Physics.headings, the numpy tick,
    # set_controls). Commands from gentle to violent, so the torque band and the wheel speed limit (where
    # physics_tick hands back) both cut in; every state array must stay the same bits.
    from tests.conftest import mujoco_plant

    rng = np.random.default_rng(4)
    r0 = np.stack(np.meshgrid(np.arange(4) * 2.0, np.arange(3) * 2.0), -1).reshape(-1, 2)
    heading = rng.uniform(-np.pi, np.pi, r0.shape[0])
    fused, long = (mujoco_plant(r0, initial_heading=heading) for _ in range(2))
    long.drive.compiled = False  # tick_physics declines; drive.tick runs its numpy path
    assert fused.drive.compiled
    handed_back = 0
    original = fused.drive.tick_physics

    def counting(a, physics):
        nonlocal handed_back
        done = original(a, physics)
        handed_back += not done
        return done

    fused.drive.tick_physics = counting
    for scale in [0.3] * 10 + [6.0] * 10 + [40.0] * 5:
        u = rng.normal(0.0, scale, r0.shape)
        fused.step(u)
        long.step(u)
        for name in ("qpos", "qvel", "act", "ctrl", "sensordata"):
            assert same_bits(getattr(fused.physics.data, name), getattr(long.physics.data, name)), name
        assert same_bits(fused.drive.pdot_des, long.drive.pdot_des)
    for name in ("torque_saturated_ticks", "speed_saturated_ticks"):
        assert same_bits(getattr(fused.drive, name), getattr(long.drive, name))
    assert same_bits(fused.force_saturated_ticks, long.force_saturated_ticks)
    assert fused.drive.torque_saturated_ticks.sum() > 0 and fused.drive.speed_saturated_ticks.sum() > 0
    assert 0 < handed_back < 25 * fused.rates.ticks_per_step  # the speed limit took some ticks, not all


def test_the_kernels_stand_aside_where_numpy_trigonometry_is_not_the_c_librarys(monkeypatch):
    # numpy_math_is_libm holds here (the kernels' equality tests above rely on it) and catches a 1-ulp change
    from sim.plants.mujoco import compiled
    from tests.conftest import mujoco_plant

    assert compiled.numpy_math_is_libm.__wrapped__()
    cos = np.cos
    monkeypatch.setattr(np, "cos", lambda a: np.nextafter(cos(a), np.inf))
    assert not compiled.numpy_math_is_libm.__wrapped__()
    monkeypatch.setattr(np, "cos", cos)
    # where it fails, the drive ticks the long way and the ray plan is numpy's: neither kernel is called
    monkeypatch.setattr(compiled, "numpy_math_is_libm", lambda: False)

    def refuse(*args):
        raise AssertionError("a kernel that should stand aside was called")

    monkeypatch.setattr(drive_kernel, "physics_tick", refuse)
    monkeypatch.setattr(lidar_kernel, "plan_rays", refuse)
    r0 = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    p = mujoco_plant(r0)
    assert not p.drive.tick_physics(np.zeros((3, 2)), p.physics)
    p.step(np.ones((3, 2)))  # the long way round
    ring = lidar_rays.Lidar(p.physics, 90, 10.0)
    assert ring.cull and (ring.scan().geom >= 0).any()  # culled, planned in numpy


def test_a_halted_diffdrive_robot_stays_put_while_the_others_tick_compiled():
    # MujocoPlant.step takes the long way for every tick while a robot is halted (its wheels locked)
    from tests.conftest import mujoco_plant

    r0 = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])
    p = mujoco_plant(r0)
    p.halt(np.array([1]))
    u = np.full((4, 2), 0.8)
    calls = 0
    original = p.drive.tick_physics

    def counting(a, physics):
        nonlocal calls
        calls += 1
        return original(a, physics)

    p.drive.tick_physics = counting
    for _ in range(10):
        p.step(u)
    moved = np.linalg.norm(p.r - r0, axis=1)
    assert calls == 0 and moved[1] < 0.01 and (moved[[0, 2, 3]] > 0.2).all(), moved
    assert np.array_equal(p.physics.wheel_setpoints()[1], [0.0, 0.0])
