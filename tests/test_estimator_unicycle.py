"""Unicycle cooperative localization: odometry integration, compounding, the four filter kinds.

Everything here is synthetic and seeded; the MRCLAM replay is tested in ``test_mrclam.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from numpy.testing import assert_allclose
from scipy.stats import chi2

from estimator import models
from estimator.consistency import average_bounds, nees
from estimator.covariance import drop_blocks_conservatively
from estimator.unicycle.ekf import (
    KINDS,
    UnicycleCL,
    compound,
    compound_jacobians,
    odometry_increments,
)

EPS = 1e-6


def random_poses(rng: np.random.Generator, m: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-5, 5, (m, 2)), rng.uniform(-np.pi, np.pi, m)])


def odometry_stream(rng: np.random.Generator, k: int = 300):
    """Irregular time stamps (10 ms with gaps up to 0.5 s), commands like the MRCLAM robots'."""
    dt = np.where(rng.random(k) < 0.02, rng.uniform(0.1, 0.5, k), 0.01)
    t = np.cumsum(dt)
    v = np.clip(rng.normal(0.06, 0.03, k), 0, None)
    w = rng.normal(0, 0.4, k)
    v[rng.random(k) < 0.1] = 0.0
    return t, v, w


# ----------------------------------------------------------------------------------------------------------
# compounding


def test_compound_moves_in_the_body_frame_and_wraps():
    x = np.array([[1.0, 2.0, np.pi / 2]])
    out = compound(x, [[1.0, 0.5, np.pi]])
    # forward is +y in the world, left is -x
    assert_allclose(out, [[0.5, 3.0, -np.pi / 2]], atol=1e-12)


def test_compound_jacobians_match_finite_differences():
    rng = np.random.default_rng(1)
    x, d = random_poses(rng, 6), np.column_stack([rng.normal(0, 1, (6, 2)), rng.normal(0, 0.5, 6)])
    F, G = compound_jacobians(x, d)
    for col in range(3):
        step = np.zeros_like(x)
        step[:, col] = EPS
        diff = compound(x + step, d) - compound(x - step, d)
        diff[:, 2] = models.wrap_angle(diff[:, 2])
        assert_allclose(F[:, :, col], diff / (2 * EPS), atol=1e-6)
        diff = compound(x, d + step) - compound(x, d - step)
        diff[:, 2] = models.wrap_angle(diff[:, 2])
        assert_allclose(G[:, :, col], diff / (2 * EPS), atol=1e-6)


# ----------------------------------------------------------------------------------------------------------
# odometry integration


def reference_integration(t, v, w, qv, qw, t_a, t_b, substeps=200):
    """Pose increment and EKF-propagated covariance from t_a to t_b by many small unicycle steps.

    Each command piece is cut into ``substeps`` Euler steps; each step adds its own noise through the input
    Jacobian (``estimator.models``) and propagates the accumulated covariance through the state Jacobian.
    """
    edges = np.unique(np.concatenate([[t_a, t_b], t[(t > t_a) & (t < t_b)]]))
    x = np.zeros((1, 3))
    P = np.zeros((3, 3))
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        k = np.searchsorted(t, lo, side="right") - 1
        u = np.zeros((1, 2)) if k < 0 else np.array([[v[k], w[k]]])
        q = (0.0, 0.0) if k < 0 else (qv[k], qw[k])
        h = (hi - lo) / substeps
        for _ in range(substeps):
            F, G = models.unicycle_jacobians(x, u, h)
            # white noise of density q over h: the input's variance over the step is q / h
            P = F[0] @ P @ F[0].T + G[0] @ np.diag([q[0] / h, q[1] / h]) @ G[0].T
            x = models.unicycle_step(x, u, h)
    return x[0], P


def test_odometry_increments_equal_many_small_ekf_steps():
    rng = np.random.default_rng(2)
    t, v, w = odometry_stream(rng, 120)
    qv, qw = 1e-3 * v, 4e-3 * np.abs(w) + 1e-4
    query = np.array([t[0] - 0.3, t[3] + 0.004, t[40] - 0.002, t[41] + 0.001, t[-1] + 0.2])
    delta, cov = odometry_increments(t, v, w, qv, qw, query)
    for e in range(query.size - 1):
        x_ref, P_ref = reference_integration(t, v, w, qv, qw, query[e], query[e + 1])
        assert_allclose(delta[e], x_ref, atol=2e-5)
        # The covariance is exact for the pieces; the reference's Euler steps differ at O(1/substeps).
        assert_allclose(cov[e], P_ref, rtol=0.02, atol=1e-9)


def test_odometry_increments_compose_exactly():
    """Integrating a→b in one step equals a→m then m→b (pose compounding and covariance propagation)."""
    rng = np.random.default_rng(3)
    t, v, w = odometry_stream(rng)
    qv, qw = 2e-3 * v, 1e-2 * np.abs(w)
    a, m, b = t[10] + 0.003, t[150] + 0.006, t[280] + 0.001
    (d_ab,), (c_ab,) = odometry_increments(t, v, w, qv, qw, [a, b])
    (d_am, d_mb), (c_am, c_mb) = odometry_increments(t, v, w, qv, qw, [a, m, b])
    origin = np.zeros((1, 3))
    assert_allclose(compound(compound(origin, d_am[None]), d_mb[None])[0], d_ab, atol=1e-9)
    F, G = compound_jacobians(d_am[None], d_mb[None])
    assert_allclose(F[0] @ c_am @ F[0].T + G[0] @ c_mb @ G[0].T, c_ab, rtol=1e-7, atol=1e-13)


def test_odometry_increments_straight_and_standing():
    t = np.array([0.0, 1.0, 2.0])
    v, w = np.array([0.1, 0.0, 0.0]), np.zeros(3)
    qv, qw = np.array([0.01, 0.0, 0.0]), np.array([0.02, 0.0, 0.0])
    delta, cov = odometry_increments(t, v, w, qv, qw, [-1.0, 0.0, 1.0, 2.0, 3.0])
    assert_allclose(delta, [[0, 0, 0], [0.1, 0, 0], [0, 0, 0], [0, 0, 0]], atol=1e-15)
    # Moving 1 s straight: distance variance q_v, heading variance q_ω, and the heading noise spread
    # sideways over the rest of the piece (∫ q_ω (x_b - x)² dx / v = q_ω v² / 3 over 1 s).
    assert_allclose(np.diag(cov[1]), [0.01, 0.02 * 0.1**2 / 3, 0.02], rtol=1e-9)
    assert_allclose(cov[[0, 2, 3]], 0.0, atol=1e-18)


def test_odometry_increments_reject_bad_input():
    t, v = np.array([0.0, 1.0]), np.array([0.1, 0.1])
    with pytest.raises(ValueError, match="nondecreasing"):
        odometry_increments(t[::-1], v, v, v, v, [0.0, 1.0])
    with pytest.raises(ValueError, match="equal shapes"):
        odometry_increments(t, v[:1], v, v, v, [0.0, 1.0])
    with pytest.raises(ValueError, match=">= 0"):
        odometry_increments(t, v, v, -v, v, [0.0, 1.0])
    with pytest.raises(ValueError, match="query"):
        odometry_increments(t, v, v, v, v, [1.0, 0.0])


# ----------------------------------------------------------------------------------------------------------
# the filter

LANDMARKS = np.array([[3.0, 0.0], [0.0, 3.0], [-3.0, -1.0]])
R_RB = np.diag([0.05**2, 0.01**2])


def make(kind: str, n: int = 3, **kwargs) -> UnicycleCL:
    kwargs.setdefault("gate_probability", 0.999)
    f = UnicycleCL(kind, n_robots=n, landmarks=LANDMARKS, **kwargs)
    rng = np.random.default_rng(7)
    x0 = random_poses(rng, n) * [0.3, 0.3, 1.0]
    A = rng.normal(size=(3 * n, 3 * n))
    f.reset(x0, np.diag([0.04, 0.04, 0.01]))
    if kind == "joint":  # a correlated prior, to exercise the cross-covariances
        f.P = f.P + 1e-3 * (A @ A.T)
    return f


def test_unknown_kind_and_bad_shapes_are_errors():
    with pytest.raises(ValueError, match="valid kinds: joint, joint_sparse, naive, odometry"):
        UnicycleCL("ukf", n_robots=2, gate_probability=None)
    f = make("joint")
    with pytest.raises(ValueError, match="x0: expected shape"):
        f.reset(np.zeros((2, 3)), np.eye(3))
    with pytest.raises(ValueError, match="cannot measure itself"):
        f.update([0], [0], [[1.0, 0.0]], R_RB)
    with pytest.raises(ValueError, match="target rows"):
        f.update([0], [6], [[1.0, 0.0]], R_RB)
    with pytest.raises(ValueError, match="delta"):
        f.predict_increment(np.zeros((2, 3)), np.zeros((2, 3, 3)))
    with pytest.raises(RuntimeError, match="reset"):
        UnicycleCL("joint", n_robots=2, gate_probability=None).update([0], [1], [[1.0, 0.0]], R_RB)


def test_joint_range_bearing_update_equals_filterpy():
    """One robot-to-robot measurement: the stacked update is filterpy's EKF update (Joseph form)."""
    f = make("joint")
    x, P = f.x.copy(), f.P.copy()
    z = np.array([[1.3, 0.2]])
    f.update([0], [2], z, R_RB)
    X = x.reshape(3, 3)
    h = models.range_bearing(X[:1], X[2:3, :2])[0]
    H_a, H_b = models.range_bearing_jacobians(X[:1], X[2:3, :2])
    H = np.zeros((2, 9))
    H[:, 0:3], H[:, 6:8] = H_a[0], H_b[0]
    ekf = ExtendedKalmanFilter(dim_x=9, dim_z=2)
    ekf.x, ekf.P = x.copy(), P.copy()
    ekf.update(z[0], HJacobian=lambda *_: H, Hx=lambda *_: h, R=R_RB, residual=models.range_azimuth_residual)
    ekf.x[2::3] = models.wrap_angle(ekf.x[2::3])
    assert_allclose(f.x, ekf.x, atol=1e-12)
    assert_allclose(f.P, ekf.P, atol=1e-12)
    assert f.used == 1 and f.gated == 0


def test_gps_update_is_the_linear_kalman_update():
    f = make("joint")
    x, P = f.x.copy(), f.P.copy()
    z, R = np.array([[0.4, -0.2]]), 0.01 * np.eye(2)
    f.update_position([1], z, R)
    H = np.zeros((2, 9))
    H[:, 3:5] = np.eye(2)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    x_ref = x + K @ (z[0] - H @ x)
    x_ref[2::3] = models.wrap_angle(x_ref[2::3])
    assert_allclose(f.x, x_ref, atol=1e-12)
    assert_allclose(f.P, (np.eye(9) - K @ H) @ P, atol=1e-12)


def test_gate_rejects_a_gross_outlier_and_counts_it():
    f = make("joint")
    X = f.poses
    z = models.range_bearing(X[[0, 0]], LANDMARKS[[0, 1]])
    z[1, 0] += 3.0  # a 3 m range error
    accepted = f.update([0, 0], [3, 4], z, R_RB)
    assert accepted.tolist() == [True, False]
    assert (f.used, f.gated) == (1, 1)
    assert f.nis[-1][1] > chi2.ppf(0.999, 2)


def test_naive_updates_only_the_observer_and_stays_block_diagonal():
    f = make("naive")
    x = f.x.copy()
    X = f.poses
    z = models.range_bearing(X[:1], X[1:2, :2]) + [0.05, 0.01]
    assert f.update([0], [1], z, R_RB).all()
    assert not np.allclose(f.x[:3], x[:3])
    assert_allclose(f.x[3:], x[3:])
    assert_allclose(f.P, f.P * np.kron(np.eye(3), np.ones((3, 3))))


def test_odometry_kind_ignores_measurements():
    f = make("odometry")
    x, P = f.x.copy(), f.P.copy()
    assert not f.update([0], [3], [[1.0, 0.0]], R_RB).any()
    assert not f.update_position([0], [[0.0, 0.0]], np.eye(2)).any()
    assert_allclose(f.x, x)
    assert_allclose(f.P, P)
    assert (f.used, f.gated) == (0, 0)


def test_3x3_block_truncation_is_an_upper_bound_with_zero_dropped_blocks():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(12, 12))
    P = A @ A.T + 0.1 * np.eye(12)
    first, second = np.array([0, 1, 0]), np.array([2, 3, 3])
    out = drop_blocks_conservatively(P, first, second, 3)
    blocks = out.reshape(4, 3, 4, 3)
    for i, j in zip(first, second, strict=True):
        assert_allclose(blocks[i, :, j, :], 0.0)
    assert_allclose(blocks[0, :, 1, :], P.reshape(4, 3, 4, 3)[0, :, 1, :])  # kept
    assert np.linalg.eigvalsh(out - P).min() > -1e-10


def test_decentralized_with_every_neighbour_equals_joint():
    everyone = {0: [1, 2], 1: [2]}
    a, b = make("joint"), make("joint_sparse", neighbors=everyone)
    b.x, b.P = a.x.copy(), a.P.copy()
    X = a.poses
    z = models.range_bearing(X[[0, 1]], np.stack([X[2, :2], LANDMARKS[0]])) + [0.05, 0.01]
    for f in (a, b):
        assert f.update([0, 1], [2, 3], z, R_RB).all()
    assert_allclose(a.x, b.x)
    assert_allclose(a.P, b.P)


def test_decentralized_keeps_only_neighbour_blocks_and_bounds_the_joint_covariance():
    """With the same gains, the decentralized P bounds the joint one: same prior, same measurement."""
    a, b = make("joint"), make("joint_sparse", neighbors={0: [1]})
    a.P = b.P.copy()  # an uncorrelated prior, which both kinds hold exactly
    a.x = b.x.copy()
    X = a.poses
    z = models.range_bearing(X[:1], X[2:3, :2]) + [0.05, 0.01]
    for f in (a, b):
        assert f.update([0], [2], z, R_RB).all()  # correlates 0 and 2, which are not neighbours
    blocks = b.P.reshape(3, 3, 3, 3)
    assert_allclose(blocks[0, :, 2, :], 0.0)
    assert_allclose(blocks[1, :, 2, :], 0.0)
    assert np.linalg.eigvalsh(b.P - a.P).min() > -1e-12
    assert np.linalg.eigvalsh(b.P).min() > 0


def simulate_team(kind: str, seed: int, steps: int = 400, dt: float = 0.1) -> np.ndarray:
    """Three robots driving arcs, odometry with white noise as modelled; robot 0 sees landmarks and robot 1,
    robot 1 sees robot 2. Returns the NEES (steps, 3) of each robot's position."""
    rng = np.random.default_rng(seed)
    n, qv, qw = 3, 1e-3, 2e-3  # [m²/s], [rad²/s]
    # Circles of radii 1.5, 1.7 and 0.7 m, at least 3 m from each other and from every landmark: the
    # linearization stays good, so the test checks the filter, not the EKF's known failure at short range.
    x_true = np.array([[0.0, 0.0, 0.0], [5.0, 1.0, 1.0], [-1.0, 5.0, 2.0]])
    landmarks = np.array([[6.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    f = UnicycleCL(kind, n_robots=n, landmarks=landmarks, gate_probability=None, neighbors={0: [1], 1: [2]})
    P0 = np.diag([0.01, 0.01, 0.0025])
    f.reset(x_true + rng.multivariate_normal(np.zeros(3), P0, n), P0)
    out = np.empty((steps, n))
    R = np.diag([0.03**2, 0.01**2])
    for k in range(steps):
        u = np.array([[0.3, 0.2], [0.25, -0.15], [0.2, 0.3]])
        u_meas = u + rng.normal(0, 1, (n, 2)) * np.sqrt([qv / dt, qw / dt])
        x_true = models.unicycle_step(x_true, u, dt)
        delta = models.unicycle_step(np.zeros((n, 3)), u_meas, dt)  # one Euler step from the origin
        _, G = models.unicycle_jacobians(np.zeros((n, 3)), u_meas, dt)
        cov = (G * np.array([qv / dt, qw / dt])) @ np.swapaxes(G, 1, 2)
        f.predict_increment(delta, cov)
        obs, tgt = np.array([0, 0, 1]), np.array([3 + k % 3, 1, 2])
        p_t = np.concatenate([landmarks[[k % 3]], x_true[[1, 2], :2]])
        z = models.range_bearing(x_true[obs], p_t) + rng.normal(0, 1, (3, 2)) * np.sqrt(np.diag(R))
        f.update(obs, tgt, z, R)
        err = f.poses[:, :2] - x_true[:, :2]
        out[k] = nees(err, f.position_covariances())
    return out


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["joint", "joint_sparse", "naive"])
def test_nees_on_a_simulated_team(kind):
    """20 seeded runs of a model-exact simulation. Each run's time-averaged NEES is one sample, so the 95%
    chi-square interval of 20 runs is wide (time averaging only narrows the spread): the joint filter must
    lie in it (measured: 2.05, 2.04, 2.12), the conservative decentralized one must not lie above it
    (1.7, 2.3, 1.8), and naive, the negative control, must lie far above it for the robot that measures
    another robot over and over (measured: 184, 36, and 2.1 for the robot that measures nobody)."""
    runs = 20
    per_run = np.array([simulate_team(kind, seed).mean(axis=0) for seed in range(runs)])  # (runs, 3)
    low, high = average_bounds(runs, dof=2)
    anees = per_run.mean(axis=0)
    if kind == "joint":
        assert np.all((anees > low) & (anees < high)), anees
    elif kind == "joint_sparse":
        assert np.all(anees < high), anees
    else:
        assert anees[0] > 10 * high and anees[1] > 3 * high, anees


def test_kinds_are_the_documented_ones():
    assert KINDS == ("joint", "joint_sparse", "naive", "odometry")
