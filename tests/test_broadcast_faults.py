"""Imperfect communication in the decentralized filters (``estimator/double_integrator/split_ci.py``, "Imperfect
communication"): measurements fused with older copies of their targets' broadcasts, predicted to the measurement
time.

The channel is written here (:class:`BroadcastChannel`): every broadcast of a measured target is lost on its
way to the observer with a fixed probability, drawn with a seeded generator when it is sent, and arrives a
fixed number of steps later; it fills ``RangeAzimuth.copy_age``. The statistical test runs paper10
(``scenarios/paper10.toml``) in closed loop on point masses (:func:`episode`): the control laws act on the
filter's estimates, so the commands the receivers cannot know react to the estimation errors.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from control.laws import follower_control, leader_control
from estimator import models
from estimator.base import InitialState, Motion
from estimator.consistency import average_bounds, nees
from estimator.double_integrator.split_ci import SplitCIFollowers, _copy_prediction
from estimator.measurements import Measurements, RangeAzimuth
from estimator.noise import NoiseModel
from estimator.split_ci_common import KINDS
from sim.compose import Setup
from sim.scenario.schema import load_scenario
from tests.conftest import SCENARIOS
from tests.test_estimator_filters import DT, LEADERS, NOISE, PAPER, SIGMA_ACCEL, simulate

HORIZON = 10  # [steps] kept: a copy older than this is left out (30% loss and 2 steps' delay: 0.3^9 of them)
INPUT_CHANGE_STD = 1.0  # [m/s^2] per step; paper10's closed loop: 0.68-0.80 RMS (either kind, these faults or none)


class BroadcastChannel:
    """Copies of the targets' broadcasts, per measured pair: each broadcast is lost on its way to the observer
    with probability ``loss`` (drawn when it is sent, with ``rng``) and otherwise arrives ``delay`` steps
    later.

    Parameters
    ----------
    n_pairs : int
        The measured (observer, target) pairs, in the order of every batch of measurements.
    loss : float
    delay : int
        [steps]
    rng : numpy.random.Generator
    """

    def __init__(self, n_pairs: int, loss: float, delay: int, rng: np.random.Generator) -> None:
        self.loss, self.delay, self.rng = loss, delay, rng
        self.newest = np.full(n_pairs, -1)  # step of the newest copy each observer holds; -1: none yet
        self.in_flight: deque[tuple[int, int, np.ndarray]] = deque()  # (arrival step, sent at, arrives)

    def ages(self, k: int) -> np.ndarray:
        """(n_pairs,) copy ages at the update of step ``k`` [steps]. The broadcast of step k, sent after that
        update, is drawn here: its fate does not depend on when it is drawn, and with no delay it is the one
        fused in waves (age 0)."""
        self.in_flight.append((k + self.delay, k, self.rng.random(self.newest.size) >= self.loss))
        while self.in_flight and self.in_flight[0][0] <= k:
            _, sent, arrives = self.in_flight.popleft()
            self.newest[arrives] = sent
        return np.where(self.newest >= 0, k - self.newest, -1)


def followers(kind: str, horizon: int = 0, input_change_std: float | None = None, **kw) -> SplitCIFollowers:
    return SplitCIFollowers(
        kind, n_agents=PAPER.n, leader_index=LEADERS, follower_index=PAPER.followers, dt=DT,
        noise=NOISE, broadcast_horizon_steps=horizon, broadcast_input_change_std=input_change_std, **kw,
    )  # fmt: skip


def with_ages(m: Measurements, age) -> Measurements:
    rel = m.relative
    return Measurements(m.gps_r, RangeAzimuth(rel.observer, rel.target, rel.z, copy_age=age))


def started(f: SplitCIFollowers, steps) -> SplitCIFollowers:
    f.reset(InitialState(steps[0].r, steps[0].v), np.random.default_rng(3))
    return f


def assert_same_filters(a: SplitCIFollowers, b: SplitCIFollowers) -> None:
    for name in ("x", "P_i", "P_d"):
        assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


# ----------------------------------------------------------------------------------------------------------
# this step's copies: today's fusion


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("compiled", [True, False])
def test_current_copies_fuse_as_without_faults_bit_for_bit(kind, compiled):
    """copy_age all 0, with broadcasts kept (horizon 4), equals the filter without copy_age and without a
    horizon, step by step: states, covariances, ω, counters and innovations."""
    steps = simulate(PAPER, 60, seed=5)
    today = started(followers(kind, compiled=compiled), steps)
    zero = started(followers(kind, 4, 1.0, compiled=compiled), steps)
    for step in steps:
        today.update(step.measurements)
        zero.update(with_ages(step.measurements, np.zeros(len(step.measurements.relative), dtype=np.int64)))
        assert_same_filters(today, zero)
        for got, want in zip(zero.innovations(), today.innovations(), strict=True):
            assert_array_equal(got, want)
        for f in (today, zero):
            f.predict(Motion(step.u, DT))
    assert_array_equal(np.concatenate(today.omega), np.concatenate(zero.omega))
    assert today.stats() == zero.stats()
    assert zero.stats()["broadcast"] == {"no_copy": 0, "expired": 0, "stale_fused": 0, "mean_age": 0.0, "max_age": 0}
    nis = today.innovations()[2]
    assert nis.shape == (9,) and np.isfinite(nis).all()


# ----------------------------------------------------------------------------------------------------------
# older copies: prediction


def closed_form_prediction(x, P, u, a, dt, sigma_accel, sigma_change):
    """A copy ``(x, P)`` sent with command ``u`` and held ``a`` steps: F^a x + Σ F^i G u, and
    F^a P F^aᵀ + Σ_{i<a} F^i Q F^iᵀ + (a - 1) σ_Δu² Σ_{j=1}^{a-1} j² F^{a-1-j} G Gᵀ F^{a-1-j}ᵀ."""
    F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    G = np.array([[0, 0], [0, 0], [dt, 0], [0, dt]], dtype=float)
    Fp = [np.linalg.matrix_power(F, i) for i in range(a + 1)]
    position = x[:2] + a * dt * x[2:] + dt**2 * a * (a - 1) / 2 * u  # forward Euler, the command held
    velocity = x[2:] + a * dt * u
    cov = Fp[a] @ P @ Fp[a].T + sum(Fp[i] @ (sigma_accel**2 * G @ G.T) @ Fp[i].T for i in range(a))
    cov = cov + (a - 1) * sigma_change**2 * sum(j**2 * Fp[a - 1 - j] @ G @ G.T @ Fp[a - 1 - j].T for j in range(1, a))
    return np.concatenate([position, velocity]), cov


@pytest.mark.parametrize("sigma_change", [0.0, 0.8])
def test_an_aged_copy_is_the_closed_form_prediction_of_what_was_sent(sigma_change):
    """A follower's copy (its [x, v] and P_i + P_d after its update of step s, and the command of step s)
    and a leader's (its GPS filter's [r, v] and covariance), predicted by 1 to 6 steps, equal the closed form
    written in :func:`closed_form_prediction`."""
    steps = simulate(PAPER, 20, seed=6)
    f = started(followers("decentralized", 6, sigma_change), steps)
    s, follower, leader = 10, 9, 1  # agent 10 (follower position 6) and leader 2
    for step in steps[:s]:
        f.update(step.measurements)
        f.predict(Motion(step.u, DT))
    f.update(steps[s].measurements)
    sent_f = f.x[6].copy(), (f.P_i[6] + f.P_d[6]).copy()
    sent_l = np.concatenate([f.leaders.r[1], f.leaders.v[1]]), np.kron(f.leaders.P[1], np.eye(2))
    u = steps[s].u
    f.predict(Motion(u, DT))
    for a in range(1, 7):
        x, P = f.predicted_copies([follower, leader], [a, a])
        for m, (sx, sP, su) in enumerate([(*sent_f, u[follower]), (*sent_l, u[leader])]):
            x_want, P_want = closed_form_prediction(sx, sP, su, a, DT, SIGMA_ACCEL, sigma_change)
            assert_allclose(x[m], x_want, rtol=1e-13, atol=1e-13)
            assert_allclose(P[m], P_want, rtol=1e-12, atol=1e-15)
        f.update(steps[s + a].measurements)
        f.predict(Motion(steps[s + a].u, DT))
    with pytest.raises(ValueError, match="age"):
        f.predicted_copies([follower], [7])


def test_the_inflation_bounds_the_hold_error_of_every_command_sequence_within_the_bound():
    """U_a against the exact covariance of ``Σ_{j=1}^{a-1} F^{a-1-j} G δ_j`` (the error of holding the
    command) for commands whose one-step changes have covariance σ² I: all equal (the changes add up), all
    independent (a random walk) and alternating. U_a bounds each, and is exact at a = 2 (one change)."""
    sigma, horizon = 0.7, 8
    U = _copy_prediction(DT, horizon, 0.0, sigma)[2]  # no process noise: the inflation alone
    F = np.array([[1, 0, DT, 0], [0, 1, 0, DT], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    G = np.array([[0, 0], [0, 0], [DT, 0], [0, DT]], dtype=float)
    assert_array_equal(U[:2], 0.0)  # ages 0 and 1: the copy carries the command applied
    for a in range(2, horizon + 1):
        A = [np.linalg.matrix_power(F, a - 1 - j) @ G for j in range(1, a)]  # δ_j enters through A[j - 1]
        n = a - 1
        # δ_j = Σ_{i<=j} w_i for one-step changes w_i with cov(w_i, w_l) = c[i, l] σ² I
        sign = (-1.0) ** np.arange(n)
        for c in (np.ones((n, n)), np.eye(n), np.outer(sign, sign)):
            cum = np.tril(np.ones((n, n)))  # δ = cum @ w
            D = cum @ c @ cum.T
            exact = sigma**2 * sum(D[j, i] * A[j] @ A[i].T for j in range(n) for i in range(n))
            assert np.linalg.eigvalsh(U[a] - exact).min() >= -1e-12 * np.abs(U[a]).max(), (a, c)
            if a == 2:
                assert_allclose(U[a], exact, rtol=1e-12)


# ----------------------------------------------------------------------------------------------------------
# measurements that cannot be fused


@pytest.mark.parametrize("kind", KINDS)
def test_measurements_without_a_usable_copy_are_counted_and_left_out(kind):
    """No copy (-1), a copy beyond the horizon, and one older than the run: not fused, counted, NaN NIS;
    the others are fused exactly as without them."""
    steps = simulate(PAPER, 8, seed=7)
    a, b = started(followers(kind, 3, 1.0), steps), started(followers(kind, 3, 1.0), steps)
    for step in steps[:5]:
        for f in (a, b):
            f.update(step.measurements)
            f.predict(Motion(step.u, DT))
    rel = steps[5].measurements.relative
    age = np.array([0, -1, 2, 4, 0, 1, -1, 3, 0])  # measurement 3: beyond the horizon of 3
    usable = age >= 0
    usable[3] = False
    a.update(with_ages(steps[5].measurements, age))
    kept = RangeAzimuth(rel.observer[usable], rel.target[usable], rel.z[usable], copy_age=age[usable])
    b.update(Measurements(steps[5].measurements.gps_r, kept))
    assert_same_filters(a, b)
    stats = a.stats()
    assert stats["broadcast"]["no_copy"] == 2 and stats["broadcast"]["expired"] == 1
    m = stats["measurements"]
    assert (
        m["used"] + m["gated"] + m["unanchored"] + stats["broadcast"]["no_copy"] + stats["broadcast"]["expired"]
        == 6 * 9
    )
    observer, target, nis = a.innovations()
    assert_array_equal(observer, rel.observer)
    assert_array_equal(target, rel.target)
    assert_array_equal(np.isnan(nis), ~usable)
    # after 1 update only a copy of age 1 exists: age 2 is older than the run
    c = started(followers(kind, 3, 1.0), steps)
    c.update(steps[0].measurements)
    c.predict(Motion(steps[0].u, DT))
    used, gated = c.used, c.gated
    c.update(with_ages(steps[1].measurements, np.array([2, 1, 1, 1, 1, 1, 1, 1, 1])))
    nis = c.innovations()[2]
    assert c.stats()["broadcast"]["expired"] == 1 and np.isnan(nis[0]) and c.used + c.gated == used + gated + 8
    assert c.stats()["broadcast"]["stale_fused"] == c.used - used == int((nis[1:] <= c.gate_threshold).sum())
    with pytest.raises(ValueError, match="copy_age"):
        c.update(with_ages(steps[2].measurements, np.full(9, -2)))


@pytest.mark.parametrize("kind", KINDS)
def test_a_leader_without_a_fix_is_not_an_anchor(kind):
    """During a GPS outage of leader 1 (row 0): the measurement of it with this step's copy is left out and
    counted (unanchored); the leader broadcasts its GPS filter's prediction, all of it dependent; an older
    copy of it is still fused (a prediction of what it sent, which never was an anchor)."""
    steps = simulate(PAPER, 12, seed=8)
    f = started(followers(kind, 3, 1.0), steps)
    for step in steps[:6]:
        f.update(step.measurements)
        f.predict(Motion(step.u, DT))
    gps = steps[6].measurements.gps_r.copy()
    gps[0] = np.nan
    rel = steps[6].measurements.relative
    first = rel.observer == 3  # row 3 (agent 4) measures leader row 0 only
    g = started(followers(kind, 3, 1.0), steps)
    for step in steps[:6]:
        g.update(step.measurements)
        g.predict(Motion(step.u, DT))
    f.update(Measurements(gps, rel))
    g.update(Measurements(gps, RangeAzimuth(rel.observer[~first], rel.target[~first], rel.z[~first])))
    assert_same_filters(f, g)
    assert f.stats()["measurements"]["unanchored"] == 1 and np.isnan(f.innovations()[2][first]).all()
    p, C_i, C_d = f.broadcasts()
    assert_array_equal(p[0], f.leaders.r[0])
    assert_array_equal(C_i[0], 0.0)
    assert_array_equal(C_d[0], f.leaders.position_covariances()[0])
    assert C_d[0, 0, 0] > 0
    f.predict(Motion(steps[6].u, DT))
    gps = steps[7].measurements.gps_r.copy()
    gps[0] = np.nan
    f.update(with_ages(Measurements(gps, steps[7].measurements.relative), np.where(first, 2, 0)))
    assert f.stats()["measurements"]["unanchored"] == 1 and f.stats()["broadcast"]["stale_fused"] == 1


def test_an_aged_copy_of_a_leader_is_no_anchor():
    """Agent 4 (row 3) measures only leader 1 (row 0). With this step's fixes its split-CI updates are exact
    Kalman updates (ω = 1) and nothing in its covariance becomes dependent; with copies two steps old the
    copy's error is dependent: from the second fusion on, ω is searched inside (0, 1)."""
    steps = simulate(PAPER, 30, seed=9)
    out = {}
    for age in (0, 2):
        f = started(followers("decentralized", 3, 1.0), steps)
        for k, step in enumerate(steps):
            rel = step.measurements.relative
            mine = rel.observer == 3
            only = RangeAzimuth(rel.observer[mine], rel.target[mine], rel.z[mine], copy_age=[age if k >= age else -1])
            f.update(Measurements(step.measurements.gps_r, only))
            f.predict(Motion(step.u, DT))
        out[age] = f
    assert_array_equal(np.concatenate(out[0].omega), 1.0)
    assert_array_equal(out[0].P_d[0], 0.0)
    omega = np.concatenate(out[2].omega)
    assert omega.size == out[2].used > 20 and omega[0] == 0.0 and ((omega[1:] > 0) & (omega[1:] < 1)).all()
    assert np.linalg.eigvalsh(out[2].P_d[0]).max() > 1e-6
    assert out[2].stats()["broadcast"]["stale_fused"] == out[2].used


# ----------------------------------------------------------------------------------------------------------
# the compiled kernel


@pytest.mark.parametrize("kind", KINDS)
def test_the_compiled_fusion_equals_the_numpy_reference_under_faults(kind):
    """Lost broadcasts (40%, so copies of ages 0 to a few), a GPS outage of leader 1 and gross outliers the gate
    rejects: both paths use, gate and leave out the same measurements, with the same ω, states, covariances
    (bounds of tests/test_split_ci.py's comparison) and NIS."""
    steps = simulate(PAPER, 60, seed=10)
    a, b = (
        started(followers(kind, HORIZON, INPUT_CHANGE_STD), steps),
        started(followers(kind, HORIZON, INPUT_CHANGE_STD), steps),
    )
    b.compiled = False
    channel = BroadcastChannel(9, 0.4, 0, np.random.default_rng(11))  # no delay: current and older copies
    rng = np.random.default_rng(12)
    for k, step in enumerate(steps):
        rel = step.measurements.relative
        z = rel.z.copy()
        if k % 7 == 3:
            z[rng.integers(len(z)), 0] += 5.0
        gps = step.measurements.gps_r.copy()
        if 20 <= k < 30:
            gps[0] = np.nan
        measured = Measurements(gps, RangeAzimuth(rel.observer, rel.target, z, copy_age=channel.ages(k)))
        for f in (a, b):
            f.update(measured)
        assert_allclose(a.x, b.x, rtol=0, atol=1e-13)
        assert_allclose(a.P_i, b.P_i, rtol=0, atol=3e-14 * np.abs(b.P_i).max())
        assert_allclose(a.P_d, b.P_d, rtol=0, atol=3e-14 * max(np.abs(b.P_d).max(), 1e-300))
        nis_a, nis_b = a.innovations()[2], b.innovations()[2]
        assert_array_equal(np.isnan(nis_a), np.isnan(nis_b))
        assert_allclose(nis_a, nis_b, rtol=1e-9)
        for f in (a, b):
            f.predict(Motion(step.u, DT))
    assert a.stats() == b.stats()
    s = a.stats()
    assert a.gated > 0 and s["measurements"]["unanchored"] > 0 and s["broadcast"]["no_copy"] > 0
    assert s["broadcast"]["stale_fused"] > 0.2 * a.used
    assert_array_equal(np.concatenate(a.omega), np.concatenate(b.omega))


# ----------------------------------------------------------------------------------------------------------
# consistency in closed loop on paper10

SETUP = Setup.from_scenario(load_scenario(SCENARIOS / "paper10.toml"))
IDS = [a.id for a in SETUP.scenario.agents]
PAIRS = np.array([(IDS.index(a.id), IDS.index(t)) for a in SETUP.scenario.agents for t in a.measures])


def episode(kind: str, seed: np.random.SeedSequence, loss: float = 0.0, delay: int = 0, stale: bool = False):
    """One closed-loop run of paper10 on point masses (the paper's double integrator, as sim/plants/point.py),
    the filter ``kind`` fed through a :class:`BroadcastChannel`; ``stale``: copies fused as sent, unpredicted
    (what the test must catch).

    Returns
    -------
    nees : (K, n_f) float
        Each follower's 2-D position NEES at every update time.
    stats : dict
        The filter's.
    """
    scenario, formation = SETUP.scenario, SETUP.formation
    noise, est, g1, g2, dt = scenario.noise, scenario.estimator, scenario.gains.g1, scenario.gains.g2, scenario.time.dt
    L, F = formation.leader_index, formation.follower_index
    rng_plant, rng_sensor, rng_filter, rng_channel = (np.random.default_rng(s) for s in seed.spawn(4))
    faults = loss > 0 or delay > 0
    f = SplitCIFollowers(
        kind, n_agents=formation.n_agents, leader_index=L, follower_index=F, dt=dt,
        noise=NoiseModel(
            process_accel_std=noise.process_accel_std, range_std=noise.range_std, azimuth_std=noise.azimuth_std,
            gps_std=noise.gps_std, compass_std=0.0, initial_position_std=est.initial_position_std,
            initial_velocity_std=est.initial_velocity_std, gate_probability=est.gate_probability,
        ),
        broadcast_horizon_steps=HORIZON if faults else 0,
        broadcast_input_change_std=INPUT_CHANGE_STD if faults else None,
    )  # fmt: skip
    if stale:
        f._copy_Phi[:], f._copy_Gamma[:], f._copy_Q[:] = np.eye(4), 0.0, 0.0
    t = dt * np.arange(int(round((scenario.time.travel_time + scenario.time.settle_time) / dt)) + 1)
    rL, vL, _ = SETUP.plan.state(t)
    r, v = formation.desired_positions(rL[0]), formation.desired_positions(vL[0])
    f.reset(InitialState(r, v), rng_filter)
    channel = BroadcastChannel(len(PAIRS), loss, delay, rng_channel) if faults else None
    obs, tgt = PAIRS[:, 0], PAIRS[:, 1]
    out, u = np.empty((t.size, F.size)), np.zeros((formation.n_agents, 2))
    for k in range(t.size):
        z = models.range_azimuth(r[obs], r[tgt]) + rng_sensor.standard_normal((obs.size, 2)) * [
            noise.range_std, noise.azimuth_std,
        ]  # fmt: skip
        z[:, 1] = models.wrap_angle(z[:, 1])
        gps = r[L] + noise.gps_std * rng_sensor.standard_normal((L.size, 2))
        f.update(Measurements(gps, RangeAzimuth(obs, tgt, z, copy_age=None if channel is None else channel.ages(k))))
        e = f.estimate()
        out[k] = nees(e.r[F] - r[F], e.P[F])
        u[L] = leader_control(e.r[L], e.v[L], rL[k], vL[k], g1, g2)
        u[F] = follower_control(formation, e.r, e.v, g1, g2)
        r, v = r + dt * v, v + dt * (u + noise.process_accel_std * rng_plant.standard_normal(u.shape))
        f.predict(Motion(u.copy(), dt))
    return out, f.stats()


@pytest.mark.parametrize("kind", KINDS)
def test_a_closed_loop_run_with_lost_and_late_broadcasts_accounts_for_every_measurement(kind):
    nees_k, stats = episode(kind, np.random.SeedSequence(1), loss=0.3, delay=2)
    m, b = stats["measurements"], stats["broadcast"]
    assert m["used"] + m["gated"] + m["unanchored"] + b["no_copy"] + b["expired"] == nees_k.shape[0] * len(PAIRS)
    assert b["no_copy"] >= 2 * len(PAIRS)  # nothing has arrived during the first two steps
    assert b["stale_fused"] == m["used"] and 2 <= b["max_age"] <= HORIZON
    assert 2.2 < b["mean_age"] < 2.7  # 2 + 0.3 / 0.7 = 2.43 expected of a geometric number of losses
    assert np.isfinite(nees_k).all() and nees_k.mean() < 4.0


RUNS = 50


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_lost_and_late_broadcasts_never_make_the_filter_overconfident(kind):
    """paper10, 50 seeded closed-loop runs, 30% of broadcasts lost and the rest 0.2 s (2 steps) late: the
    run-averaged NEES of each follower is above the upper end of its 95% chi-square interval (2.59 for 50
    runs) at no more than 5% of the update times, as without faults; fusing the copies as sent, unpredicted,
    fails by far.

    Measured (fraction of update times x followers above the bound, ANEES): decentralized 0.0074, 1.54
    without faults and 0.0005, 1.13 with them; ci 0.0127, 1.17 and 0.0011, 0.38 (more conservative: a
    leader's older copy is no anchor, so its observers intersect instead of updating exactly). Copies fused
    unpredicted: above at 0.88 of them (both kinds, 10 runs).
    """
    high = average_bounds(RUNS, dof=2)[1]
    seeds = np.random.SeedSequence(2026).spawn(RUNS)
    measured = {}
    for label, options in (("ideal", {}), ("faults", {"loss": 0.3, "delay": 2})):
        anees = np.mean([episode(kind, s, **options)[0] for s in seeds], axis=0)  # (K, n_f)
        measured[label] = ((anees > high).mean(), anees.mean())
        assert (anees > high).mean() <= 0.05, (label, measured)
    stale = np.mean([episode(kind, s, 0.3, 2, stale=True)[0] for s in seeds[:10]], axis=0)
    assert (stale > average_bounds(10, dof=2)[1]).mean() > 0.5, measured
