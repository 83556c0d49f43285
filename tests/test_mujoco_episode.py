"""paper10 closed through the MuJoCo plant: lidar -> joint filter -> consensus -> wheels (issue 4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.compose import RunOptions, Setup
from sim.episode import run_episode
from sim.runs.episode import summarize
from sim.scenario import load_scenario
from sim.scenario.schema import revise
from tests.conftest import SCENARIOS

TRAVEL_TIME = 30.0  # [s] within the diffdrive's 2 m/s (paper10's 12 s needs 3.96 m/s)


@pytest.fixture(scope="module")
def mujoco10():
    return Setup.from_scenario(load_scenario(SCENARIOS / "paper10_mujoco.toml"))


def test_first_five_seconds_closed_loop_is_safe_and_deterministic(mujoco10):
    options = RunOptions(seed=21, estimator="joint", travel_time=TRAVEL_TIME, duration=5.0)
    a, b = run_episode(mujoco10, options), run_episode(mujoco10, options)
    assert a.t[-1] == pytest.approx(5.0) and a.r.shape == (51, 10, 2)
    np.testing.assert_array_equal(a.r, b.r)
    np.testing.assert_array_equal(a.r_hat, b.r_hat)
    assert a.safety.safe, a.safety.first_violation(a.t)
    s = summarize(mujoco10, a)
    assert s["plant"] == "mujoco" and s["plant_stats"]["lidar_missed_pairs"] == 0
    assert s["plant_stats"]["mujoco_warnings"] == {}
    assert 0 < s["max_estimation_error_m"] < 0.2  # the lidar-fed filter tracks the robots
    assert s["measurements"]["used"] > 0
    # the robots moved along the plan
    assert np.linalg.norm(a.r[-1] - a.r[0], axis=-1).min() > 0.3


@pytest.mark.slow
def test_full_episode_is_safe_and_close_to_the_point_plant(mujoco10):
    options = RunOptions(seed=0, estimator="joint", travel_time=TRAVEL_TIME)
    physical = summarize(mujoco10, run_episode(mujoco10, options))
    point_setup = dataclasses.replace(mujoco10, scenario=load_scenario(SCENARIOS / "paper10.toml"))
    ideal = summarize(point_setup, run_episode(point_setup, options))
    assert physical["safe"]["all"], physical["first_violation"]
    assert physical["plant_stats"]["speed_saturation_fraction"] == [0.0] * 10
    # the physics adds servo lag and wheel slip to the paper's model: errors stay within 1.5x of the ideal
    assert physical["max_tracking_error_m"] < 1.5 * ideal["max_tracking_error_m"]
    assert physical["max_estimation_error_m"] < 1.5 * ideal["max_estimation_error_m"]
    assert 0.3 < physical["anees"] < 3.0


def _compass_nees(setup, runs: int) -> np.ndarray:
    """(K, N-3) run-averaged position NEES of the followers over ``runs`` 20-s episodes, 2 s burn-in cut."""
    from sim.runs.episode import position_nees

    F = setup.formation.follower_index
    nees = [position_nees(run_episode(setup, RunOptions(seed=m, duration=20.0)), F) for m in range(runs)]
    return np.mean(nees, axis=0)[20:]


@pytest.mark.slow
def test_compass_noise_is_in_the_filter_model(mujoco10, monkeypatch):
    """compass_std = 0.02 rad: every world-frame azimuth of a scan shares its observer's heading error.

    With that error in R (common to the azimuths of one observer, estimator/double_integrator/ekf.py) the
    10-run average NEES of each follower is inside its 95% interval [0.96, 3.42] at >= 90% of the times
    (measured 92-97%); a filter that leaves it out is above the interval most of the time (measured 87%).
    """
    import estimator.double_integrator.ekf as filters  # the registry's factory looks the class up there
    from estimator.consistency import average_bounds

    base = mujoco10.scenario
    setup = Setup.from_scenario(revise(base, plant=dataclasses.replace(base.plant, compass_std=0.02)))
    runs = 10
    low, high = average_bounds(runs, dof=2)
    nees = _compass_nees(setup, runs)
    inside = (nees >= low) & (nees <= high)
    assert inside.mean(axis=0).min() >= 0.9, inside.mean(axis=0)
    assert (nees > high).mean() <= 0.05
    real = filters.CooperativeEKF
    monkeypatch.setattr(
        filters, "CooperativeEKF",
        lambda *a, **k: real(*a, **{**k, "noise": dataclasses.replace(k["noise"], compass_std=0.0)}),
    )  # fmt: skip
    unmodelled = _compass_nees(setup, runs)
    assert (unmodelled > high).mean() > 0.5


@pytest.mark.parametrize("kind", ["joint", "decentralized"])
def test_all_detections_run_with_every_double_integrator_filter(mujoco10, kind):
    """plant.all_detections adds the leaders' own detections: the joint filter folds them in (a leader is an
    anchor), the per-agent filters leave them out (leaders localise by GPS)."""
    base = mujoco10.scenario
    scenario = revise(base, plant=dataclasses.replace(base.plant, all_detections=True))
    result = run_episode(Setup.from_scenario(scenario), RunOptions(seed=1, estimator=kind, duration=1.0))
    assert np.isfinite(result.r_hat).all()
