"""The compiled hot paths of the MuJoCo closed loop give numpy's bits (``sim/plants/mujoco/compiled.py``).

Each kernel is checked, bit for bit, against its numpy path, and the numpy paths (rewritten in fewer calls
for the same reason) against a second implementation written here the way the code read before: the drive
tick from ``to_body``/``wheel_speeds``/``body_rates``/``lookahead_velocity``, the heading from the
quaternion, the circle fits from ``np.repeat``/``np.concatenate``/``np.add.reduceat``. Inputs are random,
with the wheel-speed and torque limits cutting in some ticks and robots, and circle groups of every size
from 2 hits to past the kernel's pairwise-sum block (where it hands the fit back to numpy).
"""

from __future__ import annotations

import numpy as np
import pytest

from estimator.diffdrive import DiffDriveGeometry, body_rates, lookahead_velocity, to_body, wheel_speeds
from sim.plants.mujoco import drive_kernel
from sim.plants.mujoco.drive import DiffDriveDrive
from sim.sensors import lidar, lidar_kernel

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
        a, c, b, gx, gy = (np.add.reduceat(terms, starts, axis=0) + [lidar.FIT_DAMPING, lidar.FIT_DAMPING, 0, 0, 0]).T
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
    want = reference_fit(points, counts, radius, lidar.FIT_ITERATIONS)
    assert same_bits(lidar.fit_circle_centres(points, counts, radius), want)  # compiled, or handed back
    centre = np.empty((counts.size, 2))
    took = lidar_kernel.fit_circles(points, counts, np.cumsum(counts) - counts, radius, lidar.FIT_ITERATIONS,
                                    lidar.FIT_DAMPING, centre, np.empty((points.shape[0], 5)))  # fmt: skip
    assert took == (counts.max() <= lidar_kernel.PAIRWISE_BLOCK + 1)
    if took:
        assert same_bits(centre, want)
    monkeypatch.setattr(lidar.compiled, "ENABLED", False)
    assert same_bits(lidar.fit_circle_centres(points, counts, radius), want)  # the numpy path
