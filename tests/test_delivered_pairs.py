"""The recording's measurement graph is what was delivered, as the loop saw it, not a re-derivation from the
scenario's sensor settings (which describe an ideal, fault-free sensor)."""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.compose import RunOptions, Setup, localization_pairs
from sim.episode import run_episode
from sim.scenario import load_scenario
from sim.viz.recording import episode_context, measurement_mask
from tests.conftest import PAPER10


def _with(scenario, **sections):
    return dataclasses.replace(
        scenario, **{k: dataclasses.replace(getattr(scenario, k), **v) for k, v in sections.items()}
    )


def test_dropped_measurements_are_not_drawn():
    setup = Setup.from_scenario(_with(load_scenario(PAPER10), faults={"dropout_probability": 0.5}))
    result = run_episode(setup, RunOptions(seed=3, duration=5.0))
    ideal = measurement_mask(setup, result)  # the scenario's sensor, every pair at every measurement time
    delivered = result.delivered
    assert delivered.shape == ideal.shape == (result.t.size, localization_pairs(setup).shape[0])
    assert not (delivered & ~ideal).any()  # nothing is delivered that the sensor could not have produced
    channel = result.faults["channel"]
    assert int(delivered.sum()) == channel["delivered"] == channel["produced"] - channel["dropped"]
    # half lost: within five binomial standard deviations of the produced count
    n = channel["produced"]
    assert abs(delivered.sum() - n / 2) < 5 * np.sqrt(n / 4)
    ctx = episode_context(setup, result, {}, None, None)
    np.testing.assert_array_equal(ctx.measured, delivered)  # what the viewer's graph draws


def test_without_faults_the_delivered_pairs_are_the_ideal_sensors():
    setup = Setup.from_scenario(load_scenario(PAPER10))
    result = run_episode(setup, RunOptions(seed=0, duration=3.0))
    np.testing.assert_array_equal(result.delivered, measurement_mask(setup, result))


def test_the_reference_has_no_measurements():
    setup = Setup.from_scenario(load_scenario(PAPER10))
    assert run_episode(setup, RunOptions(seed=0, duration=1.0, estimator="truth")).delivered is None
