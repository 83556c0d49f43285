"""The drive laws of sim/plants/mujoco/drive.py and the kinematics of estimator/diffdrive.py against closed
forms: feedback linearization of the look-ahead point, the wheel map and the dead reckoning (no MuJoCo here)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from estimator.diffdrive import DiffDriveGeometry, body_rates, lookahead_velocity, wheel_speeds
from sim.plants.mujoco.drive import Odometry, lookahead_rates, wheel_accelerations

GEOMETRY = DiffDriveGeometry(wheel_radius=0.1, track=0.42, lookahead=0.15, max_wheel_speed=20.0)


def test_lookahead_rates_give_the_commanded_point_acceleration() -> None:
    rng = np.random.default_rng(3)
    n, b = 200, GEOMETRY.lookahead
    a, heading = rng.normal(size=(n, 2)), rng.uniform(-np.pi, np.pi, n)
    v, omega = rng.normal(size=n), rng.normal(size=n)
    v_dot, omega_dot = lookahead_rates(a, heading, v, omega, b)
    # p̈ = (v̇ - b ω²) e1 + (v ω + b ω̇) e2 for p = c + b e1(θ)
    e1 = np.column_stack([np.cos(heading), np.sin(heading)])
    e2 = np.column_stack([-np.sin(heading), np.cos(heading)])
    p_ddot = (v_dot - b * omega**2)[:, None] * e1 + (v * omega + b * omega_dot)[:, None] * e2
    assert_allclose(p_ddot, a, atol=1e-12)


def test_lookahead_point_integrated_from_the_rates_follows_the_double_integrator() -> None:
    # the unicycle with the extension, integrated finely, moves its look-ahead point as r̈ = a(t)
    b, h, steps = GEOMETRY.lookahead, 1e-4, 20000
    state = np.array([0.0, 0.0, 0.4, 0.0, 0.0])  # axle x, y, θ, v, ω (at rest)

    def accel(t: float) -> np.ndarray:
        return np.array([[0.6 * np.cos(1.3 * t), 0.4 * np.sin(0.7 * t) + 0.2]])

    def f(t: float, s: np.ndarray) -> np.ndarray:
        v_dot, omega_dot = lookahead_rates(accel(t), s[2:3], s[3:4], s[4:5], b)
        return np.array([s[3] * np.cos(s[2]), s[3] * np.sin(s[2]), s[4], v_dot[0], omega_dot[0]])

    for k in range(steps):  # RK4
        t = k * h
        k1 = f(t, state)
        k2 = f(t + h / 2, state + h / 2 * k1)
        k3 = f(t + h / 2, state + h / 2 * k2)
        k4 = f(t + h, state + h * k3)
        state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    t_end = steps * h
    p = state[:2] + b * np.array([np.cos(state[2]), np.sin(state[2])])
    p0 = b * np.array([np.cos(0.4), np.sin(0.4)])
    # closed form of ∫∫ a: x = 0.6 (1 - cos 1.3t)/1.3², y = 0.4 (t/0.7 - sin(0.7t)/0.7²) + 0.1 t²
    expected = p0 + [0.6 * (1 - np.cos(1.3 * t_end)) / 1.3**2,
                     0.4 * (t_end / 0.7 - np.sin(0.7 * t_end) / 0.7**2) + 0.1 * t_end**2]  # fmt: skip
    assert_allclose(p, expected, atol=1e-9)
    pdot = lookahead_velocity(state[2:3], state[3:4], state[4:5], b)[0]
    assert_allclose(pdot, [0.6 * np.sin(1.3 * t_end) / 1.3, 0.4 * (1 - np.cos(0.7 * t_end)) / 0.7 + 0.2 * t_end],
                    atol=1e-9)  # fmt: skip


def test_wheel_map_and_its_inverse() -> None:
    rng = np.random.default_rng(4)
    v, omega = rng.normal(size=50), rng.normal(size=50)
    wheels = wheel_speeds(v, omega, GEOMETRY)
    assert_allclose(body_rates(wheels, GEOMETRY), (v, omega), atol=1e-12)
    # turning in place at 1 rad/s: each wheel covers L/2 per radian
    assert_allclose(wheel_speeds(np.zeros(1), np.ones(1), GEOMETRY), [[-2.1, 2.1]])
    # wheel accelerations are the same linear map of (v̇, ω̇)
    a, heading, setpoints = rng.normal(size=(50, 2)), rng.uniform(-3, 3, 50), wheels
    v_dot, omega_dot = lookahead_rates(a, heading, v, omega, GEOMETRY.lookahead)
    assert_allclose(wheel_accelerations(a, heading, setpoints, GEOMETRY), wheel_speeds(v_dot, omega_dot, GEOMETRY))


def test_odometry_is_exact_on_straight_lines_and_within_its_bound_on_arcs() -> None:
    g, v, omega, dt, steps = GEOMETRY, 1.0, 0.8, 0.1, 50
    odo = Odometry(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), np.zeros((2, 2)), g)
    angles = np.zeros((2, 2))
    for k in range(1, steps + 1):
        rates = wheel_speeds(np.array([v, v]), np.array([0.0, omega]), g)
        angles = angles + dt * rates
        odo.update(angles, np.array([0.0, omega * k * dt]))
    t = steps * dt
    assert_allclose(odo.pose[0], [v * t, 0.0, 0.0], atol=1e-12)
    arc = np.array([v / omega * np.sin(omega * t), v / omega * (1 - np.cos(omega * t))])
    # the mid-heading chord is short of the arc by (Δθ)²/24 per step, Δθ = ω dt
    bound = v * t * (omega * dt) ** 2 / 24 * 1.01
    assert np.linalg.norm(odo.pose[1, :2] - arc) <= bound
    assert odo.pose[1, 2] == pytest.approx((omega * t + np.pi) % (2 * np.pi) - np.pi)
    th = odo.pose[:, 2]
    assert_allclose(odo.control_points(), odo.pose[:, :2] + g.lookahead * np.column_stack([np.cos(th), np.sin(th)]))


def test_bad_geometry_and_shapes_are_rejected() -> None:
    with pytest.raises(ValueError, match="must be > 0"):
        DiffDriveGeometry(wheel_radius=0.1, track=0.42, lookahead=0.0, max_wheel_speed=20.0)
    with pytest.raises(ValueError, match=r"pose0 \(N, 3\) and wheel_angles0 \(N, 2\) expected"):
        Odometry(np.zeros((2, 2)), np.zeros((2, 2)), GEOMETRY)
