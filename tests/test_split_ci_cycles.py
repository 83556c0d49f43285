"""Split CI on cyclic measurement graphs (estimator/split_ci_common.py, "Cycles"): an agent's own independent
part must not count as independent of a neighbour that has fused it.

The fast tests compare the filters' covariances with a second computation of the true error covariance: the
filter runs at the truth on noise-free measurements, so its update of the state is, to first order, a linear
map of the errors it starts from and of the noise of each measurement, and central differences of the
filter's own state update give that map without any of its covariance formulas. Propagated exactly (with the
process noise of the motion model and each sensor's noise), the errors of this linearized system have the
covariance Σ; a conservative filter's ``P_i + P_d`` of each agent dominates that agent's block of Σ
(``P - Σ`` positive semidefinite). On a cycle the old rule (the observer's own independent part counted as
independent of a copy that carries it) gave 0.73 of Σ in one direction after one step (the mutual pair
below) and 0.88 on the three-cycle.

The slow test is the Monte Carlo of the review: paper10 with every follower pair mutual, and a generated
lattice whose sensing range makes every follower pair mutual.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose, assert_array_equal
from scipy.stats import chi2
from scipy.stats import t as student_t

from estimator import models
from estimator.base import InitialState, Motion
from estimator.double_integrator.split_ci import SplitCIFollowers
from estimator.measurements import Measurements, RangeAzimuth
from estimator.noise import NoiseModel
from estimator.split_ci_common import Holdings
from estimator.unicycle.ekf import compound
from estimator.unicycle.split_ci import SplitCIUnicycle
from tests.conftest import PAPER10

DT = 0.1  # [s]
SIGMA_ACCEL = 0.5  # [m/s²]
R_SENSOR = np.diag([0.03**2, 0.01**2])  # range [m²], azimuth [rad²]: the paper's noise
STEP = 1e-6  # central differences [m, rad]; the maps are smooth at this scale (rounding ~1e-9)

# One leader (row 0) and followers. MUTUAL: A (row 1) measures the leader and B, B (row 2) measures A.
# THREE_CYCLE: A measures the leader and B, B measures C, C measures A. CHAIN: acyclic, B measures A.
POSITIONS = {"mutual": [[0, 0], [6, 1], [3, 5]], "three_cycle": [[0, 0], [6, 1], [3, 5], [8, 6]],
             "chain": [[0, 0], [6, 1], [3, 5]]}  # fmt: skip
PAIRS = {"mutual": [(1, 0), (1, 2), (2, 1)], "three_cycle": [(1, 0), (1, 2), (2, 3), (3, 1)],
         "chain": [(1, 0), (2, 1)]}  # fmt: skip


def _noise(gps_std: float) -> NoiseModel:
    return NoiseModel(process_accel_std=SIGMA_ACCEL, range_std=0.03, azimuth_std=0.01, gps_std=gps_std,
                      initial_position_std=0.5, initial_velocity_std=0.1, gate_probability=None)  # fmt: skip


def _jacobian(fn, n_in: int) -> np.ndarray:
    """Central differences of ``fn`` (R^n_in -> R^m) at 0."""
    cols = []
    for c in range(n_in):
        e = np.zeros(n_in)
        e[c] = STEP
        cols.append((fn(e) - fn(-e)) / (2 * STEP))
    return np.stack(cols, axis=1)


def _dominance(P: np.ndarray, Sigma: np.ndarray) -> float:
    """Smallest generalised eigenvalue of (P, Σ): the largest scale s with s Σ <= P (>= 1: P dominates Σ)."""
    return float(scipy.linalg.eigh(P, Sigma, eigvals_only=True).min())


def double_integrator_dominance(scene: str, compiled: bool, steps: int = 8, gps_std: float = 0.0) -> np.ndarray:
    """(steps, followers) dominance of each follower's P_i + P_d over its block of the true Σ (module docstring)."""
    r = np.array(POSITIONS[scene], dtype=float)
    v = 0.3 * np.column_stack([np.cos(np.arange(len(r))), np.sin(np.arange(len(r)))])  # [m/s] slow drift
    n, leaders = len(r), [0]
    followers = list(range(1, n))
    nf, L = len(followers), len(leaders)
    f = SplitCIFollowers("decentralized", n_agents=n, leader_index=leaders, follower_index=followers, dt=DT,
                         noise=_noise(gps_std), compiled=compiled)  # fmt: skip
    f.reset(InitialState(r, v), np.random.default_rng(0))
    f.x = np.concatenate([r[followers], v[followers]], axis=1)  # start at the truth: the errors are the inputs
    Sigma = np.kron(np.eye(nf), np.diag(f._P0_diag))
    obs, tgt = np.array(PAIRS[scene]).T
    M = obs.size
    F, _ = models.double_integrator(DT)
    Q = models.double_integrator_Q(DT, SIGMA_ACCEL)
    N = np.diag(np.concatenate([np.tile(np.diag(R_SENSOR), M), np.full(2 * L, gps_std**2)]))
    out = np.empty((steps, nf))
    for k in range(steps):
        z, gps = models.range_azimuth(r[obs], r[tgt]), r[leaders].copy()

        def updated(e, f=f, z=z, gps=gps):  # e: the prior errors, each measurement's noise, each fix's noise
            dx, dz, dg = np.split(e, [4 * nf, 4 * nf + 2 * M])
            g = copy.deepcopy(f)
            g.x = g.x + dx.reshape(nf, 4)
            g.update(Measurements(gps + dg.reshape(L, 2), RangeAzimuth(obs, tgt, z + dz.reshape(M, 2))))
            return g.x.ravel()

        J = _jacobian(updated, 4 * nf + 2 * M + 2 * L)
        A, B = J[:, : 4 * nf], J[:, 4 * nf :]
        Sigma = A @ Sigma @ A.T + B @ N @ B.T
        f.update(Measurements(gps, RangeAzimuth(obs, tgt, z)))
        P = f.P_i + f.P_d
        out[k] = [_dominance(P[i], Sigma[4 * i : 4 * i + 4, 4 * i : 4 * i + 4]) for i in range(nf)]
        f.predict(Motion(np.zeros((n, 2)), DT))  # the truth drifts at constant velocity; its noise is in Σ
        Fb = np.kron(np.eye(nf), F)
        Sigma = Fb @ Sigma @ Fb.T + np.kron(np.eye(nf), Q)
        r = r + DT * v
    return out


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("scene", ["mutual", "three_cycle"])
def test_split_ci_dominates_the_true_error_covariance_on_a_cycle(scene, compiled):
    """Both fusion paths (the compiled kernel and the numpy reference); measured after the fix: at least
    1.000 (the first step is an exact Kalman update), 1.008-2.8 afterwards; 0.73 and 0.88 before."""
    dominance = double_integrator_dominance(scene, compiled)
    assert dominance.min() >= 1.0 - 1e-6, dominance.min(axis=0)


def test_split_ci_dominates_it_with_noisy_leader_fixes_too():
    dominance = double_integrator_dominance("mutual", compiled=True, gps_std=0.05)
    assert dominance.min() >= 1.0 - 1e-6, dominance.min(axis=0)


def test_an_acyclic_graph_moves_nothing_and_stays_dominant():
    """The chain never brings an agent's information back to it: nothing moves (results as before the rule)."""
    dominance = double_integrator_dominance("chain", compiled=True)
    assert dominance.min() >= 1.0 - 1e-6


def unicycle_dominance(scene: str, steps: int = 8) -> np.ndarray:
    """The same for the unicycle filter: robot 0 measures a landmark and, on the ``mutual`` scene, robot 1,
    which measures robot 0 (on ``chain`` too); the odometry noise and the truth's motion through
    :func:`estimator.unicycle.ekf.compound`."""
    x_true = np.array([[0.0, 0.0, 0.3], [4.0, 2.0, 2.0]])
    landmarks = np.array([[3.0, -3.0]])
    n, d = 2, 3
    f = SplitCIUnicycle("decentralized", n_robots=n, landmarks=landmarks, landmark_cov=np.zeros((1, 2, 2)),
                        gate_probability=None)  # fmt: skip
    P0 = np.diag([0.04, 0.04, 0.01])
    f.reset(x_true, P0)
    Sigma = np.kron(np.eye(n), P0)
    delta = np.array([[0.05, 0.0, 0.02], [0.04, 0.0, -0.03]])  # per-step increments in the robots' frames
    cov = np.diag([1e-6, 1e-5, 4e-5])  # [m², m², rad²] per step
    # subject 2 is the landmark
    obs, tgt = (np.array([0, 0, 1]), np.array([2, 1, 0])) if scene == "mutual" else (np.array([0, 1]), np.array([2, 0]))
    M = obs.size
    out = np.empty((steps, n))
    for k in range(steps):
        p_t = np.concatenate([x_true[:, :2], landmarks])[tgt]
        z = models.range_bearing(x_true[obs], p_t)

        def updated(e, f=f, z=z):  # e: the prior errors, then each measurement's noise
            g = copy.deepcopy(f)
            g.X = g.X + e[: n * d].reshape(n, d)
            g.update(obs, tgt, z + e[n * d :].reshape(M, 2), R_SENSOR)
            return g.X.ravel()

        J = _jacobian(updated, n * d + 2 * M)
        A, B = J[:, : n * d], J[:, n * d :]
        Sigma = A @ Sigma @ A.T + B @ np.kron(np.eye(M), R_SENSOR) @ B.T
        f.update(obs, tgt, z, R_SENSOR)
        P = f.pose_covariances()
        out[k] = [_dominance(P[i], Sigma[d * i : d * i + d, d * i : d * i + d]) for i in range(n)]
        # the motion: x' = compound(x, delta + w), linearized by central differences as well
        X0 = f.X.copy()

        def moved(e, X0=X0):  # e: the pose errors, then the increments' noise
            return compound(X0 + e[: n * d].reshape(n, d), delta + e[n * d :].reshape(n, d)).ravel()

        J = _jacobian(moved, 2 * n * d)
        Fx, Fw = J[:, : n * d], J[:, n * d :]
        f.predict_increment(delta, np.broadcast_to(cov, (n, d, d)))
        Sigma = Fx @ Sigma @ Fx.T + Fw @ np.kron(np.eye(n), cov) @ Fw.T
        x_true = compound(x_true, delta)
    return out


@pytest.mark.parametrize("scene", ["mutual", "chain"])
def test_the_unicycle_filter_dominates_the_true_error_covariance(scene):
    """On the cycle and on the chain: a neighbour's independent part, fused once, is carried by the observer
    (before, it kept counting as independent of it: 0.14 of Σ on the chain and 0.22 on the cycle after 8 steps)."""
    dominance = unicycle_dominance(scene)
    assert dominance.min() >= 1.0 - 1e-6, dominance.min(axis=0)


# --- the bookkeeping against a second implementation ---------------------------------------------------------


def _epoch_reference_run(n: int, slots: int | None, seed: int, steps: int = 200):
    """Random steps of random fusions among ``n`` agents (anchors too), each step in up to three waves of rounds,
    answered by Holdings (numpy and compiled) and by a reference that keeps, for every estimate, the epoch of
    every agent's independent part it carries (a dict per agent; an epoch ends when its agent moves). The
    reference's answers drive the moves. Yields, per round, (holds, holding) of both paths and the reference's
    (shared, held, moved-within-the-wave)."""
    rng = np.random.default_rng(seed)
    h, hc = Holdings(n, slots=slots), Holdings(n, compiled=True, slots=slots)
    epoch = np.zeros(n, dtype=int)
    carry: list[dict[int, int]] = [{} for _ in range(n)]
    for _ in range(steps):
        m = int(rng.integers(1, 2 * n))
        obs, tgt = rng.integers(0, n, m), rng.integers(-1, n, m)
        tgt[tgt == obs] = -1
        h.start_step(obs, tgt)
        hc.start_step(obs, tgt)
        for wave in np.array_split(rng.permutation(m), int(rng.integers(1, 4))):
            # the copies, made at the wave's start: what the sender carries, and its own current part
            copies = {j: {**carry[tgt[j]], int(tgt[j]): int(epoch[tgt[j]])} if tgt[j] >= 0 else {} for j in wave}
            h.start_wave(wave)
            hc.start_wave(wave)
            w_obs = obs[wave]
            order = np.argsort(w_obs, kind="stable")
            rank = np.empty(wave.size, dtype=int)
            rank[order] = np.arange(wave.size) - np.searchsorted(w_obs[order], w_obs[order])
            for k in range(rank.max(initial=-1) + 1):  # rounds: no observer twice
                g = wave[rank == k]
                want_shared = np.array([copies[j].get(int(obs[j]), -1) == epoch[obs[j]] for j in g])
                want_held = np.array([tgt[j] >= 0 and carry[obs[j]].get(int(tgt[j]), -1) == copies[j][int(tgt[j])]
                                      for j in g])  # fmt: skip
                moved_in_wave = np.array([tgt[j] >= 0 and epoch[tgt[j]] != copies[j][int(tgt[j])] for j in g])
                yield (h.holds(g), hc.holds(g), h.holding(g), hc.holding(g)), (want_shared, want_held, moved_in_wave)
                accept = rng.random(g.size) < 0.8
                for j, a, shared in zip(g, accept, want_shared, strict=True):
                    if a:
                        i = obs[j]
                        epoch[i] += shared
                        for b, e in copies[j].items():
                            carry[i][b] = max(carry[i].get(b, -1), e)
                assert h.fused(g, accept, want_shared) == np.count_nonzero(accept & want_shared)
                assert hc.fused(g, accept, want_shared) == np.count_nonzero(accept & want_shared)
                assert_array_equal(hc.stamps, h.stamps)
                assert_array_equal(hc.last_move, h.last_move)


def test_holdings_agree_with_explicit_epoch_bookkeeping():
    """With a slot per agent (11 agents): the rule for the observer's own part is exact; for the neighbour's
    part Holdings may answer "carried" where the reference does not, only for a target that moved within the
    wave. The compiled kernels run alongside the numpy path: the same answers and the same stamps after every
    round."""
    moves = 0
    for (holds, holds_c, held, held_c), (want_shared, want_held, moved_in_wave) in _epoch_reference_run(11, None, 4):
        assert_array_equal(holds, want_shared)
        assert_array_equal(holds_c, want_shared)
        assert_array_equal(held_c, held)
        assert (held >= want_held).all()
        assert_array_equal(held[~moved_in_wave], want_held[~moved_in_wave])
        moves += np.count_nonzero(want_shared)
    assert moves > 50


def test_holdings_with_shared_slots_err_only_towards_carried():
    """40 agents in 7 slots (agents b, b + 7, ... share one): every answer the reference gives "carried" is
    "carried" (never a missed cycle, so never overconfident); collisions do happen (on this dense random graph,
    seed 6: 1,488 of 4,714 own-part answers are extra "carried"; the bound is that plus 10%)."""
    extra = total = 0
    for (holds, holds_c, held, held_c), (want_shared, want_held, _) in _epoch_reference_run(40, 7, 6, steps=120):
        assert_array_equal(holds_c, holds)
        assert_array_equal(held_c, held)
        assert (holds >= want_shared).all() and (held >= want_held).all()
        extra += np.count_nonzero(holds & ~want_shared)
        total += holds.size
    assert 0 < extra < 1.1 * 1488 and total == 4714, (extra, total)


# --- the two fusion paths, and graphs without cycles --------------------------------------------------------


def _mutual_paper10_steps(steps: int, seed: int):
    """paper10 (the test scene of tests/test_estimator_filters.py) with every follower pair measured both ways."""
    from tests.test_estimator_filters import PAPER, Scene, simulate

    measures = {o: list(ts) for o, ts in PAPER.measures.items()}
    for o, ts in PAPER.measures.items():
        for t in ts:
            if t in PAPER.followers:
                measures[t] = sorted(set(measures.get(t, [])) | {o})
    scene = Scene(PAPER.positions, PAPER.followers, measures)
    return scene, simulate(scene, steps, seed=seed)


def _paper_filter(scene, compiled: bool) -> SplitCIFollowers:
    from tests.test_estimator_filters import LEADERS, NOISE

    return SplitCIFollowers("decentralized", n_agents=scene.n, leader_index=LEADERS, follower_index=scene.followers,
                            dt=DT, noise=NOISE, compiled=compiled)  # fmt: skip


def test_the_compiled_fusion_equals_the_numpy_reference_on_a_cyclic_graph():
    """As tests/test_split_ci.py's comparison, on a graph where the independent parts move (measured: x to
    8.7e-15 m, P_i and P_d to 8e-16 and 2.3e-15 of their largest entry; the same ω, the same 210 moves and the
    same bits; the bounds are ten times that)."""
    scene, steps = _mutual_paper10_steps(60, seed=5)
    a, b = _paper_filter(scene, True), _paper_filter(scene, False)
    for f in (a, b):
        f.reset(InitialState(steps[0].r, steps[0].v), np.random.default_rng(3))
    for step in steps:
        for f in (a, b):
            f.update(step.measurements)
            f.predict(Motion(step.u, DT))
        assert_allclose(a.x, b.x, rtol=0, atol=1e-13)
        assert_allclose(a.P_i, b.P_i, rtol=0, atol=3e-14 * np.abs(b.P_i).max())
        assert_allclose(a.P_d, b.P_d, rtol=0, atol=3e-14 * np.abs(b.P_d).max())
    assert a.moved == b.moved > 0 and (a.used, a.gated) == (b.used, b.gated)
    assert_array_equal(a.holdings.stamps, b.holdings.stamps)
    assert_array_equal(np.concatenate(a.omega), np.concatenate(b.omega))


def test_paper10s_acyclic_graph_moves_nothing():
    from tests.test_estimator_filters import PAPER, simulate

    steps = simulate(PAPER, 60, seed=5)
    f = _paper_filter(PAPER, True)
    f.reset(InitialState(steps[0].r, steps[0].v), np.random.default_rng(3))
    for step in steps:
        f.update(step.measurements)
        f.predict(Motion(step.u, DT))
    assert f.moved == 0 and f.used + f.gated == 60 * 9 and f.holdings.stamps.any()


# --- Monte Carlo ---------------------------------------------------------------------------------------------

MC_RUNS = 30
NEES_BOUND = float(chi2.ppf(0.95, 2))  # 5.99: a consistent filter's 2-D position NEES lies above it 5% of the time
CONFIDENCE = 0.99


def _with_mutual_pairs(scenario):
    """Every follower that measures a follower is measured by it too (leaders localise by GPS only)."""
    import sim

    roles = {a.id: a.role for a in scenario.agents}
    measures = {a.id: set(a.measures) for a in scenario.agents}
    for a in scenario.agents:
        for t in a.measures:
            if roles[t] == "follower":
                measures[t].add(a.id)
    agents = tuple(dataclasses.replace(a, measures=tuple(sorted(measures[a.id]))) if a.role == "follower" else a
                   for a in scenario.agents)  # fmt: skip
    return sim.revise(scenario, agents=agents)


def _fractions_above(scenario, seeds) -> np.ndarray:
    """(runs, followers) fraction of each run's steps at which the follower's position NEES is above the bound."""
    from estimator.consistency import nees
    from sim.compose import RunOptions, Setup, resolve
    from sim.episode import run_episode

    setup = Setup.from_scenario(scenario)  # the leaders' plan, solved once
    rows = np.array([k for k, a in enumerate(scenario.agents) if a.role == "follower"])
    out = []
    for seed in seeds:
        result = run_episode(resolve(setup, RunOptions(seed=seed, estimator="decentralized")))
        q = nees(result.r_hat[:, rows] - result.r[:, rows], result.P[:, rows])
        out.append((q > NEES_BOUND).mean(axis=0))
    return np.array(out)


def _limit(per_run: np.ndarray) -> np.ndarray:
    """Per follower: 5% plus a one-sided 99% margin on the mean of the per-run fractions.

    The steps of one run are strongly correlated (the error persists for many steps), so they are not
    independent trials; the runs are. Each run's fraction p_r is one sample, and the mean of R of them has
    the standard error s / sqrt(R), s their sample standard deviation (which includes the clumping of the
    steps). A filter at exactly 5% passes with probability 99% per follower when
    ``mean(p_r) <= 0.05 + t_{0.99, R-1} s / sqrt(R)`` (Student's t: s is estimated from the R runs).
    """
    R, _ = per_run.shape
    s = per_run.std(axis=0, ddof=1)
    return 0.05 + student_t.ppf(CONFIDENCE, R - 1) * s / np.sqrt(R)


@pytest.mark.slow
def test_every_follower_is_at_most_5_percent_above_the_bound_on_mutual_graphs(tmp_path):
    """30 seeded runs each (seeds 0-29) of paper10 with every follower pair mutual, and of a 20-follower
    generated lattice whose 4-m sensing range makes all of its 82 follower pairs mutual.

    Measured, these 30 runs: paper10 5.07%, 4.90%, 5.03% for followers 4, 5, 6 (the ones that measure a
    leader; limits 5.82%, 5.74%, 5.66%), at most 0.3% for the others; the lattice at most 4.62% (follower 21,
    limit 5.65%). Before the fix paper10's follower 4 was at 5.98% (limit 5.88%) and the test failed; the
    lattice was at most 3.6% (the fix moves its filters closer to their true covariance: the linearized
    dominance of tests above fell from 1.055 to 1.024 there, still >= 1). About 20 s (50 s on a busy machine).
    """
    import sim
    from sim.scenario.generate import GenerateOptions, write_generated

    path = tmp_path / "g20.toml"
    write_generated(path, GenerateOptions(followers=20, sensing_range=4.0))
    seeds = range(MC_RUNS)
    for name, scenario in (("paper10 mutual", _with_mutual_pairs(sim.load(PAPER10))), ("g20", sim.load(path))):
        per_run = _fractions_above(scenario, seeds)
        fraction, limit = per_run.mean(axis=0), _limit(per_run)
        assert (fraction <= limit).all(), (name, fraction.round(4).tolist(), limit.round(4).tolist())
