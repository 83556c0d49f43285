"""The leaders' own GPS filters (estimator/leaders.py): against a Kalman filter written out here scalar by
scalar, the closed form of exact fixes, and consistency over many independent leaders."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.stats import chi2

from estimator.base import InitialState, Motion
from estimator.double_integrator.ekf import CooperativeEKF
from estimator.leaders import LeaderTracker
from estimator.measurements import Measurements
from estimator.noise import NoiseModel

DT, SIGMA_A = 0.1, 0.5  # [s], [m/s^2]


def tracker(n: int, gps_std: float, sp: float = 0.1, sv: float = 0.05) -> LeaderTracker:
    return LeaderTracker(
        n, process_accel_std=SIGMA_A, gps_std=gps_std, initial_position_std=sp, initial_velocity_std=sv
    )


def simulate(n: int, steps: int, gps_std: float, seed: int):
    """True double integrators with the paper's disturbance, their inputs and noisy fixes."""
    rng = np.random.default_rng(seed)
    r, v = rng.normal(0.0, 10.0, (n, 2)), np.zeros((n, 2))
    rs, vs, us, fixes, etas = [], [], [], [], []
    for k in range(steps):
        u = 0.3 * np.column_stack([np.sin(0.1 * k + np.arange(n)), np.cos(0.07 * k + np.arange(n))])
        eta = SIGMA_A * rng.standard_normal((n, 2))
        rs.append(r), vs.append(v), us.append(u), etas.append(eta)
        fixes.append(r + gps_std * rng.standard_normal((n, 2)))
        r, v = r + DT * v, v + DT * (u + eta)
    return np.array(rs), np.array(vs), np.array(us), np.array(fixes), np.array(etas)


def reference_kf(x0, P0, us, fixes, gps_std):
    """One axis of one leader at a time, every product written out: the textbook KF, ``update`` then ``predict``."""
    K_steps, n, _ = fixes.shape
    out = np.empty((K_steps, n, 2, 2))  # posterior [p, v] per leader and axis
    for i in range(n):
        for axis in range(2):
            p, vel = x0[0][i, axis], x0[1][i, axis]
            ppp, ppv, pvv = P0[0, 0], P0[0, 1], P0[1, 1]
            for k in range(K_steps):
                s = ppp + gps_std**2
                kp, kv = ppp / s, ppv / s
                innovation = fixes[k, i, axis] - p
                p, vel = p + kp * innovation, vel + kv * innovation
                ppp, ppv, pvv = (1 - kp) * ppp, (1 - kp) * ppv, pvv - kv * ppv  # (I - KH) P, symmetric
                out[k, i, axis] = p, vel
                u = us[k, i, axis]
                p, vel = p + DT * vel, vel + DT * u
                ppp, ppv, pvv = ppp + 2 * DT * ppv + DT**2 * pvv, ppv + DT * pvv, pvv + (DT * SIGMA_A) ** 2
    return out


def run_tracker(t: LeaderTracker, rs, vs, us, fixes, seed: int = 3):
    t.reset(rs[0], vs[0], np.random.default_rng(seed))
    x0 = (t.r.copy(), t.v.copy())
    post = []
    for k in range(fixes.shape[0]):
        t.update(fixes[k])
        post.append(np.stack([t.r, t.v], axis=-1))
        t.predict(us[k], DT)
    return x0, np.array(post)  # (K, n, 2 axes, [p, v])


@pytest.mark.parametrize("gps_std", [0.3, 0.05])
def test_the_tracker_is_the_textbook_kalman_filter(gps_std):
    rs, vs, us, fixes, _ = simulate(4, 60, gps_std, seed=1)
    t = tracker(4, gps_std)
    x0, post = run_tracker(t, rs, vs, us, fixes)
    ref = reference_kf(x0, t._P0, us, fixes, gps_std)
    assert_allclose(post, ref, rtol=0, atol=1e-12)


def test_changing_steps_and_outages_follow_the_textbook_filter():
    """The tracker keeps its per-axis model for the last dt: a new dt must rebuild it, and rows without a fix
    (a NaN row, one leader at a time or all) only predict. Against the scalar KF with each step's own dt."""
    n, steps, gps_std = 3, 40, 0.2
    rs, vs, us, fixes, _ = simulate(n, steps, gps_std, seed=4)
    dts = np.array([0.1, 0.05, 0.2, 0.2, 0.1])[np.arange(steps) % 5]
    fixes = fixes.copy()
    fixes[5:9, 1] = np.nan  # leader 1 without a fix
    fixes[12] = np.nan  # nobody has one
    t = tracker(n, gps_std)
    t.reset(rs[0], vs[0], np.random.default_rng(3))
    p, vel = t.r.copy(), t.v.copy()
    ppp, ppv, pvv = (np.full((n, 2), t._P0[i, j]) for i, j in ((0, 0), (0, 1), (1, 1)))
    for k in range(steps):
        t.update(fixes[k])
        has = ~np.isnan(fixes[k, :, 0])[:, None] & np.ones((1, 2), dtype=bool)
        s = ppp + gps_std**2
        kp, kv = np.where(has, ppp / s, 0.0), np.where(has, ppv / s, 0.0)
        innovation = np.where(has, fixes[k] - p, 0.0)
        p, vel = p + kp * innovation, vel + kv * innovation
        ppp, ppv, pvv = (1 - kp) * ppp, (1 - kp) * ppv, pvv - kv * ppv
        assert_allclose(np.stack([t.r, t.v]), np.stack([p, vel]), rtol=0, atol=1e-12)
        assert_allclose(t.P[:, 0, 0, None] * np.ones(2), ppp, rtol=1e-12)
        dt = dts[k]
        t.predict(us[k], dt)
        p, vel = p + dt * vel, vel + dt * us[k]
        ppp, ppv, pvv = ppp + 2 * dt * ppv + dt**2 * pvv, ppv + dt * pvv, pvv + (dt * SIGMA_A) ** 2
    assert t.missed == 4 + n and t.fixes == n * steps - (4 + n)
    with pytest.raises(ValueError, match="dt"):
        t.predict(us[0], -0.1)  # a new dt is still checked


def test_exact_fixes_give_the_position_and_the_velocity_one_disturbance_late():
    """σ_gps = 0: p̂ = p, and v̂(k) - v(k) = -ΔT η(k-1) once the initial velocity error is gone (k >= 2)."""
    rs, vs, us, fixes, etas = simulate(3, 40, 0.0, seed=2)
    _, post = run_tracker(tracker(3, 0.0), rs, vs, us, fixes)
    assert_allclose(post[..., 0], rs, rtol=0, atol=1e-12)
    velocity_error = post[2:, ..., 1] - vs[2:]
    assert_allclose(velocity_error, -DT * etas[1:-1], rtol=0, atol=1e-9)
    assert np.abs(velocity_error).max() > 0.01  # the disturbance is really unobserved for a step


def test_the_tracker_is_consistent_over_many_leaders():
    """2000 independent leaders, 100 steps: the posterior NEES of [p, v] per axis averages 2 (2 dof)."""
    n, gps_std = 2000, 0.3
    rs, vs, us, fixes, _ = simulate(n, 100, gps_std, seed=4)
    t = tracker(n, gps_std)
    t.reset(rs[0], vs[0], np.random.default_rng(3))
    for k in range(fixes.shape[0]):
        if k:
            t.predict(us[k - 1], DT)
        t.update(fixes[k])
    e = np.stack([t.r - rs[-1], t.v - vs[-1]], axis=-1)  # (n, 2 axes, [p, v])
    nees = np.einsum("nai,nij,naj->na", e, np.linalg.inv(t.P), e)  # one [p, v] covariance per leader
    low, high = chi2.ppf([0.0005, 0.9995], 2 * nees.size) / nees.size  # 99.9% interval of the mean
    assert low < nees.mean() < high, (nees.mean(), low, high)


def test_reset_checks_and_misuse():
    t = tracker(3, 0.1)
    with pytest.raises(RuntimeError, match="reset"):
        t.update(np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"r0, v0: expected \(3, 2\)"):
        t.reset(np.zeros((2, 2)), np.zeros((2, 2)), np.random.default_rng(0))
    t.reset(np.zeros((3, 2)), np.zeros((3, 2)), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"fix: expected \(3, 2\)"):
        t.update(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"u: expected \(3, 2\)"):
        t.predict(np.zeros((4, 2)), DT)


def test_the_cooperative_filter_reports_the_leaders_own_estimates():
    """CooperativeEKF's leader rows are a LeaderTracker fed with the same fixes and inputs."""
    positions = np.array([[0.0, 0.0], [20.0, 0.0], [10.0, 17.3], [10.0, 6.0]])
    f = CooperativeEKF(
        "joint", n_agents=4, leader_index=[0, 1, 2], follower_index=[3], dt=DT,
        noise=NoiseModel(
            process_accel_std=SIGMA_A, range_std=0.03, azimuth_std=0.01, gps_std=0.2, compass_std=0.0,
            initial_position_std=0.1, initial_velocity_std=0.05, gate_probability=None,
        ),
    )  # fmt: skip
    t = tracker(3, 0.2)
    f.reset(InitialState(positions, np.zeros((4, 2))), np.random.default_rng(7))
    rng = np.random.default_rng(7)
    rng.standard_normal(4)  # the follower's initial draw comes first
    t.reset(positions[:3], np.zeros((3, 2)), rng)
    noise = np.random.default_rng(8)
    for k in range(20):
        fix = positions[:3] + 0.2 * noise.standard_normal((3, 2))
        f.update(Measurements(fix, None))
        t.update(fix)
        est = f.estimate()
        assert_allclose(est.r[:3], t.r, rtol=0, atol=1e-12)
        assert_allclose(est.v[:3], t.v, rtol=0, atol=1e-12)
        assert_allclose(est.P[:3], t.position_covariances(), rtol=0, atol=1e-15)
        u = np.full((4, 2), 0.1 * k)
        f.predict(Motion(u, DT))
        t.predict(u[:3], DT)
