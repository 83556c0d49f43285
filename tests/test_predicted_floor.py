"""The predicted noise floor of ``cdcl check`` (``sim/studies/floor.py``, issue 28 part 2).

(a) The O(N)-memory impulse-response sum against a second implementation written here: the dense discrete
Lyapunov equation of the loop built from ``Formation.W`` (``scipy.linalg.solve_discrete_lyapunov``), to 1e-9.
(b) Against a Monte Carlo of the real episode loop (``sim.episode.run_episode``, the truth estimator, process
noise on): the noise part of each follower's deviation is the noise-on run minus the noise-off run of the same
plan (the loop is linear in the state, so this removes the lag exactly); its per-axis spread after a burn-in,
pooled over steps, both axes and seeds, must be within 25% of the prediction. The bound: the standard error of
that spread is computed from the predicted autocovariance ``C(τ) = [Φ^τ P]_ii`` (for Gaussian samples,
``Var(Σ x²/n) = 2 Σ_{t,t'} C(t - t')² / n²`` per run and axis), and the test first asserts it is below 25% / 4,
so the 25% tolerance is at least four standard errors and a pass is no accident of the seeds.
(c) ``cdcl check`` on a formation too deep for its δ warns and names the followers.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

from sim.cli import main
from sim.compose import RunOptions, Setup
from sim.episode import run_episode
from sim.scenario import load_scenario
from sim.studies.check import check_report
from sim.studies.floor import predicted_floor
from tests.conftest import PAPER10


def dense_lyapunov(setup: Setup) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The steady covariance from the dense loop: ``(P, Φ, follower rows)``, state ``[x; y]`` of all agents."""
    s, f = setup.scenario, setup.formation
    dt, g1, g2, sigma = s.time.dt, s.gains.g1, s.gains.g2, s.noise.process_accel_std
    N = f.n_agents
    M = np.zeros((N, N))
    M[f.follower_index] = f.W  # u_F = W (g1 v + g2 r)
    M[f.gps_index, f.gps_index] = -1.0  # leaders and anchors: u = g1 (v_HT - v) + g2 (r_HT - r)
    eye = np.eye(N)
    phi = np.block([[eye, dt * eye], [dt * g2 * M, eye + dt * g1 * M]])
    Q = np.zeros((2 * N, 2 * N))
    Q[N:, N:] = (sigma * dt) ** 2 * eye  # v += dt (u + η) on every agent
    return solve_discrete_lyapunov(phi, Q), phi, f.follower_index


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("floor") / "g30.toml"
    assert main(["generate", "--followers", "30", "--seed", "0", str(path)]) == 0
    return path


@pytest.fixture(scope="module")
def generated_anchors(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("floor") / "g60a.toml"
    assert main(["generate", "--followers", "60", "--anchors", "4", "--seed", "0", str(path)]) == 0
    return path


@pytest.mark.parametrize("chunk", [256, 4])  # one chunk, and several (the O(N)-memory path)
@pytest.mark.parametrize("which", ["paper10", "generated30", "generated60_anchors"])
def test_matches_the_dense_lyapunov_equation(which, chunk, generated, generated_anchors) -> None:
    path = {"paper10": PAPER10, "generated30": generated, "generated60_anchors": generated_anchors}[which]
    setup = Setup.from_scenario(load_scenario(path))
    if which == "generated60_anchors":
        assert setup.formation.anchor_index.size == 4
    P, _, F = dense_lyapunov(setup)
    want = np.sqrt(np.diag(P)[F])
    floor = predicted_floor(setup, rtol=1e-14, chunk=chunk)
    got = np.array([floor["tracking_std_m"][int(i)] for i in setup.formation.ids[F]])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=0)
    assert floor["converged"]
    assert floor["worst_3sigma_m"] == pytest.approx(3 * want.max(), rel=1e-9)
    # the default accuracy (rtol 1e-6 on the variance) is far inside what any use of it needs
    np.testing.assert_allclose(list(predicted_floor(setup)["tracking_std_m"].values()), want, rtol=1e-5)


def test_anchors_lower_the_floor(tmp_path) -> None:
    """Anchors are local leaders: the same 60 followers with 8 of them anchors have a lower worst spread."""
    worst = []
    for k in (0, 8):
        path = tmp_path / f"a{k}.toml"
        assert main(["generate", "--followers", "60", "--anchors", str(k), "--seed", "0", "--force", str(path)]) == 0
        worst.append(predicted_floor(Setup.from_scenario(load_scenario(path)))["worst_3sigma_m"])
    assert worst[1] < 0.8 * worst[0]


def test_scales_with_the_noise_and_vanishes_without_it() -> None:
    setup = Setup.from_scenario(load_scenario(PAPER10))
    base = predicted_floor(setup)["worst_3sigma_m"]
    s = setup.scenario
    for sigma, want in [(1.0, 2 * base), (0.0, 0.0)]:
        other = Setup.from_scenario(dataclasses.replace(s, noise=dataclasses.replace(s.noise, process_accel_std=sigma)))
        assert predicted_floor(other)["worst_3sigma_m"] == pytest.approx(want, rel=1e-9, abs=1e-15)


def measured_noise_part(setup: Setup, seeds: list[int], travel_time: float, burn_in_s: float) -> np.ndarray:
    """(S, n, F, 2): the noise part of the followers' deviations after the burn-in, one run per seed."""
    base = RunOptions(estimator="truth", travel_time=travel_time)
    off = run_episode(setup, RunOptions(estimator="truth", travel_time=travel_time, noise=False, seed=0))
    k0 = int(round(burn_in_s / setup.scenario.time.dt))
    F = setup.formation.follower_index
    out = []
    for seed in seeds:
        on = run_episode(setup, dataclasses.replace(base, seed=seed))
        np.testing.assert_array_equal(on.r_ht, off.r_ht)
        out.append((on.r - off.r)[k0:, F])
    return np.stack(out)


def relative_standard_error(setup: Setup, n: int, runs: int) -> np.ndarray:
    """(F,) the standard error of a measured spread (n steps a run, ``runs`` runs, both axes) relative to the
    spread, from the predicted autocovariance of the dense loop (module docstring)."""
    P, phi, F = dense_lyapunov(setup)
    C = np.empty((n, F.size))
    X = P.copy()
    for tau in range(n):
        C[tau] = np.diag(X)[F]
        X = phi @ X
    lags = np.arange(n)
    weight = np.where(lags == 0, n, 2 * (n - lags))  # pairs (t, t') at each lag |t - t'|
    var_of_mean_square = 2 * (weight[:, None] * C**2).sum(axis=0) / n**2 / (runs * 2)  # runs x 2 axes
    return 0.5 * np.sqrt(var_of_mean_square) / C[0]  # of the spread (the square root)


def check_against_monte_carlo(setup: Setup, seeds: list[int], travel_time: float, burn_in: float) -> None:
    d = measured_noise_part(setup, seeds, travel_time, burn_in)  # (S, n, F, 2)
    S, n = d.shape[:2]
    measured = np.sqrt(np.mean(d**2, axis=(0, 1, 3)))
    floor = predicted_floor(setup)
    ids = setup.formation.ids[setup.formation.follower_index]
    predicted = np.array([floor["tracking_std_m"][int(i)] for i in ids])
    rel_se = relative_standard_error(setup, n, S)
    assert rel_se.max() < 0.25 / 4, rel_se  # the 25% tolerance is over four standard errors
    ratio = measured / predicted
    assert np.all(np.abs(ratio - 1) < 0.25), ratio
    # and consistent with the sampling error (4.5 SE: 7 or 100 followers, a false alarm below 1e-3)
    assert np.all(np.abs(ratio - 1) < 4.5 * rel_se), (ratio, rel_se)


def test_agrees_with_a_monte_carlo_of_the_real_loop_on_paper10() -> None:
    # ρ = 0.81 at dt: the variance settles in about 3 s; 6 runs of 1,100 steps: a standard error of about 1%
    check_against_monte_carlo(Setup.from_scenario(load_scenario(PAPER10)), list(range(6)), 120.0, 10.0)


@pytest.mark.slow
def test_agrees_with_a_monte_carlo_of_the_real_loop_on_100_followers(tmp_path) -> None:
    path = tmp_path / "g100.toml"  # no anchors: 5 hops deep, as bench/bench_floor.py measures it
    assert main(["generate", "--followers", "100", "--seed", "0", "--anchors", "0", "--force", str(path)]) == 0
    # ρ = 0.987: burn-in 40 s (ρ^(2k) < 1e-4); 8 runs of 2,100 steps
    check_against_monte_carlo(Setup.from_scenario(load_scenario(path)), list(range(8)), 235.0, 40.0)


def test_check_reports_the_floor(capsys) -> None:
    assert main(["check", str(PAPER10), "--json"]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert set(report["predicted_tracking_std_m"]) == {str(i) for i in range(4, 11)}
    assert report["predicted_worst_3sigma_m"] == pytest.approx(3 * max(report["predicted_tracking_std_m"].values()))
    assert report["predicted_worst_3sigma_m"] < report["delta_m"]
    assert "warning" not in captured.err
    assert main(["check", str(PAPER10)]) == 0
    assert "predicted noise floor" in capsys.readouterr().out


def test_check_warns_on_a_formation_too_deep_for_its_delta(tmp_path, capsys) -> None:
    path = tmp_path / "deep.toml"
    # 100 followers, 5 in-neighbour hops deep: a predicted 3σ of 0.23 m, over δ = 0.15 m for many followers
    assert main(["generate", "--followers", "100", "--seed", "0", "--delta", "0.15", "--anchors", "0",
                 "--force", str(path)]) == 0
    capsys.readouterr()
    report = check_report(Setup.from_scenario(load_scenario(path)))
    over = report["predicted_floor"]["over_delta"]
    std = report["predicted_tracking_std_m"]
    assert over and all(3 * std[i] > 0.15 for i in over)
    assert sorted(over) == sorted(i for i, s in std.items() if 3 * s > 0.15)  # and only those
    assert main(["check", str(path)]) == 0
    captured = capsys.readouterr()
    warning = [line for line in captured.err.splitlines() if "predicted 3 sigma over" in line]
    assert len(warning) == 1
    assert f"{len(over)} follower(s)" in warning[0]
    assert ", ".join(map(str, over[:10])) in warning[0]  # the worst ten, named
    assert "over delta = 0.15 m" in captured.out


@pytest.fixture(scope="module")
def generated300_anchors(tmp_path_factory) -> Setup:
    path = tmp_path_factory.mktemp("floor") / "g300a.toml"
    assert main(["generate", "--followers", "300", "--anchors", "45", "--seed", "0", str(path)]) == 0
    return Setup.from_scenario(load_scenario(path))


def test_probe_colours_reach_no_agent_from_two_of_a_colour(generated300_anchors) -> None:
    from sim.studies.floor import loop_matrix_sparse, probe_colours

    M = loop_matrix_sparse(generated300_anchors.formation)
    N = M.shape[0]
    step = (np.abs(M.toarray()) + np.eye(N)) > 0  # [i, j]: j reaches i in one step of the loop
    for d, most in ((1, 20), (3, 40), (8, 120)):
        reach = np.linalg.matrix_power(step.astype(np.int64), d) > 0  # within d steps
        colour = probe_colours(M, d)
        for c in range(colour.max() + 1):  # no agent reached from two agents of one colour
            assert reach[:, colour == c].sum(axis=1).max() <= 1
        assert colour.max() + 1 <= most  # and far fewer columns than the 303 agents (measured: 101 at 8 steps)


@pytest.mark.parametrize("distance, worst_error", [(8, 1e-3), (4, 2e-2)])
def test_probing_agrees_with_the_exact_sum(generated300_anchors, distance, worst_error) -> None:
    # measured: the largest relative error of a follower's std is 1.0e-4 at 8 steps, 8.8e-3 at 4 (median 1.5e-6,
    # 3.5e-4)
    setup = generated300_anchors
    exact = np.array(list(predicted_floor(setup, probing=False)["tracking_std_m"].values()))
    floor = predicted_floor(setup, probing=True, probe_distance=distance)
    got = np.array(list(floor["tracking_std_m"].values()))
    error = np.abs(got / exact - 1.0)
    assert error.max() < worst_error and np.median(error) < worst_error / 10
    assert error.max() > 1e-9  # not the exact sum: the columns do share impulses
    assert "probing (agents" in floor["method"] and floor["converged"]


def test_probing_matches_the_dense_lyapunov_equation_with_anchors(generated_anchors) -> None:
    setup = Setup.from_scenario(load_scenario(generated_anchors))
    P, _, F = dense_lyapunov(setup)
    want = np.sqrt(np.diag(P)[F])
    got = np.array(list(predicted_floor(setup, rtol=1e-14, probing=True, probe_distance=3)["tracking_std_m"].values()))
    np.testing.assert_allclose(got, want, rtol=0.1)  # 3 steps: a rough probe, within 10% of the exact floor
    assert np.abs(got / want - 1).max() > 1e-6  # and probing, not the exact sum


def test_probing_is_the_default_from_probe_from_agents(generated300_anchors, monkeypatch) -> None:
    from sim.studies import floor

    assert "chunks of" in predicted_floor(generated300_anchors)["method"]
    monkeypatch.setattr(floor, "PROBE_FROM", 300)
    assert "probing" in floor.predicted_floor(generated300_anchors)["method"]
