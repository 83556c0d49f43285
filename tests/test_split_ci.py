"""Decentralized cooperative localization (estimator/split_ci_common.py, estimator/*/split_ci.py): locality, the
fusion against closed forms, and consistency.

Locality is the point of these filters: an agent's update may use only its own prior, its own measurements
and what its measured neighbours broadcast, so perturbing one measurement must leave every other agent's
update bit-identical.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from estimator.base import InitialState, Motion
from estimator.double_integrator.split_ci import SplitCIFollowers
from estimator.measurements import Measurements, RangeAzimuth
from estimator.split_ci_common import KINDS, OMEGAS, fuse
from estimator.unicycle.split_ci import SplitCIUnicycle
from tests.test_estimator_filters import DT, LEADERS, NOISE, PAPER, simulate


def followers(kind: str, compass_std: float = 0.0, gps_std: float = 0.0) -> SplitCIFollowers:
    return SplitCIFollowers(
        kind, n_agents=PAPER.n, leader_index=LEADERS, follower_index=PAPER.followers, dt=DT,
        noise=replace(NOISE, gps_std=gps_std, compass_std=compass_std),
    )  # fmt: skip


def warmed(kind: str, steps, k: int, **kw) -> SplitCIFollowers:
    f = followers(kind, **kw)
    f.reset(InitialState(steps[0].r, steps[0].v), np.random.default_rng(3))
    for step in steps[:k]:
        f.update(step.measurements)
        f.predict(Motion(step.u, DT))
    return f


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("compass_std", [0.0, 0.01])
def test_perturbing_one_measurement_changes_only_its_observer(kind, compass_std):
    steps = simulate(PAPER, 40, seed=2)
    step = steps[30]
    rel = step.measurements.relative
    m = int(np.flatnonzero((rel.observer == 9) & (rel.target == 7))[0])  # 10 measures 8 (rows 9 and 7)
    z = rel.z.copy()
    z[m] += [0.02, 0.003]
    perturbed = Measurements(step.measurements.gps_r, RangeAzimuth(rel.observer, rel.target, z))
    a, b = warmed(kind, steps, 30, compass_std=compass_std), warmed(kind, steps, 30, compass_std=compass_std)
    a.update(step.measurements)
    b.update(perturbed)
    changed = np.flatnonzero(np.any(a.x != b.x, axis=1) | np.any(a.P_i != b.P_i, axis=(1, 2)))
    assert np.asarray(PAPER.followers)[changed].tolist() == [9]  # agent 10 only: the rows of everyone else are equal
    for name in ("x", "P_i", "P_d"):
        other = np.arange(len(PAPER.followers)) != 6
        assert_array_equal(getattr(a, name)[other], getattr(b, name)[other])


def test_an_agent_measuring_nobody_keeps_its_prediction():
    steps = simulate(PAPER, 5, seed=4)
    f = warmed("decentralized", steps, 4)
    before = f.x.copy(), f.P_i.copy(), f.P_d.copy()
    rel = steps[4].measurements.relative
    only_10 = rel.observer == 9
    f.update(
        Measurements(
            steps[4].measurements.gps_r, RangeAzimuth(rel.observer[only_10], rel.target[only_10], rel.z[only_10])
        )
    )
    assert_array_equal(f.x[:6], before[0][:6]) and assert_array_equal(f.P_i[:6], before[1][:6])


def test_the_fusion_is_a_kalman_update_when_nothing_is_dependent():
    """P_d = 0 and R_d = 0: split CI is the Kalman filter, written out here."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(5, 4))
    A = rng.normal(size=(5, 4, 4))
    P = A @ np.swapaxes(A, 1, 2) + np.eye(4)
    H = rng.normal(size=(5, 2, 4))
    y = rng.normal(size=(5, 2))
    R = 0.1 * np.eye(2) + np.zeros((5, 2, 2))
    xs, P_i, P_d, omega = fuse(x, P, 0 * P, H, y, R, 0 * R, R)
    for m in range(5):
        S = H[m] @ P[m] @ H[m].T + R[m]
        K = P[m] @ H[m].T @ np.linalg.inv(S)
        assert_allclose(xs[m], x[m] + K @ y[m], rtol=1e-12)
        assert_allclose(P_i[m], (np.eye(4) - K @ H[m]) @ P[m], rtol=1e-10, atol=1e-12)
    assert_allclose(P_d, 0.0, atol=1e-12)


def test_the_fusion_bounds_every_correlation_of_the_dependent_parts():
    """Covariance intersection's promise: for any correlation between the two dependent parts, the fused
    covariance bounds the actual error covariance (checked exactly, with the actual gain)."""
    rng = np.random.default_rng(2)
    for _ in range(200):
        n = 2
        Ai, Ad = rng.normal(size=(n, n)), rng.normal(size=(n, n))
        P_i, P_d = Ai @ Ai.T + 0.1 * np.eye(n), Ad @ Ad.T
        Bi, Bd = rng.normal(size=(2, 2)), rng.normal(size=(2, 2))
        R_i, R_d = Bi @ Bi.T + 0.1 * np.eye(2), Bd @ Bd.T
        H = np.eye(2)
        _, Pi_post, Pd_post, omega = fuse(np.zeros((1, n)), P_i[None], P_d[None], H[None], np.zeros((1, 2)),
                                          R_i[None], R_d[None], R_i[None])  # fmt: skip
        # the worst correlation: the prior's and the measurement's dependent errors, C = L_p V L_mᵀ for any
        # orthogonal V (|C| as large as the two parts allow); the gain of the chosen ω
        P1 = P_d / omega[0] + P_i
        R1 = R_d / (1 - omega[0]) + R_i if omega[0] < 1 else R_i + R_d
        K = P1 @ H.T @ np.linalg.inv(H @ P1 @ H.T + R1)
        Lp, Lm = np.linalg.cholesky(P_d + 1e-12 * np.eye(n)), np.linalg.cholesky(R_d + 1e-12 * np.eye(2))
        for angle in np.linspace(0, 2 * np.pi, 9):
            for flip in (1.0, -1.0):
                V = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]) @ np.diag([1, flip])
                C = Lp @ V @ Lm.T  # cov(prior dependent error, measurement dependent error)
                I_KH = np.eye(n) - K @ H
                actual = I_KH @ (P_i + P_d) @ I_KH.T + K @ (R_i + R_d) @ K.T + I_KH @ C @ (-K.T) + (-K) @ C.T @ I_KH.T
                assert np.linalg.eigvalsh(Pi_post[0] + Pd_post[0] - actual).min() > -1e-9


def test_omega_is_chosen_on_its_grid_and_exact_updates_are_marked():
    steps = simulate(PAPER, 30, seed=5)
    f = warmed("decentralized", steps, 30)
    omega = np.concatenate(f.omega)
    inside = (omega > 0) & (omega < 1)
    assert np.isin(omega[inside], OMEGAS).all()
    assert 0 < inside.mean() < 1  # some fusions are exact (anchors), others intersect


@pytest.mark.parametrize("kind", KINDS)
def test_the_unicycle_version_is_local_too(kind):
    rng = np.random.default_rng(6)
    landmarks = np.array([[3.0, 0.0], [0.0, 3.0]])
    f = SplitCIUnicycle(kind, n_robots=4, landmarks=landmarks, landmark_cov=np.zeros((2, 2, 2)), gate_probability=None)
    x0 = rng.normal(size=(4, 3))
    f.reset(x0, np.diag([0.04, 0.04, 0.01]))
    f.update([0, 1], [4, 5], [[3.0, 0.1], [3.0, -0.2]], np.diag([0.01, 0.001]))  # landmarks: anchors
    g = SplitCIUnicycle(kind, n_robots=4, landmarks=landmarks, landmark_cov=np.zeros((2, 2, 2)), gate_probability=None)
    g.reset(x0, np.diag([0.04, 0.04, 0.01]))
    g.update([0, 1], [4, 5], [[3.0, 0.1], [3.0, -0.2]], np.diag([0.01, 0.001]))
    z = np.array([[1.5, 0.3], [2.0, -1.0], [1.0, 2.0]])
    f.update([2, 3, 2], [0, 1, 3], z, np.diag([0.01, 0.001]))
    z[0] += [0.05, 0.01]  # robot 2's measurement of robot 0: nobody fuses robot 2 this time
    g.update([2, 3, 2], [0, 1, 3], z, np.diag([0.01, 0.001]))
    assert_array_equal(f.X[[0, 1, 3]], g.X[[0, 1, 3]]) and not np.array_equal(f.X[2], g.X[2])
    assert_array_equal(f.P_d[[0, 1, 3]], g.P_d[[0, 1, 3]])


def test_a_target_broadcasts_after_fusing_its_own_measurements():
    """Robot 2 measures robot 3, which measures robot 1: robot 2 fuses robot 3's estimate of this time."""
    landmarks = np.zeros((0, 2))
    x0 = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 3.0, 0.0], [2.0, 2.0, 0.5]])
    out = []
    for z31 in ([2.83, -1.3], [2.90, -1.3]):
        f = SplitCIUnicycle("decentralized", n_robots=4, landmarks=landmarks, gate_probability=None)
        f.reset(x0, np.diag([0.04, 0.04, 0.01]))
        f.update([2, 3], [3, 1], [[2.24, -0.46], z31], np.diag([0.01, 0.001]))
        out.append(f.X.copy())
    assert_array_equal(out[0][[0, 1]], out[1][[0, 1]])
    assert not np.array_equal(out[0][2], out[1][2]) and not np.array_equal(out[0][3], out[1][3])


@pytest.mark.parametrize("ci", [False, True])
def test_omega_minimises_the_posterior_determinant_over_the_grid(ci):
    """The closed-form score picks the grid point a brute-force search over full posteriors picks."""
    from estimator.split_ci_common import _best_omega

    rng = np.random.default_rng(8)
    M, n = 50, 4
    A, B = rng.normal(size=(M, n, n)), rng.normal(size=(M, n, n))
    P_i = np.zeros((M, n, n)) if ci else A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(n)
    P_d = B @ np.swapaxes(B, 1, 2) + 0.05 * np.eye(n)
    C, D = rng.normal(size=(M, 2, 2)), rng.normal(size=(M, 2, 2))
    R_i, R_d = C @ np.swapaxes(C, 1, 2) + 0.01 * np.eye(2), D @ np.swapaxes(D, 1, 2) + 0.01 * np.eye(2)
    H = rng.normal(size=(M, 2, n))
    best = _best_omega(P_i, P_d, H, R_i, R_d)
    for m in range(M):
        dets = []
        for w in OMEGAS:
            P1, R1 = P_d[m] / w + P_i[m], R_d[m] / (1 - w) + R_i[m]
            K = P1 @ H[m].T @ np.linalg.inv(H[m] @ P1 @ H[m].T + R1)
            I_KH = np.eye(n) - K @ H[m]
            dets.append(np.linalg.slogdet(I_KH @ P1 @ I_KH.T + K @ R1 @ K.T)[1])
        assert best[m] == int(np.argmin(dets)), m


def test_a_batch_of_mixed_fusions_equals_each_fusion_alone_written_out():
    """Rows with nothing dependent in the prior, nothing dependent in the measurement, and both, fused in
    one batch: each row equals the split-CI update written out here for that row alone (ω from a brute-force
    search over full posteriors; P_i⁺, P_d⁺ from the Joseph form of each part)."""
    rng = np.random.default_rng(11)
    M, n = 9, 4
    A, B = rng.normal(size=(M, n, n)), rng.normal(size=(M, n, n))
    P_i, P_d = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(n), B @ np.swapaxes(B, 1, 2)
    C, D = rng.normal(size=(M, 2, 2)), rng.normal(size=(M, 2, 2))
    R_i, R_d = C @ np.swapaxes(C, 1, 2) + 0.01 * np.eye(2), D @ np.swapaxes(D, 1, 2)
    P_d[:3] = 0.0  # prior free of dependent errors: ω = 0
    R_d[3:6] = 0.0  # measurement free of them: ω = 1
    P_d[8, 2:, :] = P_d[8, :, 2:] = 0.0  # a singular dependent part
    H, y, x = rng.normal(size=(M, 2, n)), rng.normal(size=(M, 2)), rng.normal(size=(M, n))
    R_fresh = 0.5 * R_i
    xs, Pi_post, Pd_post, omega = fuse(x, P_i, P_d, H, y, R_i, R_d, R_fresh)
    for m in range(M):
        if m < 6:
            w, P1, R1 = (0.0 if m < 3 else 1.0), P_i[m] + P_d[m], R_i[m] + R_d[m]
        else:

            def posterior_logdet(w, m=m):
                P1, R1 = P_d[m] / w + P_i[m], R_d[m] / (1 - w) + R_i[m]
                S = H[m] @ P1 @ H[m].T + R1
                return np.linalg.slogdet(P1 - P1 @ H[m].T @ np.linalg.inv(S) @ H[m] @ P1)[1]

            w = OMEGAS[int(np.argmin([posterior_logdet(w) for w in OMEGAS]))]
            P1, R1 = P_d[m] / w + P_i[m], R_d[m] / (1 - w) + R_i[m]
        K = P1 @ H[m].T @ np.linalg.inv(H[m] @ P1 @ H[m].T + R1)
        I_KH = np.eye(n) - K @ H[m]
        Pi = I_KH @ P_i[m] @ I_KH.T + K @ R_fresh[m] @ K.T
        P = I_KH @ P1 @ I_KH.T + K @ R1 @ K.T
        assert omega[m] == w, m
        assert_allclose(xs[m], x[m] + K @ y[m], rtol=1e-10, atol=1e-12)
        assert_allclose(Pi_post[m], Pi, rtol=1e-9, atol=1e-12)
        assert_allclose(Pd_post[m], P - Pi, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("n", [3, 4])
def test_closed_form_determinants_and_the_pencil_match_lapack(n):
    """_det (entries first) and _det_pencil's polynomial against np.linalg.det at every grid point; the
    tolerance is 5x what the interpolation leaves (measured 2e-10 relative, at omega = 1/80), far below
    what one grid step changes."""
    from estimator.split_ci_common import U, _det, _det_pencil

    rng = np.random.default_rng(n)
    A = rng.standard_normal((200, n, n))
    np.testing.assert_allclose(_det(np.moveaxis(A, 0, -1)), np.linalg.det(A), rtol=1e-12, atol=1e-12)
    X, Y = rng.standard_normal((2, 200, n, n))
    P_i, P_d = X @ np.swapaxes(X, -1, -2) * 0.01, Y @ np.swapaxes(Y, -1, -2) * 0.02  # positive semidefinite
    P_i[:50] = 0.0  # plain CI: det(P_d / ω) = det P_d ω^-n
    direct = np.linalg.det(P_i[None] + U[:, None, None, None] * P_d[None])  # (G, M)
    np.testing.assert_allclose(_det_pencil(P_i, P_d), direct, rtol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("compass_std", [0.0, 0.01])
def test_the_compiled_fusion_equals_the_numpy_reference(kind, compass_std):
    """estimator/double_integrator/split_ci_kernel.py against SplitCIFollowers' numpy path (a second implementation
    of the same arithmetic), step by step over 60 steps of paper10 with gross outliers that the gate rejects: the
    same measurements used and gated, the same ω, states and covariances to rounding: measured here 9.7e-15 m on x
    and 3.1e-15 of each part's largest entry on P_i and P_d; the bounds are ten times that."""
    steps = simulate(PAPER, 60, seed=5)
    a, b = followers(kind, compass_std=compass_std), followers(kind, compass_std=compass_std)
    b.compiled = False
    for f in (a, b):
        f.reset(InitialState(steps[0].r, steps[0].v), np.random.default_rng(3))
    rng = np.random.default_rng(8)
    for k, step in enumerate(steps):
        rel = step.measurements.relative
        z = rel.z.copy()
        if k % 7 == 3:  # a gross range outlier the gate must reject on both paths
            z[rng.integers(len(z)), 0] += 5.0
        measured = Measurements(step.measurements.gps_r, RangeAzimuth(rel.observer, rel.target, z))
        for f in (a, b):
            f.update(measured)
            f.predict(Motion(step.u, DT))
        assert_allclose(a.x, b.x, rtol=0, atol=1e-13)
        assert_allclose(a.P_i, b.P_i, rtol=0, atol=3e-14 * np.abs(b.P_i).max())
        assert_allclose(a.P_d, b.P_d, rtol=0, atol=3e-14 * max(np.abs(b.P_d).max(), 1e-300))
    assert (a.used, a.gated) == (b.used, b.gated) and b.gated > 0
    assert_array_equal(np.concatenate(a.omega), np.concatenate(b.omega))
