"""Cooperative-localization EKFs of unicycle robots driven by odometry, with range/bearing measurements, and
the odometry and argument helpers the unicycle filters share.

State: the stacked poses of N robots, ``x = [x_1, y_1, θ_1, ..., x_N, y_N, θ_N]`` [m, m, rad], covariance
``P`` (3N x 3N). Subjects: rows ``0..N-1`` are the robots, rows ``N..N+L-1`` the known landmarks (surveyed
positions, not states).

Motion: each robot's pose is compounded with its odometry increment ``Δ = [Δx, Δy, Δθ]`` expressed in the
robot's frame at the start of the interval, ``p' = p + R(θ) Δp``, ``θ' = θ + Δθ``. The increment and its
covariance come from integrating the odometry ``(v, ω)`` over the interval (:func:`odometry_increments`:
any number of odometry samples in one step, what that many small unicycle EKF steps give, see its
docstring). Jacobians ``F = ∂x'/∂x = [[I, J (p' - p)], [0, 1]]`` (``J`` the rotation by +90°) and
``G = ∂x'/∂Δ = diag(R(θ), 1)``, so ``P_ii⁻ = F_i P_ii Fᵢᵀ + G_i Σ_Δ,i G_iᵀ``, ``P_ij⁻ = F_i P_ij F_jᵀ``.

Measurements: range and body-frame bearing of a subject seen from robot ``a``,
``h = [ρ, atan2(Δy, Δx) - θ_a]`` (:func:`estimator.models.range_bearing`), and absolute position fixes
(GPS) ``h = p_a``. All measurements of one time are folded in as one stacked update (one solve), each gated
on its own NIS (chi-square, 2 dof, computed with the prior of the update); Joseph form, symmetrized.

Kinds
-----
``joint``
    The centralized EKF over all robots with every cross-covariance: a measurement of robot ``b`` by
    robot ``a`` corrects both, and through the cross-covariances every robot correlated with them.
``joint_sparse``
    Centralized computation with sparse storage (the split-CI ``decentralized`` and ``ci`` kinds, one filter
    per robot, are ``estimator.unicycle.split_ci.SplitCIUnicycle``). Each robot keeps its own block and its
    cross-covariances with its neighbours only (``neighbors``; default: none, every robot keeps only its own
    3x3 block). The update is the joint one on the kept P;
    then every other cross-covariance block is dropped *conservatively*: for a dropped pair with
    ``C = P_ij``, ``[[0, C], [Cᵀ, 0]] ⪯ [[a aᵀ, 0], [0, b bᵀ]]`` with ``C = a bᵀ`` (``a = L_i U √Σ``,
    ``b = L_j V √Σ`` from the SVD of the whitened ``L_i⁻¹ C L_j⁻ᵀ = U Σ Vᵀ``): the inequality
    ``[[0, C], [Cᵀ, 0]] ⪯ [[t A, 0], [0, B/t]]`` (``A = P_ii``, ``B = P_jj``) applied in each canonical
    direction with ``t = 1``, each direction weighted by its correlation σ ∈ [0, 1], so a weak correlation
    costs a small inflation. The result is ⪰ P, and a Kalman update of an upper bound of the prior, in
    Joseph form, is an upper bound of the posterior: P stays an upper bound of the covariance of this
    filter's actual error (as far as the linearized models hold), never indefinite.
``naive``
    The classical negative control: P is block-diagonal, a measurement of robot ``b`` updates only its
    observer, with ``b``'s estimate taken as a known point whose marginal position covariance is added to
    R (``R_eff = R + H_b P_bb H_bᵀ``). Repeated measurements between the same robots count the same
    information again and again: overconfident.
``odometry``
    Dead reckoning: predict only, every measurement ignored (not counted as used or gated).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import models
from estimator.covariance import drop_blocks_conservatively, gate_threshold, nis_2d

KINDS = ("joint", "joint_sparse", "naive", "odometry")

# ----------------------------------------------------------------------------------------------------------
# odometry: compounding and integration


def compound(x: ArrayLike, delta: ArrayLike) -> NDArray[np.float64]:
    """Poses ``x ⊕ Δ``: move each pose by an increment given in its own frame.

    Parameters
    ----------
    x : (M, 3) float, [m, m, rad]
        Poses ``[x, y, θ]``.
    delta : (M, 3) float, [m, m, rad]
        Increments ``[Δx, Δy, Δθ]`` in the frame of ``x`` (Δx forward, Δy to the left).

    Returns
    -------
    (M, 3) float, [m, m, rad]
        ``[p + R(θ) Δp, θ + Δθ]``, the heading wrapped to [-π, π).
    """
    X, D = models.as_rows(x, "x", 3), models.as_rows(delta, "delta", 3)
    c, s = np.cos(X[:, 2]), np.sin(X[:, 2])
    out = np.empty_like(X)
    out[:, 0] = X[:, 0] + c * D[:, 0] - s * D[:, 1]
    out[:, 1] = X[:, 1] + s * D[:, 0] + c * D[:, 1]
    out[:, 2] = models.wrap_angle(X[:, 2] + D[:, 2])
    return out


def compound_jacobians(x: ArrayLike, delta: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Jacobians of :func:`compound` with respect to the pose and to the increment.

    Parameters
    ----------
    x : (M, 3) float, [m, m, rad]
    delta : (M, 3) float, [m, m, rad]

    Returns
    -------
    F : (M, 3, 3) float
        ``[[1, 0, -Δy_w], [0, 1, Δx_w], [0, 0, 1]]`` with ``Δp_w = R(θ) Δp`` the displacement in the world.
    G : (M, 3, 3) float
        ``diag(R(θ), 1)``.
    """
    X, D = models.as_rows(x, "x", 3), models.as_rows(delta, "delta", 3)
    c, s = np.cos(X[:, 2]), np.sin(X[:, 2])
    m = X.shape[0]
    F = np.broadcast_to(np.eye(3), (m, 3, 3)).copy()
    F[:, 0, 2] = -(s * D[:, 0] + c * D[:, 1])
    F[:, 1, 2] = c * D[:, 0] - s * D[:, 1]
    G = np.zeros((m, 3, 3))
    G[:, 0, 0] = G[:, 1, 1] = c
    G[:, 0, 1] = -s
    G[:, 1, 0] = s
    G[:, 2, 2] = 1.0
    return F, G


def _arc(v: NDArray[np.float64], w: NDArray[np.float64], theta: NDArray[np.float64], dt: NDArray[np.float64]):
    """Exact displacement of a unicycle at constant (v, ω) for dt from heading θ (world frame)."""
    half = 0.5 * w * dt
    chord = v * dt * np.sinc(half / np.pi)  # np.sinc(x) = sin(πx)/(πx)
    return chord * np.cos(theta + half), chord * np.sin(theta + half)


def _noise_terms(x0, y0, x1, y1, heading, av, aw) -> NDArray[np.float64]:
    """The integrals over pieces of path (from (x0, y0) to (x1, y1), straight in between) that the
    increment covariance is made of: ``av [c², cs, s²]`` at the mid heading, and ``∫ q_ω [1, x, y, x², y², xy]
    dt`` (``aw = q_ω τ``), exact for a straight piece at constant speed. Returns (P, 9)."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack(
        [av * c * c, av * c * s, av * s * s, aw, aw * (x0 + x1) / 2, aw * (y0 + y1) / 2,
         aw * (x0 * x0 + x0 * x1 + x1 * x1) / 3, aw * (y0 * y0 + y0 * y1 + y1 * y1) / 3,
         aw * (2 * x0 * y0 + x0 * y1 + x1 * y0 + 2 * x1 * y1) / 6],
        axis=1,
    )  # fmt: skip


def odometry_increments(
    times: ArrayLike,
    v: ArrayLike,
    omega: ArrayLike,
    v_var_rate: ArrayLike,
    omega_var_rate: ArrayLike,
    query: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Integrate an odometry stream between consecutive query times: pose increments and their covariances.

    The commands are held from their time stamp to the next one (zero before the first, the last held
    after); each piece is integrated exactly (an arc). The noise is continuous white noise on the speed and
    the yaw rate, with variance *rates* (power spectral densities) per piece: over a piece of length τ the
    travelled distance gets variance ``q_v τ`` along the heading and the heading ``q_ω τ``, and a heading
    error spreads into the position over the rest of the interval. Summed over the pieces of an interval
    this is the covariance that many small EKF prediction steps along the integrated path accumulate
    (exactly for straight pieces; for the noise terms a turning piece is taken straight, which is off at
    second order in the angle it turns, 0.004 rad for a 10 ms piece at 0.4 rad/s). One call replaces a
    loop over the odometry samples: prefix sums over all samples, differenced at the query times. The
    increments of consecutive intervals compound into the increment of their union (exactly for the pose,
    up to that second-order term for the covariance when the split falls inside a turning piece).

    Parameters
    ----------
    times : (K,) float, [s]
        Odometry time stamps, nondecreasing.
    v, omega : (K,) float, [m/s], [rad/s]
        Forward speed and yaw rate from each time stamp on.
    v_var_rate, omega_var_rate : (K,) float, [m²/s], [rad²/s]
        ``q_v``, ``q_ω`` of each piece (>= 0).
    query : (E,) float, [s]
        Nondecreasing times.

    Returns
    -------
    delta : (E-1, 3) float, [m, m, rad]
        Increment from ``query[e]`` to ``query[e+1]`` in the robot's frame at ``query[e]``.
    cov : (E-1, 3, 3) float
        Its covariance (in the same frame).
    """
    tau = np.asarray(times, dtype=np.float64)
    K = tau.size
    arrays = [np.asarray(a, dtype=np.float64) for a in (v, omega, v_var_rate, omega_var_rate)]
    if tau.ndim != 1 or K == 0 or any(a.shape != (K,) for a in arrays):
        raise ValueError("times, v, omega, v_var_rate, omega_var_rate: expected equal shapes (K,), K >= 1")
    if np.any(np.diff(tau) < 0):
        raise ValueError("times must be nondecreasing")
    v, w, qv, qw = arrays
    if np.any(qv < 0) or np.any(qw < 0):
        raise ValueError("variance rates must be >= 0")
    T = np.asarray(query, dtype=np.float64)
    if T.ndim != 1 or T.size < 1 or np.any(np.diff(T) < 0):
        raise ValueError("query: expected nondecreasing times (E,)")

    # Dead-reckoned path from the origin at the knots tau[k], and prefix sums of the noise terms.
    span = np.diff(tau)
    theta_k = np.concatenate([[0.0], np.cumsum(w[:-1] * span)])
    dx, dy = _arc(v[:-1], w[:-1], theta_k[:-1], span)
    x_k = np.concatenate([[0.0], np.cumsum(dx)])
    y_k = np.concatenate([[0.0], np.cumsum(dy)])
    terms = _noise_terms(x_k[:-1], y_k[:-1], x_k[1:], y_k[1:], theta_k[:-1] + 0.5 * w[:-1] * span,
                         qv[:-1] * span, qw[:-1] * span)  # fmt: skip
    S_k = np.concatenate([np.zeros((1, 9)), np.cumsum(terms, axis=0)])

    # Path and sums at the query times: the piece that contains each time, plus its partial length.
    k = np.searchsorted(tau, T, side="right") - 1
    before = k < 0
    k = np.clip(k, 0, K - 1)
    part = np.where(before, 0.0, T - tau[k])
    vk, wk = np.where(before, 0.0, v[k]), np.where(before, 0.0, w[k])
    theta = theta_k[k] + wk * part
    px, py = _arc(vk, wk, theta_k[k], part)
    x, y = x_k[k] + px, y_k[k] + py
    bv = np.where(before, 0.0, qv[k]) * part
    bw = np.where(before, 0.0, qw[k]) * part
    S = S_k[k] + _noise_terms(x_k[k], y_k[k], x, y, theta_k[k] + 0.5 * wk * part, bv, bw)

    dS = np.diff(S, axis=0)
    xb, yb = x[1:], y[1:]
    cov_w = np.empty((T.size - 1, 3, 3))  # world frame of the dead-reckoned path
    Sw, Sx, Sy, Sxx, Syy, Sxy = dS[:, 3], dS[:, 4], dS[:, 5], dS[:, 6], dS[:, 7], dS[:, 8]
    cov_w[:, 0, 0] = dS[:, 0] + yb * yb * Sw - 2 * yb * Sy + Syy
    cov_w[:, 1, 1] = dS[:, 2] + xb * xb * Sw - 2 * xb * Sx + Sxx
    cov_w[:, 0, 1] = cov_w[:, 1, 0] = dS[:, 1] - (xb * yb * Sw - yb * Sx - xb * Sy + Sxy)
    cov_w[:, 0, 2] = cov_w[:, 2, 0] = -(yb * Sw - Sy)
    cov_w[:, 1, 2] = cov_w[:, 2, 1] = xb * Sw - Sx
    cov_w[:, 2, 2] = Sw
    # Into the robot's frame at the start of each interval.
    ca, sa = np.cos(theta[:-1]), np.sin(theta[:-1])
    Rt = np.zeros((T.size - 1, 3, 3))
    Rt[:, 0, 0] = Rt[:, 1, 1] = ca
    Rt[:, 0, 1], Rt[:, 1, 0] = sa, -sa
    Rt[:, 2, 2] = 1.0
    cov = Rt @ cov_w @ np.swapaxes(Rt, 1, 2)
    ddx, ddy = np.diff(x), np.diff(y)
    delta = np.stack([ca * ddx + sa * ddy, -sa * ddx + ca * ddy, np.diff(theta)], axis=1)
    return delta, 0.5 * (cov + np.swapaxes(cov, 1, 2))


# ----------------------------------------------------------------------------------------------------------
# the filter


# ----------------------------------------------------------------------------------------------------------
# argument checks shared by the unicycle filters (UnicycleCL here, SplitCIUnicycle in unicycle/split_ci.py)


def check_landmarks(landmarks: ArrayLike | None, landmark_cov: ArrayLike | None) -> tuple[NDArray, NDArray]:
    """Landmarks (L, 2) [m] and their survey covariances (L, 2, 2) [m²] (zero when None)."""
    lm = np.zeros((0, 2)) if landmarks is None else np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 2 or lm.shape[1] != 2:
        raise ValueError(f"landmarks: expected shape (L, 2), got {lm.shape}")
    L = lm.shape[0]
    cov = np.zeros((L, 2, 2)) if landmark_cov is None else np.asarray(landmark_cov, dtype=np.float64)
    if cov.shape != (L, 2, 2):
        raise ValueError(f"landmark_cov: expected shape ({L}, 2, 2), got {cov.shape}")
    return lm, cov


def check_start(x0: ArrayLike, P0: ArrayLike, n_robots: int) -> tuple[NDArray, NDArray]:
    """Poses (N, 3), headings wrapped, and their covariances broadcast to (N, 3, 3)."""
    x = np.asarray(x0, dtype=np.float64)
    if x.shape != (n_robots, 3):
        raise ValueError(f"x0: expected shape ({n_robots}, 3), got {x.shape}")
    x = x.copy()
    x[:, 2] = models.wrap_angle(x[:, 2])
    return x, np.broadcast_to(np.asarray(P0, dtype=np.float64), (n_robots, 3, 3)).copy()


def check_relative(
    observer: ArrayLike, target: ArrayLike, z: ArrayLike, n_robots: int, n_landmarks: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """A batch of range/bearing measurements: observer (M,) robot rows, target (M,) subject rows, z (M, 2)."""
    obs = np.atleast_1d(np.asarray(observer, dtype=np.int64))
    tgt = np.atleast_1d(np.asarray(target, dtype=np.int64))
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    M = obs.size
    if tgt.shape != (M,) or z.shape != (M, 2) or obs.ndim != 1:
        raise ValueError(f"observer (M,), target (M,), z (M, 2) expected, got {obs.shape}, {tgt.shape}, {z.shape}")
    if obs.min(initial=0) < 0 or obs.max(initial=0) >= n_robots:
        raise ValueError(f"observer rows must be in [0, {n_robots})")
    if tgt.min(initial=0) < 0 or tgt.max(initial=0) >= n_robots + n_landmarks:
        raise ValueError(f"target rows must be in [0, {n_robots + n_landmarks})")
    if np.any(obs == tgt):
        raise ValueError("a robot cannot measure itself (observer == target)")
    return obs, tgt, z


def check_fixes(robot: ArrayLike, z: ArrayLike, n_robots: int) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """A batch of position fixes: robot (M,) rows and z (M, 2) [m]."""
    rob = np.atleast_1d(np.asarray(robot, dtype=np.int64))
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    if z.shape != (rob.size, 2) or rob.min(initial=0) < 0 or rob.max(initial=0) >= n_robots:
        raise ValueError(f"robot (M,) rows in [0, {n_robots}) and z (M, 2) expected, got {rob.shape}, {z.shape}")
    return rob, z


class UnicycleCL:
    """Cooperative-localization EKF of N unicycle robots (see the module docstring for the kinds).

    Parameters
    ----------
    kind : {"joint", "joint_sparse", "naive", "odometry"}
    n_robots : int
        N (>= 1).
    landmarks : (L, 2) float, [m], optional
        Known landmark positions; subject ``N + l`` is landmark ``l``.
    landmark_cov : (L, 2, 2) float, [m²], optional
        Their survey covariances, added to R through the landmark's Jacobian (default 0).
    gate_probability : float or None
        Chi-square(2) quantile of the NIS gate on each measurement, in (0, 1); None disables gating.
    neighbors : mapping of int to sequence of int, optional
        ``joint_sparse`` only: robot row -> rows whose cross-covariances it keeps (made symmetric).
        Default: none.

    Attributes
    ----------
    x : (3N,) float, [m, m, rad]
        Stacked poses.
    P : (3N, 3N) float
    used, gated : int
        Measurements (range/bearing pairs and position fixes) folded in, and rejected by the gate.
    nis : list of (M,) float arrays
        NIS of every measurement offered to an update, one array per update.
    """

    def __init__(
        self,
        kind: str,
        *,
        n_robots: int,
        landmarks: ArrayLike | None = None,
        landmark_cov: ArrayLike | None = None,
        gate_probability: float | None,
        neighbors: Mapping[int, Sequence[int]] | None = None,
    ) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown filter kind {kind!r}; valid kinds: {', '.join(KINDS)}")
        self.name = kind
        self.n_robots = int(n_robots)
        if self.n_robots < 1:
            raise ValueError(f"n_robots must be >= 1, got {n_robots!r}")
        N = self.n_robots
        self.landmarks, self.landmark_cov = check_landmarks(landmarks, landmark_cov)
        self.gate_threshold = gate_threshold(gate_probability)
        keep = np.eye(N, dtype=bool)
        if kind == "joint":
            keep[:] = True
        elif kind == "joint_sparse" and neighbors:
            for i, js in neighbors.items():
                for j in js:
                    if not (0 <= int(i) < N and 0 <= int(j) < N):
                        raise ValueError(f"neighbors: rows must be in [0, {N}), got {i!r} -> {j!r}")
                    keep[int(i), int(j)] = keep[int(j), int(i)] = True
        self.keep = keep
        self._dropped = np.nonzero(np.triu(~keep, 1)) if kind == "joint_sparse" else None
        self._I = np.eye(3 * N)
        self.x: NDArray[np.float64] | None = None
        self.P: NDArray[np.float64] | None = None

    # ------------------------------------------------------------------------------------------------------

    def reset(self, x0: ArrayLike, P0: ArrayLike) -> None:
        """Start from poses ``x0`` (N, 3) [m, m, rad] with covariance ``P0`` (3, 3) for every robot or (N, 3, 3)."""
        N = self.n_robots
        x0, P0 = check_start(x0, P0, N)
        self.x = x0.ravel()
        self.P = np.zeros((3 * N, 3 * N))
        k = np.arange(N)
        self.P.reshape(N, 3, N, 3)[k, :, k, :] = P0
        self.used = 0
        self.gated = 0
        self.nis: list[NDArray[np.float64]] = []

    def _check_ready(self) -> None:
        if self.x is None:
            raise RuntimeError("reset() the filter before using it")

    @property
    def poses(self) -> NDArray[np.float64]:
        """Estimated poses (N, 3) [m, m, rad]."""
        self._check_ready()
        return self.x.reshape(-1, 3).copy()

    def position_covariances(self) -> NDArray[np.float64]:
        """Marginal position covariance of each robot, (N, 2, 2) [m²]."""
        self._check_ready()
        N = self.n_robots
        k = np.arange(N)
        return self.P.reshape(N, 3, N, 3)[k, :2, k, :2].copy()

    def pose_covariances(self) -> NDArray[np.float64]:
        """Marginal pose covariance of each robot, (N, 3, 3)."""
        self._check_ready()
        N = self.n_robots
        k = np.arange(N)
        return self.P.reshape(N, 3, N, 3)[k, :, k, :].copy()

    # ------------------------------------------------------------------------------------------------------
    # prediction

    def predict_increment(self, delta: ArrayLike, cov: ArrayLike) -> None:
        """Compound every robot's pose with its odometry increment (module docstring, *Motion*).

        Parameters
        ----------
        delta : (N, 3) float, [m, m, rad]
            Increments in each robot's frame (from :func:`odometry_increments`).
        cov : (N, 3, 3) float
            Their covariances.
        """
        self._check_ready()
        N = self.n_robots
        D = np.asarray(delta, dtype=np.float64)
        Sig = np.asarray(cov, dtype=np.float64)
        if D.shape != (N, 3) or Sig.shape != (N, 3, 3):
            raise ValueError(f"delta (N, 3) and cov (N, 3, 3) expected with N={N}, got {D.shape}, {Sig.shape}")
        X = self.x.reshape(N, 3)
        F, G = compound_jacobians(X, D)
        self.x = compound(X, D).ravel()
        self._propagate(F, G @ Sig @ np.swapaxes(G, 1, 2))

    def predict(self, u: ArrayLike, dt: float, v_std: float, omega_std: float) -> None:
        """One forward-Euler unicycle step of every robot (:func:`estimator.models.unicycle_step`).

        Parameters
        ----------
        u : (N, 2) float, [m/s, rad/s]
            Odometry ``(v, ω)`` of each robot.
        dt : float
            Sample time, in seconds.
        v_std, omega_std : float
            Standard deviations of the measured speed [m/s] and yaw rate [rad/s] over this step
            (:func:`estimator.models.unicycle_Q`).
        """
        self._check_ready()
        N = self.n_robots
        U = np.asarray(u, dtype=np.float64)
        if U.shape != (N, 2):
            raise ValueError(f"u: expected shape ({N}, 2), got {U.shape}")
        X = self.x.reshape(N, 3)
        F, _ = models.unicycle_jacobians(X, U, dt)
        Q = models.unicycle_Q(X, U, dt, v_std, omega_std)
        self.x = models.unicycle_step(X, U, dt).ravel()
        self._propagate(F, Q)

    def _propagate(self, F: NDArray[np.float64], Q: NDArray[np.float64]) -> None:
        """``P ← F P Fᵀ + Q`` for block-diagonal F (N, 3, 3) and Q (N, 3, 3), symmetrized."""
        N = self.n_robots
        # F is block-diagonal: P_ij -> F_i P_ij F_jᵀ, done as two batched products over the block grid.
        blocks = self.P.reshape(N, 3, N, 3)
        P = np.einsum("iab,ibjc->iajc", F, blocks)
        P = np.einsum("iajc,jdc->iajd", P, F)
        k = np.arange(N)
        P[k, :, k, :] += Q
        P = P.reshape(3 * N, 3 * N)
        self.P = 0.5 * (P + P.T)

    # ------------------------------------------------------------------------------------------------------
    # updates

    def update(self, observer: ArrayLike, target: ArrayLike, z: ArrayLike, R: ArrayLike) -> NDArray[np.bool_]:
        """Fold in range/bearing measurements taken at the current time.

        Parameters
        ----------
        observer : (M,) int
            Robot rows of the observers.
        target : (M,) int
            Subject rows of the targets: robots ``0..N-1``, landmarks ``N..N+L-1``.
        z : (M, 2) float, [m, rad]
            Range and body-frame bearing.
        R : (M, 2, 2) or (2, 2) float, [m², m·rad, rad²]
            Sensor noise covariance of each measurement.

        Returns
        -------
        (M,) bool
            Which measurements passed the gate (all False for ``odometry``).
        """
        self._check_ready()
        N = self.n_robots
        obs, tgt, z = check_relative(observer, target, z, N, self.landmarks.shape[0])
        M = obs.size
        R = np.broadcast_to(np.asarray(R, dtype=np.float64), (M, 2, 2)).copy()
        if self.name == "odometry" or M == 0:
            return np.zeros(M, dtype=bool)

        X = self.x.reshape(N, 3)
        is_robot = tgt < N
        p_b = np.empty((M, 2))
        p_b[is_robot] = X[tgt[is_robot], :2]
        lm = tgt[~is_robot] - N
        p_b[~is_robot] = self.landmarks[lm]
        h = models.range_bearing(X[obs], p_b)
        H_a, H_b = models.range_bearing_jacobians(X[obs], p_b)
        if lm.size:
            R[~is_robot] = models.anchored_R(R[~is_robot], H_b[~is_robot], self.landmark_cov[lm])
        target_is_state = is_robot.copy()
        if self.name == "naive" and is_robot.any():
            # The target's estimate as a known point: its marginal covariance joins R, it is not corrected.
            cov_b = self.P.reshape(N, 3, N, 3)[tgt[is_robot], :2, tgt[is_robot], :2]
            R[is_robot] = models.anchored_R(R[is_robot], H_b[is_robot], cov_b)
            target_is_state[:] = False
        H = np.zeros((M, 2, 3 * N))
        m = np.arange(M)[:, None, None]
        rows = np.arange(2)[None, :, None]
        H[m, rows, 3 * obs[:, None, None] + np.arange(3)] = H_a
        sel = np.flatnonzero(target_is_state)
        if sel.size:
            H[sel[:, None, None], rows, 3 * tgt[sel][:, None, None] + np.arange(2)] = H_b[sel]
        y = models.range_azimuth_residual(z, h)
        return self._update(H, y, R)

    def update_position(self, robot: ArrayLike, z: ArrayLike, R: ArrayLike) -> NDArray[np.bool_]:
        """Fold in absolute position fixes (GPS) of robots.

        Parameters
        ----------
        robot : (M,) int
            Robot rows.
        z : (M, 2) float, [m]
            Measured positions.
        R : (M, 2, 2) or (2, 2) float, [m²]

        Returns
        -------
        (M,) bool
            Which fixes passed the gate.
        """
        self._check_ready()
        N = self.n_robots
        rob, z = check_fixes(robot, z, N)
        M = rob.size
        R = np.broadcast_to(np.asarray(R, dtype=np.float64), (M, 2, 2)).copy()
        if self.name == "odometry" or M == 0:
            return np.zeros(M, dtype=bool)
        H = np.zeros((M, 2, 3 * N))
        H[np.arange(M)[:, None], np.arange(2)[None, :], 3 * rob[:, None] + np.arange(2)] = 1.0
        y = z - self.x.reshape(N, 3)[rob, :2]
        return self._update(H, y, R)

    def _update(self, H3: NDArray[np.float64], y: NDArray[np.float64], R: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Stacked, gated EKF update with per-measurement Jacobians H3 (M, 2, n), innovations y (M, 2)."""
        M = y.shape[0]
        PHt3 = np.einsum("ij,mrj->mir", self.P, H3)  # (M, n, 2): P H_mᵀ
        S_m = np.einsum("mrj,mjs->mrs", H3, PHt3) + R
        nis = nis_2d(S_m, y)
        self.nis.append(nis)
        with np.errstate(invalid="ignore"):
            accept = nis <= self.gate_threshold
        self.used += int(accept.sum())
        self.gated += int(M - accept.sum())
        if not accept.any():
            return accept
        k = np.flatnonzero(accept)
        n = self.x.size
        H = H3[k].reshape(-1, n)
        PHt = PHt3[k].transpose(1, 0, 2).reshape(n, -1)
        R_big = np.zeros((2 * k.size, 2 * k.size))
        for row, Rm in enumerate(R[k]):  # a handful of 2x2 blocks
            R_big[2 * row : 2 * row + 2, 2 * row : 2 * row + 2] = Rm
        S = H @ PHt + R_big
        K = np.linalg.solve(S, PHt.T).T
        self.x = self.x + K @ y[k].ravel()
        self.x[2::3] = models.wrap_angle(self.x[2::3])
        I_KH = self._I - K @ H
        P = I_KH @ self.P @ I_KH.T + K @ R_big @ K.T
        P = 0.5 * (P + P.T)
        if self.name == "naive":
            N = self.n_robots
            P = P * np.kron(np.eye(N), np.ones((3, 3)))  # only observers were in H: this drops nothing
        elif self._dropped is not None:
            P = drop_blocks_conservatively(P, *self._dropped, 3)
        self.P = P
        return accept
