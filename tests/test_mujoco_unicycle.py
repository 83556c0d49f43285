"""paper10 on the MuJoCo diffdrive plant with the unicycle filter: encoders + body-frame lidar + leaders' GPS."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimator.base import InitialState, Motion
from estimator.diffdrive import DiffDriveGeometry
from estimator.measurements import Measurements
from estimator.unicycle.followers import UnicycleEstimation, control_point_increments
from sim.compose import RunOptions, Setup, localization_pairs, make_components, resolve
from sim.episode import run_episode
from sim.runs.episode import summarize
from sim.scenario import ScenarioError, load_scenario, parse_scenario
from sim.scenario.schema import revise
from tests.conftest import SCENARIOS, lidar_sensor

TRAVEL_TIME = 30.0  # [s] within the diffdrive's 2 m/s (scenarios/paper10_mujoco.toml)


def _with_motion_model(scenario, motion_model: str):
    return dataclasses.replace(scenario, estimator=dataclasses.replace(scenario.estimator, motion_model=motion_model))


@pytest.fixture(scope="module")
def unicycle10():
    return Setup.from_scenario(_with_motion_model(load_scenario(SCENARIOS / "paper10_mujoco.toml"), "unicycle"))


def _plant_and_estimation(setup, seed=3):
    run = resolve(setup, RunOptions(seed=seed, travel_time=TRAVEL_TIME))
    r0 = setup.formation.reference
    rngs = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    parts = make_components(run, r0, np.zeros_like(r0), *rngs)
    return parts.plant, parts.estimator, parts.sensors


def _initial(plant, sensors):
    return InitialState(plant.r, plant.v, plant.heading, sensors.odometry())


def test_first_five_seconds_closed_loop_is_safe_and_deterministic(unicycle10):
    options = RunOptions(seed=21, estimator="joint", travel_time=TRAVEL_TIME, duration=5.0)
    a, b = run_episode(unicycle10, options), run_episode(unicycle10, options)
    assert a.t[-1] == pytest.approx(5.0) and a.r.shape == (51, 10, 2)
    np.testing.assert_array_equal(a.r, b.r)
    np.testing.assert_array_equal(a.r_hat, b.r_hat)
    np.testing.assert_array_equal(a.P, b.P)
    assert a.safety.safe, a.safety.first_violation(a.t)
    s = summarize(unicycle10, a)
    assert s["plant_stats"]["lidar_missed_pairs"] == 0 and s["plant_stats"]["mujoco_warnings"] == {}
    assert s["measurements"]["used"] > 0 and s["measurements"]["gated"] == 0
    F = unicycle10.formation.follower_index
    error = np.linalg.norm(a.r_hat[:, F] - a.r[:, F], axis=-1)
    # as the double-integrator filter's (tests/test_mujoco_episode.py); a follower that sees one anchor
    # (agent 5 sees leader 2) learns its heading (σ0 = 0.05 rad) only as it moves, so the error takes a few
    # seconds to settle
    assert error.max() < 0.2 and error[30:].max() < 0.08
    assert np.linalg.norm(a.v_hat[:, F] - a.v[:, F], axis=-1).max() < 0.1  # encoder speeds, estimated heading
    assert 0.2 < s["anees"] < 3.0
    assert np.linalg.norm(a.r[-1] - a.r[0], axis=-1).min() > 0.3  # the robots moved along the plan


def test_covariance_stays_symmetric_positive_definite(unicycle10):
    plant, estimator, sensor = _plant_and_estimation(unicycle10)
    inner = getattr(estimator, "inner", estimator)  # MuJoCo's gated association wraps the filter
    assert isinstance(inner, UnicycleEstimation) and sensor.relative.frame == "body"
    estimator.reset(_initial(plant, sensor), np.random.default_rng(0))
    F = unicycle10.formation.follower_index
    u = np.zeros((10, 2))
    u[F] = [0.4, 0.2]  # [m/s^2] every follower accelerates and turns
    for k in range(15):
        estimator.update(sensor.measure(k, plant.r, plant.v))
        P = estimator.filter.P
        np.testing.assert_allclose(P, P.T, atol=0.0)
        assert np.linalg.eigvalsh(P).min() > 0
        est = estimator.estimate()
        assert np.all(np.linalg.eigvalsh(est.P[F]) > 0)
        assert np.all(est.P[unicycle10.formation.leader_index] == 0.0)  # exact GPS: positions known exactly
        compass = sensor.measure(k, plant.r, plant.v).heading  # the leaders keep no heading: their compass
        plant.step(u, heading=np.where(np.isfinite(est.heading), est.heading, compass))
        estimator.predict(Motion(u, 0.1, sensor.odometry()))
    assert estimator.used > 0


def test_control_point_increment_of_a_turn_in_place():
    # wheels turned by ∓φ: the axle centre stays, the heading turns by Δθ, the control point swings on radius b
    g = DiffDriveGeometry(wheel_radius=0.1, track=0.42, lookahead=0.15, max_wheel_speed=20.0)
    dtheta = 0.3  # [rad]
    phi = dtheta * g.track / (2 * g.wheel_radius)
    delta, cov = control_point_increments(np.array([[-phi, phi], [1.0, 1.0]]), g, 0.1)
    np.testing.assert_allclose(delta[0], [g.lookahead * (np.cos(dtheta) - 1), g.lookahead * np.sin(dtheta), dtheta])
    np.testing.assert_allclose(delta[1], [0.1, 0.0, 0.0], atol=1e-15)  # straight: 1 rad of wheel = 0.1 m
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_body_frame_bearing_is_world_azimuth_minus_heading(unicycle10):
    plant, _, _ = _plant_and_estimation(unicycle10)
    plant.step(np.tile([0.5, 1.0], (10, 1)), heading=plant.physics.headings())  # headings move off zero
    pairs = localization_pairs(unicycle10)
    world, body = (
        lidar_sensor(plant.physics, pairs, 0.03, 0.01, np.random.default_rng(5), frame=frame).relative()
        for frame in ("world", "body")
    )
    np.testing.assert_array_equal(world.observer, body.observer)
    np.testing.assert_array_equal(world.z[:, 0], body.z[:, 0])
    heading = plant.physics.headings()[world.observer]
    assert np.abs(heading).max() > 0.01
    diff = (world.z[:, 1] - heading - body.z[:, 1] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(diff, 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="frame: expected one of world, body"):
        lidar_sensor(plant.physics, pairs, frame="sensor")


def _scenario_data(plant: dict) -> dict:
    import tomllib

    data = tomllib.loads((SCENARIOS / "paper10_mujoco.toml").read_text())
    data["estimator"]["motion_model"] = "unicycle"
    data["plant"] = plant
    return data


@pytest.mark.parametrize(
    "plant, found",
    [({"kind": "point"}, 'plant.kind = "point"'), ({"kind": "mujoco", "robot": "omni"}, 'plant.robot = "omni"')],
)
def test_unicycle_needs_the_mujoco_diffdrive_plant(plant, found):
    with pytest.raises(ScenarioError, match=f'estimator.motion_model: "unicycle" needs wheel encoders.*{found}'):
        parse_scenario(_scenario_data(plant), "x.toml")


def test_unknown_motion_model_and_point_plant_override_are_rejected(unicycle10):
    data = _scenario_data({"kind": "mujoco"})
    data["estimator"]["motion_model"] = "bicycle"
    with pytest.raises(ScenarioError, match="estimator.motion_model: .*bicycle"):
        parse_scenario(data, "x.toml")
    # an override meets the same rule as a file: the schema checks it
    with pytest.raises(ScenarioError, match='motion_model: "unicycle" needs wheel encoders.*plant.kind = "point"'):
        run_episode(unicycle10, RunOptions(plant="point", duration=0.2))


def test_the_adapter_needs_encoder_readings(unicycle10):
    plant, estimator, sensor = _plant_and_estimation(unicycle10)
    with pytest.raises(ValueError, match="needs initial headings and wheel encoder readings"):
        estimator.reset(InitialState(plant.r, plant.v), np.random.default_rng(0))
    estimator.reset(_initial(plant, sensor), np.random.default_rng(0))
    with pytest.raises(ValueError, match="predicts from wheel encoders"):
        estimator.predict(Motion(np.zeros((10, 2)), 0.1))


def test_leaders_are_gps_anchors(unicycle10):
    plant, estimator, sensor = _plant_and_estimation(unicycle10)
    estimator.reset(_initial(plant, sensor), np.random.default_rng(0))
    m = sensor.measure(0, plant.r, plant.v)
    L = unicycle10.formation.leader_index
    estimator.update(Measurements(m.gps_r + 0.01, m.relative))
    np.testing.assert_array_equal(estimator.estimate().r[L], m.gps_r + 0.01)


@pytest.mark.slow
def test_full_episode_is_safe_and_estimates_as_well_as_the_double_integrator_filter(unicycle10):
    options = RunOptions(seed=0, estimator="joint", travel_time=TRAVEL_TIME)
    unicycle = summarize(unicycle10, run_episode(unicycle10, options))
    di_setup = Setup.from_scenario(_with_motion_model(unicycle10.scenario, "double_integrator"))
    di = summarize(di_setup, run_episode(di_setup, options))
    assert unicycle["safe"]["all"], unicycle["first_violation"]
    assert unicycle["max_estimation_error_m"] < 1.5 * di["max_estimation_error_m"]
    assert unicycle["max_tracking_error_m"] < 1.5 * di["max_tracking_error_m"]
    # the odometry noise is about twice what the physics shows (estimator/unicycle/followers.py): conservative
    assert 0.2 < unicycle["anees"] < 1.5


@pytest.mark.parametrize("kind", ["joint", "decentralized"])
def test_leaders_lidar_detections_enter_no_filter(unicycle10, kind):
    """With plant.all_detections the leaders' lidars report robots too; leaders localise by GPS, so the
    filters leave those measurements out instead of failing (as they once did, exit 1)."""
    base = unicycle10.scenario
    scenario = revise(base, plant=dataclasses.replace(base.plant, all_detections=True))
    result = run_episode(Setup.from_scenario(scenario), RunOptions(seed=1, estimator=kind, duration=1.0))
    assert np.isfinite(result.r_hat).all()
