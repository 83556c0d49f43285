"""A run is resolved once (``sim.compose.resolve``): the scenario with every override applied, travel time
included, its plan and its length in steps, handed to every factory; the step count has one definition."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import sim.compose.run as compose_run
from sim.compose import (
    RunOptions,
    Setup,
    broadcast_options,
    resolve,
    run_size,
    step_count,
)
from sim.episode import run_episode, step_times
from sim.scenario import load_scenario
from sim.scenario.schema import revise
from sim.studies.montecarlo import LocalExecutor, monte_carlo
from tests.conftest import PAPER10


@pytest.fixture(scope="module")
def setup() -> Setup:
    return Setup.from_scenario(load_scenario(PAPER10))


def test_the_overrides_reach_the_resolved_scenario(setup):
    run = resolve(setup, RunOptions(estimator="ci", travel_time=20.0))
    assert (run.scenario.estimator.kind, run.scenario.time.travel_time) == ("ci", 20.0)
    assert (setup.scenario.estimator.kind, setup.scenario.time.travel_time) == ("joint", 12.0)
    assert run.plan.travel_time == 20.0 and run.options.plant == "point"
    assert run.steps == round((20.0 + 15.0) / 0.1) + 1 == run.times().size
    assert resolve(setup).scenario is setup.scenario  # nothing overridden: nothing re-parsed


def test_a_bad_override_is_refused_like_a_file(setup):
    with pytest.raises(Exception, match=r"paper10\.toml: time\.travel_time: expected a finite number > 0"):
        resolve(setup, RunOptions(travel_time=math.inf))


@pytest.mark.parametrize(("span", "dt"), [(27.0, 0.1), (0.3, 0.1), (12.05, 0.1), (1.0, 0.3), (1e20, 1.0)])
def test_one_step_count(span, dt):
    """step_count is round(span / dt) + 1 (a second implementation: the number of grid times t = k dt within
    half a step of [0, span]), and both the loop's times and the size check use it."""
    expected = int(np.floor(span / dt + 0.5)) + 1 if span / dt < 1e18 else 10**18 + 1
    if abs(span / dt - round(span / dt)) == 0.5:  # a tie: Python rounds half to even
        expected = round(span / dt) + 1
    assert step_count(span, dt) == expected
    if span < 1e6:
        assert step_times(span, 0.0, dt).size == expected


def test_the_size_check_counts_the_steps_the_loop_runs(setup):
    """Before, the size check floored (span / dt) and the loop rounded it: 12.05 s at dt 0.1 s counted one step
    fewer than it ran."""
    options = RunOptions(estimator="truth", noise=False, travel_time=12.07, duration=3.06)
    result = run_episode(setup, options)
    assert run_size(setup, options.resolved(setup.scenario))[0] == result.t.size == step_count(3.06, 0.1)


def test_an_episode_resolves_its_run_once(setup, monkeypatch):
    calls = []
    real = compose_run.revise
    monkeypatch.setattr(compose_run, "revise", lambda *a, **k: calls.append(1) or real(*a, **k))
    run_episode(setup, RunOptions(estimator="ci", travel_time=20.0, duration=1.0))
    assert len(calls) == 1  # the schema re-validated the overrides once (it was twice: loop and components)


def test_a_travel_time_override_keeps_the_files_fault_windows(tmp_path):
    """A failure at 20 s in a 27-s file: a 4-s run (19 s with its settle) never reaches it, and runs (a T*
    search halves its candidates); the failure still happens in a run that lasts long enough."""
    s = load_scenario(PAPER10.with_name("paper10_failure.toml"))
    failure = dataclasses.replace(s.faults.failures[0], time_s=20.0)
    late = Setup.from_scenario(revise(s, faults=dataclasses.replace(s.faults, failures=(failure,))))
    short = run_episode(late, RunOptions(travel_time=4.0, seed=0))
    assert short.t[-1] < 20.0 and not short.faults.get("events")
    long = run_episode(late, RunOptions(travel_time=12.0, seed=0))
    assert any(e["kind"] == "failure" for e in long.faults["events"])


def test_a_monte_carlo_job_resolves_each_candidate_once_per_process(setup, monkeypatch):
    calls = []
    real = compose_run.revise
    monkeypatch.setattr(compose_run, "revise", lambda *a, **k: calls.append(1) or real(*a, **k))
    monte_carlo(setup, RunOptions(estimator="truth", noise=False, travel_time=13.0), 4, LocalExecutor(1))
    assert len(calls) == 1


def test_the_broadcast_horizon_follows_the_run_travel_time(setup):
    """The copies a per-agent filter keeps are bounded by the run's length at the run's own travel time (it
    was the file's: a --travel-time override never reached it)."""
    s = setup.scenario
    faults = dataclasses.replace(s.faults, broadcast_loss_probability=0.95, broadcast_delay_s=1.0)
    kind = dataclasses.replace(s.estimator, kind="decentralized")
    lossy = Setup.from_scenario(revise(s, faults=faults, estimator=kind))
    losses = math.ceil(math.log(1e-6) / math.log(0.95))  # losses in a row more likely than 1e-6: 270
    delay = 10  # 1 s at 0.1 s
    for travel, duration in ((12.0, None), (40.0, None), (40.0, 0.5)):
        run = resolve(lossy, RunOptions(travel_time=travel, duration=duration))
        span = min(travel + s.time.settle_time, duration or math.inf)
        expected = min(delay + losses + 1, round(span / 0.1) + 1)  # 271 (the file's 27-s run), 281, 6
        assert broadcast_options(run)["broadcast_horizon_steps"] == expected, (travel, duration)
