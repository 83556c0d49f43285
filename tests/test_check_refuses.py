"""``cdcl check`` (and so ``cdcl run``) refuses what a run cannot finish; what runs anyway is summarised finitely.

The rules (``sim/scenario/rules.py``): a tracking loop whose spectral radius at dt is at or above one
(``gains.g2 = 60`` or ``1e300`` in paper10), every follower failing with ``[faults] reconfigure = true``, and
process noise the filters cannot represent (``noise.process_accel_std = 1e5``; beyond 1e6 every std is refused
by its key's ceiling). Each is one line naming the key, exit 2. Run anyway through the library (a Scenario built
with ``dataclasses.replace`` is not validated again), the summary is strict JSON without NaN, says
``non_finite`` when the states overflowed, skips the NEES of covariances that are not positive definite, and the
figures are written.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import sim
import sim.scenario.rules as rules
from sim.cli import main
from sim.runs.episode import consistency, defined_nees, summarize
from sim.scenario.config import Failure
from tests.conftest import PAPER10, SCENARIOS

FIGURES = ["estimation_error.png", "nees.png", "paths.png", "safety.png", "tracking_error.png"]
ALL_FAIL = "failures = [" + ", ".join(f'{{ agent = {i}, time_s = 1.0, mode = "stop" }}' for i in range(4, 11)) + "]"


def variant(tmp_path: Path, old: str, new: str, base: Path = PAPER10) -> Path:
    text = base.read_text(encoding="utf-8")
    assert text.count(old) == 1, old
    path = tmp_path / base.name
    path.write_text(text.replace(old, new), encoding="utf-8")
    return path


CASES = [
    ("g2 = 9.0 ", "g2 = 60.0 ", PAPER10, "gains.g2", "spectral radius"),
    ("g2 = 9.0 ", "g2 = 1e300 ", PAPER10, "gains.g2", "spectral radius"),
    ("g1 = 6.0 ", "g1 = 100.0 ", PAPER10, "gains.g1", "spectral radius"),
    ("process_accel_std = 0.5 ", "process_accel_std = 1e5 ", PAPER10, "noise.process_accel_std", "at most 6e+04"),
    ('failures = [{ agent = 5, time_s = 6.0, mode = "stop" }]', ALL_FAIL, SCENARIOS / "paper10_failure.toml",
     "faults.failures", "every follower (7) fails"),
]  # fmt: skip


@pytest.mark.parametrize(("old", "new", "base", "key", "why"), CASES, ids=[c[3] + ":" + c[1][:16] for c in CASES])
def test_check_refuses_with_one_line_naming_the_key(tmp_path, capsys, old, new, base, key, why) -> None:
    path = variant(tmp_path, old, new, base)
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1 and captured.err.startswith(f"error: {path.name}: {key}: ")
    assert why in captured.err


def test_run_refuses_the_same_and_writes_nothing(tmp_path, capsys) -> None:
    path = variant(tmp_path, "g2 = 9.0 ", "g2 = 60.0 ")
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--no-rrd", "--no-figures"]) == 2
    assert capsys.readouterr().err.startswith(f"error: {path.name}: gains.g2: ")
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_a_radius_just_below_one_and_the_shipped_scenarios_pass(tmp_path) -> None:
    # g2 = 59 gives 0.9967 on paper10 (60 gives 1.0000000025): the rule is the radius, not a bound on g2
    assert sim.load(variant(tmp_path, "g2 = 9.0 ", "g2 = 59.0 ")).gains.g2 == 59.0
    for path in sorted(SCENARIOS.glob("*.toml")):
        sim.load(path)
    # the noise bound leaves the truth reference alone (it runs no filter)
    truth = variant(tmp_path, "process_accel_std = 0.5 ", "process_accel_std = 1e5 ")
    truth.write_text(truth.read_text(encoding="utf-8").replace('kind = "joint"', 'kind = "truth"'), encoding="utf-8")
    assert sim.load(truth).noise.process_accel_std == 1e5


def strict_json(path: Path) -> dict:
    """The file as JSON, refusing NaN and Infinity (which Python's json reads by default)."""

    def refuse(token: str) -> None:
        raise AssertionError(f"{path}: {token} in the JSON")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=refuse)


def test_a_diverging_run_has_a_finite_summary_and_its_figures(tmp_path) -> None:
    # g2 = 1e300 through the library: the states overflow at the second step
    s = sim.load(PAPER10)
    run = sim.run(dataclasses.replace(s, gains=dataclasses.replace(s.gains, g2=1e300)), duration=1.0)
    out = run.save(tmp_path / "out", rrd=False)
    summary = strict_json(out / "summary.json")
    assert summary["non_finite"]["steps"] >= 5 and summary["non_finite"]["first_time_s"] == pytest.approx(0.2)
    assert summary["safe"]["all"] is False
    assert summary["max_tracking_error_m"] is not None and np.isfinite(summary["max_tracking_error_m"])
    assert sorted(p.name for p in (out / "figures").iterdir()) == FIGURES
    # a run that stays finite says nothing of it (the pinned golden summaries have no such key)
    assert "non_finite" not in sim.run(s, duration=1.0).summary


@pytest.fixture(scope="module")
def short_run():
    """paper10, 2 s: a real EpisodeResult to damage."""
    return sim.run(sim.load(PAPER10), duration=2.0)


def test_covariances_that_are_not_positive_definite_give_no_nees_at_their_steps(short_run) -> None:
    result, F = short_run.result, short_run.setup.formation.follower_index
    clean = consistency(result, F)
    assert "nees_invalid_steps" not in clean
    P = result.P.copy()
    P[3, F[0]] = [[1e18, 1e18], [1e18, 1e18]]  # singular: np.linalg.solve raised LinAlgError here
    P[5, F[1]] = [[1.0, 2.0], [2.0, 1.0]]  # indefinite
    P[7, F[2]] = np.nan
    damaged = consistency(dataclasses.replace(result, P=P), F)
    assert damaged["nees_invalid_steps"] == 3
    assert np.isfinite(damaged["anees"]) and damaged["nees_bounds"] == clean["nees_bounds"]
    e = defined_nees(result.r_hat[:, F] - result.r[:, F], P[:, F])
    assert np.isnan(e[[3, 5, 7], [0, 1, 2]]).all() and np.isfinite(np.delete(e, [3, 5, 7], axis=0)).all()
    # the other steps keep the value the plain NEES gives
    assert np.array_equal(np.delete(e, [3, 5, 7], axis=0), np.delete(defined_nees(
        result.r_hat[:, F] - result.r[:, F], result.P[:, F]), [3, 5, 7], axis=0))  # fmt: skip


def test_no_follower_left_gives_no_anees(short_run) -> None:
    result, setup = short_run.result, short_run.setup
    assert consistency(result, np.array([], dtype=np.int64))["anees"] is None
    # every follower excluded by a reconfiguration at step 5: the summary is made, without an ANEES
    events = [{"kind": "reconfiguration", "step": 5, "agent": int(i)} for i in setup.formation.follower_ids]
    summary = summarize(setup, dataclasses.replace(result, faults={"events": events}))
    assert summary["anees"] is None and summary["nees_bounds"] is None


def test_every_follower_failing_runs_through_the_library(tmp_path) -> None:
    # what the rule refuses, run anyway: detection excludes all seven by t = 3.4 s (about 5 s on a busy machine)
    s = sim.load(SCENARIOS / "paper10_failure.toml")
    failures = tuple(Failure(agent=int(i), time_s=1.0, mode="stop") for i in s.follower_ids)
    run = sim.run(dataclasses.replace(s, faults=dataclasses.replace(s.faults, failures=failures)), duration=4.0)
    excluded = [e["agent"] for e in run.summary["faults"]["events"] if e["kind"] == "reconfiguration"]
    assert sorted(excluded) == list(s.follower_ids)
    out = run.save(tmp_path / "out", rrd=False)
    assert strict_json(out / "summary.json")["anees"] is None
    assert sorted(p.name for p in (out / "figures").iterdir()) == FIGURES


def test_figures_are_drawn_from_the_finite_values_only(short_run, tmp_path) -> None:
    # a leader's position inf from step 10, every follower's estimate NaN, one covariance singular: each of
    # these broke a figure (axis limits of inf, an all-NaN argmax, a singular solve in the NEES)
    result, setup = short_run.result, short_run.setup
    F = setup.formation.follower_index
    r, r_hat, P = result.r.copy(), result.r_hat.copy(), result.P.copy()
    r[10:, 0] = np.inf
    r_hat[:, F] = np.nan
    P[3, F[0]] = [[1e18, 1e18], [1e18, 1e18]]
    damaged = dataclasses.replace(result, r=r, r_hat=r_hat, P=P)
    summary = summarize(setup, damaged)
    assert summary["non_finite"]["first_time_s"] == pytest.approx(0.0)
    out = sim.api.Run(setup, damaged, summary).save(tmp_path / "out", rrd=False)
    assert strict_json(out / "summary.json")["max_estimation_error_m"] is None  # no finite estimate at all
    assert sorted(p.name for p in (out / "figures").iterdir()) == FIGURES
    # one follower's estimate strays, then is NaN: the zoomed inset of paths.png is around it; with the singular
    # covariance, the NEES figure computes its own NEES
    r_hat = result.r_hat.copy()
    r_hat[5:12, F[1]] += 3.0
    r_hat[12:, F[1]] = np.nan
    damaged = dataclasses.replace(result, r_hat=r_hat, P=P)
    out = sim.api.Run(setup, damaged, summarize(setup, damaged)).save(tmp_path / "out2", rrd=False)
    assert "nees_invalid_steps" in strict_json(out / "summary.json")
    assert sorted(p.name for p in (out / "figures").iterdir()) == FIGURES


def test_the_loop_rule_stops_at_its_size_limit(tmp_path, monkeypatch) -> None:
    # beyond LOOP_RULE_MAX_FOLLOWERS the eigen-decomposition is not paid at every load (cdcl check prints it)
    path = variant(tmp_path, "g2 = 9.0 ", "g2 = 60.0 ")
    monkeypatch.setattr(rules, "LOOP_RULE_MAX_FOLLOWERS", 6)  # paper10 has 7
    assert sim.load(path).gains.g2 == 60.0
    monkeypatch.setattr(rules, "LOOP_RULE_MAX_FOLLOWERS", 7)
    with pytest.raises(sim.CdclError, match=r"gains\.g2: "):
        sim.load(path)
