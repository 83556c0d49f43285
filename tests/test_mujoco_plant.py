"""The MuJoCo plant keeps the point plant's contract and realises the commanded accelerations: the control
point follows the double integrator within the wheel servos' lag, odometry follows the truth, saturation
is reported, and a seed fixes the run."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from sim.plants.mujoco import config
from sim.plants.mujoco import scene as mp
from sim.plants.mujoco.plant import MujocoPlant, Rates
from sim.scenario import PlantConfig
from tests.conftest import PAPER10_REFERENCE, mujoco_plant

DT = 0.1  # [s] paper10's control sample time
ROBOTS = config.ROBOTS
SCENE = {"arena": PlantConfig().arena, "physics_rate_hz": PlantConfig().physics_rate_hz}


def plant(r0=PAPER10_REFERENCE, robot="diffdrive", sigma=0.0, seed=0, **kw) -> MujocoPlant:
    return mujoco_plant(r0, dt=DT, sigma=sigma, rng=np.random.default_rng(seed), robot=robot, **kw)


def acceleration_profile(k: int) -> np.ndarray:
    """A smooth planar acceleration [m/s²] at step k: up to 0.94 m/s², speeds up to 1.3 m/s over 5 s."""
    t = k * DT
    return np.array([0.8 * np.sin(2 * np.pi * t / 5.0), 0.5 * np.cos(2 * np.pi * t / 4.0)])


@pytest.mark.parametrize("robot", ROBOTS)
def test_contract_shapes_start_and_input_checks(robot: str) -> None:
    p = plant(robot=robot)
    assert p.kind == "mujoco" and p.n_robots == 10
    assert p.r.shape == p.v.shape == (10, 2) and p.r.dtype == p.v.dtype == np.float64
    assert_allclose(p.r, PAPER10_REFERENCE, atol=1e-3)  # seated on the floor: sub-millimetre settling
    assert_allclose(p.v, 0.0, atol=1e-3)
    r_before = p.r
    p.step(np.zeros((10, 2)))
    assert p.r is not r_before  # new arrays every step, as the point plant does
    with pytest.raises(ValueError, match=r"u: expected \(10, 2\), got \(10, 3\)"):
        p.step(np.zeros((10, 3)))
    with pytest.raises(ValueError, match=r"r0 and v0: expected \(N, 2\)"):
        MujocoPlant(np.zeros(2), np.zeros(2), DT, 0.0, np.random.default_rng(0), PlantConfig(kind="mujoco"))
    with pytest.raises(ValueError, match="robots 1 and 2 start 0.500 m apart"):
        plant([[0.0, 0.0], [0.5, 0.0]], robot=robot)


@pytest.mark.parametrize("robot", ROBOTS)
def test_same_seed_same_run_other_seed_other_run(robot: str) -> None:
    u = np.tile([0.3, -0.2], (10, 1))
    runs = []
    for seed in (5, 5, 6):
        p = plant(robot=robot, sigma=0.5, seed=seed)
        for _ in range(10):
            p.step(u)
        runs.append((p.r, p.v))
    assert_array_equal(runs[0][0], runs[1][0]) and assert_array_equal(runs[0][1], runs[1][1])
    assert not np.allclose(runs[0][0], runs[2][0])


@pytest.mark.parametrize(
    ("robot", "position_tol", "velocity_tol"), [("diffdrive", 0.008, 0.006), ("omni", 0.002, 0.001)]
)
def test_control_point_follows_a_commanded_acceleration_profile(robot, position_tol, velocity_tol) -> None:
    """Budget (diffdrive): the point lags the double integrator by the wheel servos' time constant,
    τ_v ≈ 5 ms rolling and τ_ω ≈ 7 ms turning (``Physics.servo_lags``), so |Δr| ≤ τ max|v| ≈ 7 mm at 1.3 m/s
    and |Δv| ≤ τ max|a| plus soft-contact creep, a few mm/s. Omni: force control, only the slide damping's
    compensation at the drive rate and the zero-order hold differ (1-2 mm)."""
    p = plant([[0.0, 0.0], [3.0, 1.0]], robot=robot, initial_heading=np.array([0.0, 2.0]))
    tau = max(p.physics.servo_lags()) if robot == "diffdrive" else 0.0
    r, v = p.r.copy(), p.v.copy()
    worst_r = worst_v = speed = 0.0
    for k in range(50):
        u = np.tile(acceleration_profile(k), (2, 1))
        p.step(u)
        r, v = r + DT * v + 0.5 * DT**2 * u, v + DT * u  # the exact double integrator under a held u
        worst_r = max(worst_r, np.max(np.linalg.norm(p.r - r, axis=1)))
        worst_v = max(worst_v, np.max(np.linalg.norm(p.v - v, axis=1)))
        speed = max(speed, np.max(np.linalg.norm(v, axis=1)))
    assert speed > 1.2  # the profile is not trivial
    assert worst_r <= position_tol and worst_v <= velocity_tol
    if robot == "diffdrive":
        assert worst_r <= tau * speed + 0.002
    stats = p.stats()
    assert stats["mujoco_warnings"] == {} and max(stats["force_saturation_fraction"]) == 0.0


def test_odometry_of_a_commanded_square_stays_within_a_centimetre() -> None:
    """A 2 m square (8 m) of rest-to-rest cubic sides, tracked by u = a_ref + 6 ė + 9 e on the true state.
    Encoders and the heading sensor dead-reckon the axle within 1 cm (measured: 2 mm; the heading sensor is
    exact in simulation, so the error is the encoders': soft-contact creep and the wheels' 0.1 mm sinking)."""
    side, t_side = 2.0, 4.0
    corners = np.array([[0, 0], [side, 0], [side, side], [0, side], [0, 0]], dtype=float)
    p = plant([[0.0, 0.0]])
    worst, travelled, previous = 0.0, 0.0, p.r.copy()
    for k in range(int(4 * t_side / DT) + 10):
        t = k * DT
        side_k, s = min(int(t // t_side), 3), min(t / t_side - min(int(t // t_side), 3), 1.0)
        a, b = corners[side_k], corners[side_k + 1]
        r_ref = a + (b - a) * (3 * s**2 - 2 * s**3)
        v_ref = (b - a) * (6 * s - 6 * s**2) / t_side
        a_ref = (b - a) * (6 - 12 * s) / t_side**2 if s < 1 else 0 * a
        p.step((a_ref + 6.0 * (v_ref - p.v[0]) + 9.0 * (r_ref - p.r[0]))[None])
        truth = p.physics.axle_poses()[0]
        worst = max(worst, float(np.linalg.norm(p.odometry.pose[0, :2] - truth[:2])))
        travelled += float(np.linalg.norm(p.r - previous))
        previous = p.r.copy()
    assert travelled == pytest.approx(8.0, abs=0.05)
    assert np.linalg.norm(p.r[0] - corners[0]) < 0.01  # back at the start
    assert worst < 0.01
    assert np.linalg.norm(p.odometry.control_points()[0] - p.r[0]) < 0.01
    headings = p.physics.headings()
    assert abs((p.odometry.pose[0, 2] - headings[0] + np.pi) % (2 * np.pi) - np.pi) < 1e-9


def test_diffdrive_saturation_is_reported_not_hidden() -> None:
    p = plant([[0.0, 0.0], [0.0, 3.0]], initial_heading=np.array([0.0, 1.0]))
    for _ in range(20):
        p.step(np.array([[3.5, 0.0], [0.0, 0.3]]))  # 3.5 m/s²: beyond the torque limit, then the 2 m/s top speed
    stats = p.stats()
    speed = np.linalg.norm(p.v, axis=1)
    assert speed[0] == pytest.approx(2.0, abs=0.01)  # the wheel speed limit, 20 rad/s x 0.1 m
    assert stats["speed_saturation_fraction"][0] > 0.5 and stats["force_saturation_fraction"][0] > 0.2
    assert stats["speed_saturation_fraction"][1] == stats["force_saturation_fraction"][1] == 0.0
    assert stats["drive_ticks"] == 20 * 5 and stats["mujoco_warnings"] == {}


def test_omni_force_saturation_is_reported_and_heading_held() -> None:
    p = plant([[0.0, 0.0], [0.0, 3.0]], robot="omni", initial_heading=0.7)
    for _ in range(10):
        p.step(np.array([[10.0, 0.0], [0.0, 1.0]]))  # 10 m/s² is twice the 77.5 N push limit
    stats = p.stats()
    assert stats["force_saturation_fraction"] == [1.0, 0.0]
    # the push limits apply along the base's slide axes (turned by 0.7 rad): the larger component is at
    # 77.5 N and the force keeps the commanded direction
    limit = 77.5 / np.cos(0.7) / 15.5  # [m/s²]
    assert p.v[0, 0] == pytest.approx(limit, rel=0.02) and abs(p.v[0, 1]) < 1e-3
    assert p.v[1, 1] == pytest.approx(1.0, rel=0.01)
    assert_allclose(p.physics.headings(), 0.7, atol=1e-3)


def test_initial_heading_and_moving_start() -> None:
    p = plant([[0.0, 0.0], [3.0, 0.0]], initial_heading=np.array([0.3, -2.0]))
    assert_allclose(p.physics.headings(), [0.3, -2.0], atol=1e-3)
    r0 = np.array([[0.0, 0.0], [3.0, 0.0]])
    v0 = np.array([[0.0, 1.0], [0.5, 0.5]])
    moving = mujoco_plant(r0, v0, dt=DT)
    assert_allclose(moving.physics.headings(), [np.pi / 2, np.pi / 4], atol=1e-9)  # along v0
    assert_allclose(moving.v, v0, atol=1e-9)
    moving.step(np.zeros((2, 2)))
    assert_allclose(moving.v, v0, atol=0.01)  # and it keeps moving


def test_plant_config_and_rates() -> None:
    config = PlantConfig(kind="mujoco", robot="omni", physics_rate_hz=1000.0, control_rate_hz=100.0, arena="walled",
                         initial_heading=0.5)  # fmt: skip
    p = MujocoPlant(PAPER10_REFERENCE, np.zeros((10, 2)), DT, 0.0, np.random.default_rng(0), config)
    assert p.robot == "omni" and p.physics.model.opt.timestep == pytest.approx(1e-3)
    assert (p.rates.ticks_per_step, p.rates.physics_per_tick) == (10, 10)
    assert p.physics.model.ngeom > 10 * 6 + 1  # the walls are there
    assert Rates.of(0.1, 500.0, 50.0) == Rates(500.0, 50.0, 5, 10)
    with pytest.raises(ValueError, match="dt \\* control_rate_hz must be a positive integer, got 2.5"):
        Rates.of(0.1, 500.0, 25.0)
    with pytest.raises(ValueError, match="physics_rate_hz / control_rate_hz must be a positive integer"):
        Rates.of(0.1, 500.0, 60.0)


def test_compose_scene_names_and_errors() -> None:
    spec = mp.compose_scene("diffdrive", [[0.0, 0.0], [2.0, 0.0]], 0.0, np.array([4, 9]), **SCENE)
    m = spec.compile()
    for agent in (4, 9):
        obj = mujoco.mjtObj
        named = ((obj.mjOBJ_BODY, "base"), (obj.mjOBJ_SITE, "lidar"), (obj.mjOBJ_ACTUATOR, "left_wheel"),
                 (obj.mjOBJ_SENSOR, "heading"))  # fmt: skip
        for kind, name in named:
            assert mujoco.mj_name2id(m, kind, f"agent{agent}/{name}") >= 0
    with pytest.raises(ValueError, match="robot: expected one of diffdrive, omni, got 'tank'"):
        mp.compose_scene("tank", [[0.0, 0.0]], 0.0, **SCENE)
    with pytest.raises(ValueError, match="arena: expected one of floor, walled, got 'maze'"):
        mp.compose_scene("omni", [[0.0, 0.0]], 0.0, arena="maze", physics_rate_hz=500.0)
    with pytest.raises(ValueError, match="ids: expected 2 distinct ids"):
        mp.compose_scene("omni", [[0.0, 0.0], [2.0, 0.0]], 0.0, np.array([3, 3]), **SCENE)


def test_physics_accessors_are_named_and_consistent() -> None:
    p = plant([[0.0, 0.0], [3.0, 1.0]], initial_heading=np.array([0.2, 1.0]))
    ph = p.physics
    for _ in range(5):
        p.step(np.array([[0.5, 0.2], [-0.2, 0.4]]))
    assert_allclose(ph.robot_pose(1), [*p.r[1], ph.headings()[1]])
    assert_allclose(ph.poses()[:, :2], p.r)
    # the control point is b ahead of the axle, and its velocity is the look-ahead kinematics of the wheels
    from estimator.diffdrive import wheels_to_point_velocity

    assert_allclose(wheels_to_point_velocity(ph.wheel_speeds(), ph.headings(), ph.geometry), p.v, atol=0.01)
    assert ph.wheel_speeds(0).shape == (2,) and ph.wheel_angles().shape == (2, 2)
    assert_allclose(ph.geometry.lookahead, 0.15) and ph.chassis_radius == 0.3
    tau_v, tau_omega = ph.servo_lags()
    assert 0.002 < tau_v < tau_omega < 0.02  # turning drives more inertia per wheel than rolling
