"""Detection that could be wrong: false alarms scored against the design rate, and frozen sensors found from
the innovations (``[faults] detection``, ``estimator/fault_detection.py``, ``sim/faults/schedule.py``).

Whole paper10 runs through the library (``sim.load``, ``sim.revise``, ``sim.run``), fixed seeds. The detector
never sees the schedule: the simulator scores each alarm after the fact (a false alarm is an alarm on an agent
that had not failed by then). The design rate is the detector's ``false_alarm``: the bound on the probability
that one test (one agent at one update) names an agent under no fault. A frozen sensor reports its stale
readings with fresh noise (``sim/faults/channels.py``), so nothing repeats bit for bit: it is found because
its innovations grow as the true relative positions move away from the stale ones.

Bounds on counts: the tests of one run are dependent (overlapping windows), so a binomial law is a reference,
not a theorem; ``binomial_bound`` is its 1 - 1e-3 quantile, and the union bound (expected false alarms at most
rate times tests) holds whatever the dependence.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import binom

import sim
from estimator import fault_detection
from sim.faults.channels import FaultChannel
from sim.scenario.config import Failure
from tests.conftest import SCENARIOS

PAPER10 = SCENARIOS / "paper10.toml"
UPDATES, FOLLOWERS = 271, 7  # paper10: a scan every step over 27 s; every follower tested at every update
FREEZE_TIME = 6.0  # [s] mid-course of the 12-s manoeuvre: the pairs move relative to each other
FREEZE_DEADLINE = 2.5  # [s] a frozen sensor of 4, 5 or 6 is named within this (measured 1.0-2.0 s, seeds 0-4)


def with_faults(scenario=None, **faults) -> sim.Scenario:
    s = sim.load(PAPER10) if scenario is None else scenario
    failures = tuple(Failure(**f) for f in faults.pop("failures", ()))
    return sim.revise(s, faults=dataclasses.replace(s.faults, failures=failures, **faults))


def binomial_bound(tests: int, rate: float, level: float = 1e-3) -> int:
    """The count a Binomial(tests, rate) exceeds with probability at most ``level``."""
    return int(binom.isf(level, tests, rate))


def frozen(agent: int) -> list[dict]:
    return [{"agent": agent, "time_s": FREEZE_TIME, "mode": "freeze_sensor"}]


# --- false alarms ----------------------------------------------------------------------------------------------
def test_a_fault_free_run_with_detection_on_is_tested_throughout_and_alarms_no_more_than_designed():
    """``detection = true`` without a failure: the detector runs (before this change it was made only when a
    failure was scheduled, so a fault-free run could never alarm). 7 followers x 271 updates = 1,897 tests at
    1e-6: at most 0.0019 false alarms expected; measured: none."""
    scenario = with_faults(detection=True)
    assert scenario.faults.detects and not scenario.faults.failures
    run = sim.run(scenario, seed=0)
    d = run.summary["faults"]["detection"]
    assert d["available"] and d["tests"] == UPDATES * FOLLOWERS
    assert d["design_false_alarm_rate"] == fault_detection.FALSE_ALARM == 1e-6
    assert d["expected_false_alarms_at_most"] == pytest.approx(d["tests"] * 1e-6)
    assert d["alarms"] == d["false_alarms"] <= binomial_bound(d["tests"], 1e-6)
    assert d["missed"] == d["detected"] == 0
    assert d["fault_free"]["tests"] == d["tests"] and d["fault_free"]["false_alarms"] == d["false_alarms"]
    assert d["measured_false_alarm_rate"] == d["false_alarms"] / d["tests"]
    assert run.summary["faults"]["detector"]["agent_tests"] == d["tests"]
    assert all(e["kind"] == "detection" and e["false_alarm"] for e in run.summary["faults"]["events"])
    plain = sim.run(PAPER10, seed=0).result  # watching changes nothing: the same bits as without [faults]
    assert np.array_equal(plain.r_hat, run.result.r_hat) and np.array_equal(plain.P, run.result.P)


SEEDS = range(5)
LOOSE = 1e-2  # a design rate at which a fault-free run does alarm: the scoring and the bound are tested


def loose_runs(monkeypatch, **faults):
    monkeypatch.setattr(fault_detection, "FALSE_ALARM", LOOSE)  # read by sim.compose.add_faults at each run
    scenario = with_faults(detection=True, **faults)
    return [sim.run(scenario, seed=seed).summary["faults"] for seed in SEEDS]


def test_at_a_loose_design_rate_the_false_alarms_stay_within_the_bound_of_the_tests(monkeypatch):
    """At 1e-2 per test, five fault-free runs: every alarm is false, and their number stays within the binomial
    bound of the tests and under the union bound's expectation (measured: 5 false alarms in 8,991 tests,
    5.6e-4 per test, against the 1e-2 designed; bound 120). An agent once named is no longer tested, so the
    tests fall short of 5 x 1,897. The pairs' windows exceed their threshold no more often than designed
    (measured 0.66%: the joint filter's NIS is a little under chi-square; its calibration is tested in
    tests/test_fault_detection.py)."""
    records = loose_runs(monkeypatch)
    tests = sum(r["detection"]["tests"] for r in records)
    false = sum(r["detection"]["false_alarms"] for r in records)
    assert all(r["detection"]["design_false_alarm_rate"] == LOOSE for r in records)
    assert all(r["detection"]["alarms"] == r["detection"]["false_alarms"] for r in records)
    assert 0 < false <= binomial_bound(tests, LOOSE) and false <= tests * LOOSE, (false, tests)
    assert UPDATES * FOLLOWERS * len(SEEDS) - 7 * UPDATES < tests < UPDATES * FOLLOWERS * len(SEEDS)
    pair_tests = sum(r["detector"]["pair_tests"] for r in records)
    exceed = sum(r["detector"]["pair_exceedances"] for r in records)
    assert exceed / pair_tests < LOOSE * 1.5, exceed / pair_tests


def test_reconfiguration_acts_on_a_false_alarm_and_counts_it(monkeypatch):
    """A real team cannot tell a false alarm from a failure: with ``reconfigure = true`` a follower named on a
    fault-free run is excluded all the same, marked ``on_false_alarm`` and counted."""
    records = loose_runs(monkeypatch, reconfigure=True)
    for r in records:
        reconfigured = [e for e in r["events"] if e["kind"] == "reconfiguration"]
        named = [e for e in r["events"] if e["kind"] == "detection"]
        assert [e["agent"] for e in reconfigured] == [e["agent"] for e in named]
        assert all(e["on_false_alarm"] for e in reconfigured)
        assert r["detection"]["reconfigurations_on_false_alarms"] == len(reconfigured)
    assert sum(r["detection"]["reconfigurations_on_false_alarms"] for r in records) > 0


# --- frozen sensors --------------------------------------------------------------------------------------------
def freeze_check(agent: int, seed: int, deliveries=None) -> dict:
    """Freeze ``agent``'s sensor at 6 s: it is named from its innovations, as a sensor, within the deadline,
    nobody else is, and nothing is missed. Returns the faults record."""
    run = sim.run(with_faults(failures=frozen(agent)), seed=seed)
    faults = run.summary["faults"]
    detections = [e for e in faults["events"] if e["kind"] == "detection"]
    assert [(e["agent"], e["by"], e["false_alarm"]) for e in detections] == [(agent, "nis", False)], detections
    assert detections[0]["hypothesis"] == "sensor"
    assert 0 < detections[0]["delay_s"] <= FREEZE_DEADLINE, detections[0]
    assert faults["detection"]["missed"] == 0 and faults["detection"]["false_alarms"] == 0
    assert faults["channel"]["frozen"] > 0
    return faults


def record_frozen_readings(monkeypatch) -> list:
    """The frozen observer's readings as the channel delivers them: (step, observer, target, z) per step."""
    seen = []
    original = FaultChannel._freeze_sensor

    def spy(self, k, obs, tgt, z):
        out = original(self, k, obs, tgt, z)
        if self._freeze and k * self.dt >= self._freeze[0][1]:
            mine = out[0] == self._freeze[0][0]
            seen.append((k, out[0][mine], out[1][mine], out[2][mine].copy()))
        return out

    monkeypatch.setattr(FaultChannel, "_freeze_sensor", spy)
    return seen


@pytest.mark.parametrize("agent", [4, 5, 6])
def test_a_frozen_sensor_is_named_from_its_innovations_within_the_deadline(agent, monkeypatch):
    """Followers 4, 5 and 6 measure a leader: once frozen, their innovations of that pair grow as the robot
    moves away from where the stale reading puts it (the stale reading is drift, not noise), and they are named
    as sensors 1.8, 1.2 and 1.8 s after the freeze (seed 0; 1.0-2.0 s over seeds 0-4). The readings are fresh
    every scan: none repeats the one before."""
    seen = record_frozen_readings(monkeypatch)
    freeze_check(agent, seed=0)
    z = np.array([s[3][0] for s in seen])
    assert len(z) > 100 and np.all(np.diff(z, axis=0) != 0)  # no reading repeats, not even one coordinate
    step = np.diff(z, axis=0)  # ν_k - ν_(k-1): twice the sensor's variance on each coordinate
    np.testing.assert_allclose(step.std(axis=0) / np.sqrt(2), [0.03, 0.01], rtol=0.2)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_frozen_sensor_of_follower_5_is_named_on_other_seeds(seed):
    freeze_check(5, seed)


def bit_identical_freeze(monkeypatch) -> None:
    """The mutation: the channel's fresh noise off, so that a frozen sensor repeats its stale readings bit for
    bit again (what the old repeat detector looked for)."""
    no_noise = property(lambda self: (0.0, 0.0), lambda self, value: None)  # add_faults's value is ignored
    monkeypatch.setattr(FaultChannel, "freeze_std", no_noise, raising=False)


def test_the_innovation_test_does_not_rely_on_repeats(monkeypatch):
    """Bit-identical repeats (the mutation above) are found all the same, within the same deadline: the test
    reads the innovations' growth, not the readings."""
    bit_identical_freeze(monkeypatch)
    seen = record_frozen_readings(monkeypatch)
    freeze_check(5, seed=0)
    z = np.array([s[3][0] for s in seen])
    assert np.all(z == z[0])  # every frozen reading is the same bits


def test_the_freeze_check_fails_for_a_detector_that_never_alarms(monkeypatch):
    """The check has teeth: a detector that tests everything and names nobody fails it (so does the old
    repeat-reading detector once readings carry fresh noise: it was removed)."""
    original = fault_detection.NisDetector.observe

    def silent(self, *args):
        original(self, *args)  # tested and counted as usual...
        return np.empty(0, dtype=np.int64)  # ...but nobody is ever reported

    monkeypatch.setattr(fault_detection.NisDetector, "observe", silent)
    with pytest.raises(AssertionError):
        freeze_check(5, seed=0)


def test_under_the_joint_filter_a_frozen_9_is_blamed_on_5_and_scored_so():
    """What the innovations cannot tell apart (module docstring of estimator/fault_detection.py): the joint
    filter fits 9's stale readings of 5 partly by moving 5's estimate, so 5's pair with leader 2 turns anomalous
    first and 5 is named. The simulator scores it a false alarm and 9's failure as missed."""
    faults = sim.run(with_faults(failures=frozen(9)), seed=0).summary["faults"]
    detections = [(e["agent"], e["false_alarm"]) for e in faults["events"] if e["kind"] == "detection"]
    assert detections == [(5, True)]
    d = faults["detection"]
    assert (d["false_alarms"], d["missed"], d["detected"]) == (1, 1, 0)
    assert d["fault_free"]["false_alarms"] == 0 and d["fault_free"]["tests"] == 60 * FOLLOWERS  # steps 0-59


# --- where there is nothing to detect with ---------------------------------------------------------------------
def test_a_filter_without_innovations_says_detection_is_unavailable():
    scenario = with_faults(failures=[{"agent": 5, "time_s": 6.0, "mode": "stop"}])
    faults = sim.run(scenario, seed=0, estimator="truth").summary["faults"]
    assert faults["detection"]["available"] is False and "no innovations" in faults["detection"]["reason"]
    assert faults["detector"].startswith("none")
    assert [e["kind"] for e in faults["events"]] == ["failure"]


def test_detection_off_still_fails_the_robot_and_detects_nothing():
    scenario = with_faults(failures=[{"agent": 5, "time_s": 6.0, "mode": "stop"}], detection=False)
    assert not scenario.faults.detects
    run = sim.run(scenario, seed=0)
    faults = run.summary["faults"]
    assert faults["detection"] == {"available": False, "reason": "off: [faults] detection = false"}
    assert [e["kind"] for e in faults["events"]] == ["failure"]
    assert np.all(np.diff(run.result.r[60:, 4], axis=0) == 0)  # agent 5 (row 4) halted all the same
