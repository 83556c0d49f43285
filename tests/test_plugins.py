"""A user's filter and follower law, named in a scenario or registered from Python, run everywhere a built-in
does: ``cdcl check/run/tstar`` (worker processes included), the summary, the recording, the figures, the API.

The plug-ins are the ones in ``examples/``, written as a user would, outside the package.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import sim
from control import registry as control_registry
from estimator import registry
from examples import information_filter, saturated_consensus
from sim.cli import main
from tests.conftest import PAPER10, ROOT

FILTER = "examples.information_filter:make"
LAW = "examples.saturated_consensus:make"


def scenario_with(tmp_path: Path, *, kind: str | None = None, law: str | None = None, name: str = "plug") -> Path:
    """paper10.toml with ``[estimator] kind`` and ``[control] follower_law`` set (a copy in ``tmp_path``)."""
    text = PAPER10.read_text(encoding="utf-8")
    text = re.sub(r'^name = ".*"$', f'name = "{name}"', text, count=1, flags=re.M)
    if kind is not None:
        text, n = re.subn(r'^(\[estimator\]\n)kind = "joint"[^\n]*$', rf'\1kind = "{kind}"', text, flags=re.M)
        assert n == 1
    if law is not None:
        text += f'\n[control]\nfollower_law = "{law}"\n'
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def cdcl(*args: str, cwd: Path = ROOT, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sim.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env={**os.environ, **(env or {})}, timeout=600)  # fmt: skip


def test_the_scenario_copy_names_the_plugins(tmp_path):
    s = sim.load(scenario_with(tmp_path, kind=FILTER, law=LAW))
    assert (s.estimator.kind, s.control.follower_law) == (FILTER, LAW)


def test_a_plugin_filter_runs_through_cdcl_run_with_every_output(tmp_path, capsys):
    path = scenario_with(tmp_path, kind=FILTER)
    out = tmp_path / "run"
    assert main(["run", str(path), "--out", str(out), "--travel-time", "20", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["estimator"] == FILTER and summary["safe"]["all"]
    assert (out / "run.rrd").stat().st_size > 0 and len(list((out / "figures").glob("*.png"))) >= 3
    assert summary["measurements"]["used"] > 0  # the filter's own counters reach the summary
    # the same run through the library gives the same summary
    again = sim.run(path, travel_time=20.0, seed=0).summary
    assert again["max_tracking_error_m"] == summary["max_tracking_error_m"]
    assert again["max_estimation_error_m"] == summary["max_estimation_error_m"]


def test_the_plugin_filter_localises_the_followers(tmp_path):
    """It is a filter, not a stub: with GPS on the leaders only, every follower's estimate stays within 0.5 m
    over the whole run (dead reckoning from 0.1-m initial errors with 0.5-m/s^2 process noise drifts metres),
    and its covariance is of the size of its errors (ANEES between 0.3 and 5: it ignores correlations)."""
    run = sim.run(sim.load(PAPER10), estimator=FILTER, travel_time=20.0, seed=3)
    F = run.setup.formation.follower_index
    error = np.linalg.norm(run.result.r_hat[:, F] - run.result.r[:, F], axis=-1)
    assert error.max() < 0.5, error.max()
    assert 0.3 < run.summary["anees"] < 5.0, run.summary["anees"]


def test_a_plugin_law_gives_the_commands_a_second_implementation_computes():
    """The saturated law's commands, recomputed in the test from the logged estimates and the barycentric
    weights (W r̂ - r̂ with W from the in-neighbour rows, not ``Formation.consensus``), then clipped."""
    scenario = sim.revise(sim.load(PAPER10), follower_law=LAW)
    run = sim.run(scenario, travel_time=14.0, seed=1)
    f, r = run.setup.formation, run.result
    g1, g2 = scenario.gains.g1, scenario.gains.g2
    W = np.zeros((f.n_agents, f.n_agents))
    row = {int(i): k for k, i in enumerate(f.ids)}
    for a in scenario.agents:
        if a.role == "follower":
            nbrs = [row[j] for j in a.in_neighbors]
            tri = f.reference[nbrs]
            # barycentric coordinates of the agent's reference in its in-neighbours' triangle, solved here
            A = np.vstack([tri.T, np.ones(3)])
            W[row[a.id], nbrs] = np.linalg.solve(A, np.append(f.reference[row[a.id]], 1.0))
    F = f.follower_index
    mix = g1 * r.v_hat + g2 * r.r_hat  # (K, N, 2)
    u = np.einsum("fj,kjd->kfd", W[F], mix) - mix[:, F]
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    expected = u * np.minimum(1.0, saturated_consensus.A_MAX / np.maximum(norm, 1e-300))
    np.testing.assert_allclose(r.u[:, F], expected, rtol=1e-9, atol=1e-12)
    assert (norm > saturated_consensus.A_MAX).any(), "the limit never acted: the test would not see it"
    assert np.linalg.norm(r.u[:, F], axis=-1).max() <= saturated_consensus.A_MAX * (1 + 1e-12)


@pytest.mark.slow
def test_the_plugin_filter_runs_through_tstar_on_two_workers(tmp_path):
    """Worker processes (spawn) import the plug-in by name: the search on 2 workers gives the T* and the
    candidates of the same search in this process."""
    path = scenario_with(tmp_path, kind=FILTER)
    done = cdcl("tstar", str(path), "--runs", "4", "--workers", "2", "--tol", "1", "--json", "--no-progress")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)
    assert record["estimator"] == FILTER and record["tstar"] is not None
    here = sim.tstar(path, runs=4, workers=1, tol=1.0)
    assert here.t_star == record["tstar"]
    assert [h["travel_time"] for h in here.summary["history"]] == [h["travel_time"] for h in record["history"]]


@pytest.mark.slow
def test_the_plugin_law_runs_through_cdcl_run_and_tstar(tmp_path, capsys):
    """Saturated at 1 m/s^2, paper10 needs a longer travel time than the paper's 12 s (measured unsafe in 4 of
    4 runs at 12 s, safe in 4 of 4 at 24 s): the T* the law's search finds on 2 workers lies between."""
    path = scenario_with(tmp_path, law=LAW)
    assert main(["run", str(path), "--out", str(tmp_path / "run"), "--travel-time", "24", "--json", "--no-rrd"]) == 0
    assert json.loads(capsys.readouterr().out)["safe"]["all"]
    done = cdcl("tstar", str(path), "--runs", "4", "--workers", "2", "--tol", "1", "--json", "--no-progress")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)
    assert record["tstar"] is not None and 12.0 < record["tstar"] <= 24.0, record["history"]
    assert sim.tstar(path, runs=4, workers=1, tol=1.0).t_star == record["tstar"]  # the API's, in this process


@pytest.mark.slow
def test_filters_registered_from_python_run_in_worker_processes():
    """A name registered in this process reaches spawn workers (they import the factory by module and name)
    and gives the same runs as the plug-in named by module:factory."""
    sim.register_estimator("info_example", information_filter.make, replace=True)
    sim.register_control("saturated_example", saturated_consensus.make, replace=True)
    try:
        scenario = sim.revise(sim.load(PAPER10), estimator="info_example", follower_law="saturated_example")
        by_name = sim.montecarlo(scenario, runs=4, travel_time=16.0, workers=2)
        spec = sim.revise(sim.load(PAPER10), estimator=FILTER, follower_law=LAW)
        by_spec = sim.montecarlo(spec, runs=4, travel_time=16.0, workers=1)
        assert [r["max_tracking_error_m"] for r in by_name.runs] == [r["max_tracking_error_m"] for r in by_spec.runs]
        assert len(by_name.runs) == 4 and by_name.summary["estimator"] == "info_example"
    finally:
        registry.unregister("info_example")
        control_registry.unregister("saturated_example")


def test_a_factory_defined_in_a_test_cannot_go_to_workers_and_says_so():
    def local(context):  # not importable by name
        return information_filter.make(context)

    sim.register_estimator("local_example", local, replace=True)
    try:
        scenario = sim.revise(sim.load(PAPER10), estimator="local_example")
        with pytest.raises(sim.CdclError, match=r"local_example.*cannot be .*workers=1"):
            sim.montecarlo(scenario, runs=2, workers=2)
        assert sim.run(sim.load(PAPER10), estimator="local_example", duration=1.0).summary["estimator"]
        assert len(sim.montecarlo(scenario, runs=2, workers=1, travel_time=16.0).runs) == 2  # in this process
    finally:
        registry.unregister("local_example")


BAD = {
    "examples.no_such_module:make": r"cannot import module 'examples\.no_such_module'",
    "examples.information_filter:nothing": r"has no attribute 'nothing'",
    "examples.information_filter:InformationFilter.name": r"expected a callable factory, got str",
    "badplug:two_arguments": r"signature \(context, extra\) does not take one argument",
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_cdcl_check_refuses_a_bad_plugin_in_one_line(tmp_path, kind):
    (tmp_path / "badplug.py").write_text("def two_arguments(context, extra):\n    return None\n")
    path = scenario_with(tmp_path, kind=kind)
    # badplug.py beside the user, in the current folder; examples/ through PYTHONPATH, as an installed package
    done = cdcl("check", str(path), cwd=tmp_path, env={"PYTHONPATH": str(ROOT)})
    assert done.returncode == 2, (done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert re.search(r"estimator\.kind: .*" + BAD[kind], lines[0]), lines[0]
    assert done.stdout == ""


def test_cdcl_check_refuses_a_bad_law_and_a_malformed_name(tmp_path):
    (tmp_path / "badlaw.py").write_text("def make(formation):\n    return None\n")
    for law, pattern in (("badlaw:make", r"does not take \(formation, g1, g2, dt\)"),
                         ("not a name", r'expected one of "consensus" or a plug-in')):  # fmt: skip
        done = cdcl("check", str(scenario_with(tmp_path, law=law)), cwd=tmp_path)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert re.search(r"control\.follower_law: .*" + pattern, done.stderr), done.stderr


def test_a_plugin_that_makes_no_estimator_is_refused_before_the_run(tmp_path):
    (tmp_path / "halfplug.py").write_text(textwrap.dedent("""
        class Half:
            name = "half"
            def reset(self, initial, rng):
                pass
        def make(context):
            return Half()
    """))
    done = cdcl("run", str(scenario_with(tmp_path, kind="halfplug:make")), "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert done.returncode == 2 and "without predict, update, estimate, stats" in done.stderr, done.stderr
    assert not (tmp_path / "o").exists()


def test_registry_refuses_bad_registrations():
    with pytest.raises(sim.CdclError, match="registered already"):
        sim.register_estimator("joint", information_filter.make)
    with pytest.raises(sim.CdclError, match="plain identifier"):
        sim.register_estimator("a:b", information_filter.make)
    with pytest.raises(sim.CdclError, match="motion_models"):
        sim.register_estimator("x_model", information_filter.make, motion_models=("bicycle",))
    with pytest.raises(sim.CdclError, match="is registered already"):
        sim.register_control("consensus", saturated_consensus.make)


@pytest.mark.slow
def test_plugins_run_on_dask_workers():
    """On a Dask cluster of worker processes the plug-in named by module:factory and the one registered from
    Python both run, and give the runs of this process."""
    from distributed import LocalCluster

    spec = sim.revise(sim.load(PAPER10), estimator=FILTER, follower_law=LAW)
    here = sim.montecarlo(spec, runs=4, travel_time=16.0, workers=1)
    sim.register_estimator("info_dask", information_filter.make, replace=True)
    try:
        named = sim.revise(sim.load(PAPER10), estimator="info_dask", follower_law=LAW)
        with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None) as cluster:
            by_spec = sim.montecarlo(spec, runs=4, travel_time=16.0, scheduler=cluster.scheduler_address)
            by_name = sim.montecarlo(named, runs=4, travel_time=16.0, scheduler=cluster.scheduler_address)
    finally:
        registry.unregister("info_dask")
    errors = [r["max_tracking_error_m"] for r in here.runs]
    assert [r["max_tracking_error_m"] for r in by_spec.runs] == errors
    assert [r["max_tracking_error_m"] for r in by_name.runs] == errors


def test_the_plugin_filter_is_what_runs(tmp_path):
    """Not a built-in in disguise: its estimates differ from every built-in filter's on the same seed."""
    scenario = sim.load(PAPER10)
    mine = sim.run(scenario, estimator=FILTER, travel_time=20.0, seed=2).result.r_hat
    for kind in ("joint", "joint_sparse", "naive", "decentralized", "ci"):
        other = sim.run(scenario, estimator=kind, travel_time=20.0, seed=2).result.r_hat
        assert not np.array_equal(mine, other), kind


def test_the_information_update_is_the_kalman_update():
    """One follower measuring two leaders: the information-form update equals the covariance-form EKF update
    x⁺ = x + K (z - h), P⁺ = (I - K H) P, K = P Hᵀ (H P Hᵀ + R_eff)⁻¹ with the stacked measurements, computed
    here from the measurement model's closed form (R_eff = R + H_t σ_gps² I H_tᵀ)."""
    from estimator.base import InitialState
    from estimator.measurements import Measurements, RangeAzimuth
    from estimator.noise import NoiseModel

    noise = NoiseModel(process_accel_std=0.5, range_std=0.05, azimuth_std=0.02, gps_std=0.3,
                       initial_position_std=0.4, initial_velocity_std=0.2)  # fmt: skip
    context = registry.FilterContext(kind=FILTER, n_agents=4, leader_index=np.array([0, 1, 2]),
                                     follower_index=np.array([3]), dt=0.1, noise=noise)  # fmt: skip
    f = information_filter.make(context)
    r0 = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 8.0], [4.0, 3.0]])
    f.reset(InitialState(r0, np.zeros((4, 2))), np.random.default_rng(5))
    x, P = f.x[0].copy(), f.P[0].copy()
    gps = r0[:3] + np.array([[0.1, -0.2], [0.05, 0.3], [0.0, 0.1]])
    z = np.array([[5.2, np.arctan2(-3.1, -3.9)], [6.1, np.arctan2(-2.9, 6.1)]])
    f.update(Measurements(gps_r=gps, relative=RangeAzimuth(np.array([3, 3]), np.array([0, 1]), z)))
    H, h, R = np.zeros((4, 4)), np.zeros(4), np.zeros((4, 4))
    for m, leader in enumerate((0, 1)):
        d = gps[leader] - x[:2]
        rho = np.hypot(*d)
        h[2 * m:2 * m + 2] = rho, np.arctan2(d[1], d[0])
        J = np.array([[-d[0] / rho, -d[1] / rho], [d[1] / rho**2, -d[0] / rho**2]])  # d h / d p_observer
        H[2 * m:2 * m + 2, :2] = J
        R[2 * m:2 * m + 2, 2 * m:2 * m + 2] = np.diag([0.05**2, 0.02**2]) + noise.gps_std**2 * J @ J.T
    y = z.ravel() - h
    y[1::2] = (y[1::2] + np.pi) % (2 * np.pi) - np.pi
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    np.testing.assert_allclose(f.x[0], x + K @ y, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(f.P[0], (np.eye(4) - K @ H) @ P, rtol=1e-9, atol=1e-14)
