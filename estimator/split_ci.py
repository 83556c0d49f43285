"""Decentralized cooperative localization: one filter per agent, fused by (split) covariance intersection.

Every agent keeps only its own state and covariance, and at each measurement time fuses what it measured
with what each measured neighbour broadcast: that neighbour's estimate and covariance (for split CI, the
covariance split into an independent and a dependent part). No matrix spans more than one agent plus the
one neighbour being fused, and agent i's update is a function of its own prior, its own measurements and
its targets' broadcasts only (:func:`fuse` is the step one robot runs). A target broadcasts once it has fused
its own measurements of the time, so the measurements of one time are fused in waves (:func:`_waves`: first
those of anchors, then those whose target is done; agents measuring each other in a cycle use what they
have); an agent that measures several neighbours fuses them one after another. Everything is vectorised
over the agents that fuse at once, so a step costs O(measurements) and memory is O(agents).

**Split covariance intersection** (kind ``decentralized``; Julier & Uhlmann 2001, Li & Nashashibi 2013).
An estimate's covariance is ``P = P_i + P_d``: ``P_i`` holds errors known to be independent of everybody
else's (the initial error, process noise, each measurement's own noise), ``P_d`` those that may be
correlated with other agents' estimates in unknown ways (what was learnt from a neighbour's estimate). The
prior ``(x, P_i + P_d)`` and the measurement, whose effective noise is ``R_i + R_d`` (``R_i``: the sensor
noise and the neighbour's independent part through its Jacobian; ``R_d``: the neighbour's dependent part,
and a compass error shared by the azimuths of one scan), are fused for ``ω`` in (0, 1) as a Kalman update
with ``P1 = P_d / ω + P_i`` and ``R1 = R_d / (1 - ω) + R_i``. Whatever the correlation of the two dependent
parts, ``P1`` and ``R1`` bound them jointly, so the result is consistent without tracking any cross-
covariance. After the update ``P_i⁺ = (I - KH) P_i (I - KH)ᵀ + K R Kᵀ`` with R the sensor's own noise only
(a neighbour's independent error, once fused, is shared with that neighbour) and ``P_d⁺ = P⁺ - P_i⁺``.

**Covariance intersection** (kind ``ci``): the same with everything counted as dependent (``P_i = 0``,
``R_i = 0``), the classical CI of two estimates with unknown correlation; more conservative.

**ω** minimises the determinant of the posterior covariance (invariant to the units of the state, unlike
the trace), over a grid of :data:`OMEGAS`. A measurement with no dependent part on either side (an anchor
such as a landmark or a leader's GPS fix, before anything was learnt from a neighbour) is an exact Kalman
update (``ω`` plays no role). In ``ci`` a measurement of an anchor is fused exactly as well: an anchor's
error is independent of the observer's (as CoLo's LS-CI does).

Gating: a measurement is rejected when its NIS ``yᵀ S⁻¹ y``, with ``S = H (P_i + P_d) Hᵀ + R_i + R_d``,
exceeds the chi-square(2) gate (:meth:`SplitCIFollowers.innovations`: the NIS of the last update's measurements).

**Imperfect communication** (:class:`SplitCIFollowers` with ``broadcast_horizon_steps`` > 0). Broadcasts
may be lost or late: a measurement then comes with the age ``a`` in steps of the newest copy of its target's
broadcast that the observer holds (``RangeAzimuth.copy_age``, filled by the channel). ``a = 0`` is this
step's broadcast, fused in waves as above. A copy of age ``a >= 1`` was broadcast at step ``k - a`` once its
sender had fused that step's measurements, together with the command ``u`` the sender computed from that
estimate and applied next; every filter keeps the last ``broadcast_horizon_steps`` broadcasts of every agent
(a follower's ``[x, y, vx, vy]`` and ``P_i + P_d``, a leader's GPS-filter ``[r, v]`` and covariance; memory
O(agents x horizon)). The receiver fuses the newest copy it has, its age accounted for by prediction with the
double integrator, the command held (:meth:`SplitCIFollowers.predicted_copies`)::

    x_a = F^a x + Σ_{i<a} F^i G u,    P_a = F^a P F^aᵀ + Σ_{i<a} F^i Q F^iᵀ + U_a.

``U_a`` covers the sender's later commands, which the receiver does not know: holding ``u(k - a)`` adds the
error ``Σ_{j=1}^{a-1} F^{a-1-j} G δ_j``, ``δ_j = u(k - a + j) - u(k - a)``. Take each one-step change of a
command to have covariance at most ``σ_Δu² I`` (``broadcast_input_change_std``), correlated across steps in
any way. A sum of m vectors correlated in any way has covariance at most m times the sum of their
covariances (``(Σ X_j)(Σ X_j)ᵀ <= m Σ X_j X_jᵀ``, Cauchy-Schwarz), so ``cov δ_j <= j² σ_Δu² I`` and::

    U_a = (a - 1) σ_Δu² Σ_{j=1}^{a-1} j² F^{a-1-j} G Gᵀ F^{a-1-j}ᵀ      (U_1 = 0: the copy carries its command).

The command change is counted as uncorrelated with the copy's own error and the process noise: a model
assumption (the commands react to the estimates), whose outcome ``tests/test_broadcast_faults.py`` checks
by Monte Carlo.

A predicted copy's whole error counts as possibly correlated with the receiver's (it enters R_d, as a
neighbour's error does). This holds for a leader's copy too, for two reasons. Predicted, it is the leader's
GPS-filter estimate, which carries the errors of earlier fixes (and the process noise since) that the
receiver may already have fused, through earlier copies or through its neighbours. And while no newer copy
arrives the receiver fuses the same copy again at every step, one step older each time: no part of it is
new to the receiver the second time, so none may count as independent (CI stays consistent when the same
estimate is fused twice; a Kalman update would not). Only this step's raw fix, fused once, is an
independent anchor. A measurement whose observer holds no copy (``copy_age = -1``) or only one older than
the horizon is not fused, and is counted (:meth:`SplitCIFollowers.stats`, ``broadcast``). A leader without
a fix this step (a NaN row of ``gps_r``) broadcasts its GPS filter's prediction, all of it dependent; a
measurement of it that would use this step's copy has no fix to be anchored on and is left out (counted,
``measurements.unanchored``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import models
from estimator.base import Estimate, InitialState, Motion
from estimator.covariance import gate_threshold, nis_2d
from estimator.leaders import LeaderTracker
from estimator.measurements import Measurements, RangeAzimuth
from estimator.noise import NoiseModel
from estimator.unicycle import check_fixes, check_landmarks, check_relative, check_start, compound, compound_jacobians

KINDS = ("decentralized", "ci")
OMEGAS = (np.arange(40) + 0.5) / 40  # the grid ω is chosen on, in (0, 1)

# On the grid, with u = 1/ω and v = 1/(1 - ω): S = u A + v R_d + C (A = H P_d Hᵀ, C = H P_i Hᵀ + R_i) and
# R1 = v R_d + R_i. Their determinants are linear in the mixed terms m of the pairs below, with the
# coefficients of the rows of _DET_S and _DET_R1 (one row per grid point).
_PAIRS = np.array([(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2), (3, 3), (1, 3)])  # of (A, R_d, C, R_i)
_U, _V = 1.0 / OMEGAS, 1.0 / (1.0 - OMEGAS)
_ZERO, _HALF = np.zeros_like(_U), np.full_like(_U, 0.5)
# inverses of the Vandermonde matrices at u = 0 .. n-1 (increasing powers): _det_pencil and the compiled kernel
_VANDERMONDE_INV = {n: np.linalg.inv(np.vander(np.arange(n, dtype=np.float64), n, increasing=True)) for n in (3, 4)}
_DET_S = np.stack([_U**2 / 2, _V**2 / 2, _HALF, _U * _V, _U, _V, _ZERO, _ZERO], axis=1)  # (G, 8)
_DET_R1 = np.stack([_ZERO, _V**2 / 2, _ZERO, _ZERO, _ZERO, _ZERO, _HALF, _V], axis=1)


def _sym(P: NDArray[np.float64]) -> NDArray[np.float64]:
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _propagate(P_i, P_d, F, Q, split: bool):
    """``F P Fᵀ`` of both parts, the process noise Q joining the independent part (split CI) or, for CI,
    the dependent one (everything counts as possibly correlated)."""
    Ft = np.swapaxes(F, -1, -2)
    if split:
        return _sym(F @ P_i @ Ft + Q), _sym(F @ P_d @ Ft)
    return _sym(F @ P_i @ Ft), _sym(F @ P_d @ Ft + Q)


def fuse(
    x: NDArray[np.float64],
    P_i: NDArray[np.float64],
    P_d: NDArray[np.float64],
    H: NDArray[np.float64],
    y: NDArray[np.float64],
    R_i: NDArray[np.float64],
    R_d: NDArray[np.float64],
    R_fresh: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Split-CI update of M independent agents, each with one 2-D measurement (module docstring).

    Parameters
    ----------
    x : (M, n) float
        Prior states.
    P_i, P_d : (M, n, n) float
        Independent and dependent parts of the prior covariances.
    H : (M, 2, n) float
        Jacobian of each measurement with respect to its agent's state.
    y : (M, 2) float
        Innovations ``z - h(x)`` (angles wrapped).
    R_i, R_d : (M, 2, 2) float
        Independent and dependent parts of each measurement's effective noise (relative to the prior).
    R_fresh : (M, 2, 2) float
        The part of ``R_i`` that is independent of every other agent's estimate too (the sensor's own
        noise): only it stays independent in the posterior. A neighbour's independent error, once fused, is
        shared with that neighbour, so it becomes dependent.

    Returns
    -------
    x, P_i, P_d : the posteriors, shapes as given
    omega : (M,) float
        The ω chosen; 1 (0) where the measurement (the prior) had no dependent part, an exact Kalman update.
    """
    M, n = x.shape
    prior_free = ~P_d.reshape(M, -1).any(axis=1)  # nothing dependent in the prior: ω -> 0 is exact
    meas_free = ~R_d.reshape(M, -1).any(axis=1)  # nothing dependent in the measurement: ω -> 1 is exact
    search = ~(prior_free | meas_free)
    omega = np.where(meas_free, 1.0, 0.0)
    # P1 = P_i + a P_d and R1 = R_i + b R_d, with a = 1/ω and b = 1/(1 - ω) where ω is searched; an exact
    # update has a = b = 1 (the side with no dependent part plays no role)
    if search.all():  # the common case, without the masking below (the same arithmetic)
        best = _best_omega(P_i, P_d, H, R_i, R_d)
        omega, a, b = OMEGAS[best], _U[best], _V[best]
    else:
        a, b = np.ones(M), np.ones(M)
        if search.any():
            best = _best_omega(P_i[search], P_d[search], H[search], R_i[search], R_d[search])
            omega[search], a[search], b[search] = OMEGAS[best], _U[best], _V[best]
    P1 = P_i + a[:, None, None] * P_d
    R1 = R_i + b[:, None, None] * R_d
    PHt = P1 @ np.swapaxes(H, -1, -2)  # (M, n, 2)
    K = PHt @ _inv_2x2(H @ PHt + R1)  # P1 Hᵀ S⁻¹
    I_KH = np.eye(n) - K @ H
    # Joseph form of both parts at once: the independent part keeps only the sensor's own noise, the
    # dependent part takes the rest of P1 (P_d / ω) and of R1; their sum is the Joseph form of (P1, R1)
    parts = np.stack([P_i, P1 - P_i], axis=1)  # (M, 2, n, n)
    noise = np.stack([R_fresh, R1 - R_fresh], axis=1)  # (M, 2, 2, 2)
    A, Kb = I_KH[:, None], K[:, None]
    post = _sym(A @ parts @ np.swapaxes(A, -1, -2) + Kb @ noise @ np.swapaxes(Kb, -1, -2))
    x_post = x + np.einsum("mij,mj->mi", K, y)
    return x_post, post[:, 0], post[:, 1], omega


_SIGN_2x2 = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _inv_2x2(S: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverses of M 2x2 matrices (M, 2, 2) in closed form, ``adj(S) / det S`` (a batched solve costs more)."""
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    return np.swapaxes(S[:, ::-1, ::-1], -1, -2) * _SIGN_2x2 / det[:, None, None]


def _mixed_2x2(X: NDArray[np.float64], Y: NDArray[np.float64]) -> NDArray[np.float64]:
    """``det(X + Y) - det X - det Y`` of 2x2 matrices (..., 2, 2): the bilinear part of the determinant.

    ``det(a X + b Y) = a² det X + a b m(X, Y) + b² det Y``, and ``m(X, X) = 2 det X``. For positive
    semidefinite X and Y, m(X, Y) >= 0, so a determinant of a positive combination is a sum of terms >= 0.
    """
    diagonal = X[..., 0, 0] * Y[..., 1, 1] + X[..., 1, 1] * Y[..., 0, 0]
    return diagonal - X[..., 0, 1] * Y[..., 1, 0] - X[..., 1, 0] * Y[..., 0, 1]


def _det(A: NDArray[np.float64]) -> NDArray[np.float64]:
    """Determinants of 3x3 or 4x4 matrices stored entries first, (n, n, ...), in closed form (LAPACK's
    per-matrix call costs several times more on thousands of small matrices); 4x4 by Laplace expansion along
    the first two rows."""
    n = A.shape[0]
    if n == 3:
        return (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
                - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
                + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))  # fmt: skip
    if n != 4:
        return np.linalg.det(np.moveaxis(A, (0, 1), (-2, -1)))

    def minor(r, j, k):
        return A[r, j] * A[r + 1, k] - A[r, k] * A[r + 1, j]

    top = minor(0, 0, 1) * minor(2, 2, 3) - minor(0, 0, 2) * minor(2, 1, 3) + minor(0, 0, 3) * minor(2, 1, 2)
    return top + minor(0, 1, 2) * minor(2, 0, 3) - minor(0, 1, 3) * minor(2, 0, 2) + minor(0, 2, 3) * minor(2, 0, 1)


def _det_pencil(P_i: NDArray[np.float64], P_d: NDArray[np.float64]) -> NDArray[np.float64]:
    """(G, M) ``det(P_i + P_d / ω)`` on the grid, for M pairs (M, n, n).

    The determinant is a polynomial of degree n in u = 1/ω with coefficients >= 0 (for positive semidefinite
    parts). Its leading coefficient is det P_d; the others come from its values at u = 0, 1, ..., n - 1
    (a Vandermonde solve with a fixed matrix). Then one (G, n + 1) @ (n + 1, M) product gives every grid point.
    """
    n = P_i.shape[-1]
    u = np.arange(n, dtype=np.float64)
    Pi, Pd = np.moveaxis(P_i, 0, -1), np.moveaxis(P_d, 0, -1)  # (n, n, M) views
    lead = _det(Pd)  # (M,)
    values = _det(Pi[:, :, None, :] + u[:, None] * Pd[:, :, None, :])  # (n, M): at u = 0 .. n - 1
    vinv = _VANDERMONDE_INV.get(n)
    if vinv is None:
        vinv = np.linalg.inv(np.vander(u, n, increasing=True))
    low = vinv @ (values - np.outer(u**n, lead))  # (n, M)
    powers = _U[:, None] ** np.arange(n + 1)[None]  # (G, n + 1)
    return powers @ np.vstack([low, lead])


def _best_omega(P_i, P_d, H, R_i, R_d) -> NDArray[np.int64]:
    """Index in :data:`OMEGAS` of the ω minimising det P⁺ for each of M fusions, in closed form per ω.

    The posterior of the optimal gain has ``det P⁺ = det P1 det R1 / det S`` (the matrix determinant lemma on
    ``P⁺⁻¹ = P1⁻¹ + Hᵀ R1⁻¹ H``). ``det P1 = det(P_i + P_d / ω)`` is a polynomial in 1/ω
    (:func:`_det_pencil`; plain CI, ``P_i = 0``: ``det P_d ω⁻ⁿ``). S and R1 are 2x2 sums of fixed matrices
    scaled by 1/ω and 1/(1 - ω), whose determinants are quadratic in 1/ω and 1/(1 - ω) (:func:`_mixed_2x2`).
    So a few closed-form determinants per fusion and small products with the grid serve every ω. A grid
    point whose S or R1 is not positive definite is never chosen.
    """
    factor = _det_pencil(P_i, P_d)  # (G, M)
    Ht = np.swapaxes(H, -1, -2)
    HPH = H[:, None] @ np.stack([P_d, P_i], axis=1) @ Ht[:, None]  # (M, 2, 2, 2)
    mats = np.stack([HPH[:, 0], R_d, HPH[:, 1] + R_i, R_i])  # (4, M, 2, 2): A, R_d, C, R_i
    mixed = _mixed_2x2(mats[_PAIRS[:, 0]], mats[_PAIRS[:, 1]])  # (8, M)
    det_S, det_R1 = _DET_S @ mixed, _DET_R1 @ mixed  # (G, M)
    valid = (det_S > 0) & (det_R1 > 0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ratio = factor * det_R1 / det_S  # det P⁺ up to a factor of the fusion's own
    return np.argmin(np.where(valid, ratio, np.inf), axis=0)


def _waves(
    observer: NDArray[np.int64],
    target: NDArray[np.int64],
    row: NDArray[np.int64],
    fixed: NDArray[np.bool_] | None = None,
) -> list[NDArray[np.int64]]:
    """Measurement indices in waves: a measurement waits until its target has fused its own measurements.

    First the measurements of anchors (leaders: ``row < 0``) and those marked ``fixed`` (fused with an older
    copy of the target, which this step's fusions do not change), then, wave after wave, those whose target
    has nothing left to fuse, so that each observer fuses its targets' estimates of this time, as each target
    broadcasts once it is done. Agents that measure each other in a cycle are fused together in the last wave
    with what they had.
    """
    pending = np.ones(observer.size, dtype=bool)
    waves = []
    while pending.any():
        busy = np.zeros(row.size, dtype=bool)
        busy[observer[pending]] = True  # agents that still have measurements to fuse
        ready = pending & ~busy[target] if fixed is None else pending & (~busy[target] | fixed)
        if not ready.any():  # a cycle: fuse what is left with the current broadcasts
            ready = pending.copy()
        waves.append(np.flatnonzero(ready))
        pending &= ~ready
    return waves


def _rounds(observer: NDArray[np.int64]) -> list[NDArray[np.int64]]:
    """Measurement indices grouped so that no group has an observer twice: the k-th of every observer."""
    order = np.argsort(observer, kind="stable")
    sorted_obs = observer[order]
    first = np.searchsorted(sorted_obs, sorted_obs, side="left")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size) - first
    return [np.flatnonzero(rank == k) for k in range(int(rank.max(initial=-1)) + 1)]


def _copy_prediction(
    dt: float, horizon: int, process_accel_std: float, input_change_std: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """What predicting a broadcast copy by ``a = 0 .. horizon`` steps takes (module docstring).

    Returns
    -------
    Phi : (horizon + 1, 4, 4) float
        ``F^a``.
    Gamma : (horizon + 1, 4, 2) float, [s², s]
        ``Σ_{i<a} F^i G``: the response to the held command.
    Q : (horizon + 1, 4, 4) float, [m², m²/s, m²/s²]
        ``Σ_{i<a} F^i Q F^iᵀ + U_a``: the process noise and the unknown command changes.
    """
    F, G = models.double_integrator(dt)
    Q = models.double_integrator_Q(dt, process_accel_std)
    GG = G @ G.T
    Phi, Gamma = np.empty((horizon + 1, 4, 4)), np.zeros((horizon + 1, 4, 2))
    noise, W = np.zeros((horizon + 1, 4, 4)), np.zeros((horizon + 1, 4, 4))
    Phi[0] = np.eye(4)
    for a in range(1, horizon + 1):  # recursions of the sums (one pass over the ages, in the constructor)
        Phi[a] = F @ Phi[a - 1]
        Gamma[a] = F @ Gamma[a - 1] + G
        noise[a] = F @ noise[a - 1] @ F.T + Q
        W[a] = F @ W[a - 1] @ F.T + (a - 1) ** 2 * GG  # Σ_{j=1}^{a-1} j² F^{a-1-j} G Gᵀ F^{a-1-j}ᵀ
    terms = np.maximum(np.arange(horizon + 1) - 1, 0)[:, None, None]  # a - 1 correlated terms
    return Phi, Gamma, _sym(noise + terms * input_change_std**2 * W)


class SplitCIFollowers:
    """Per-follower double-integrator filters fused by split CI (``decentralized``) or CI (``ci``).

    The :class:`estimator.base.Estimator` of the episode loop. Leaders localise with their own GPS filters
    (:class:`estimator.leaders.LeaderTracker`) and broadcast their latest fix, an anchor whose noise
    ``gps_std² I`` is independent of everything. Broadcasts that arrive late or not at all
    (``RangeAzimuth.copy_age``) are fused as predicted copies (module docstring, "Imperfect communication").

    Parameters
    ----------
    kind : {"decentralized", "ci"}
    n_agents, leader_index, follower_index, dt
        As :class:`estimator.double_integrator.CooperativeEKF`.
    noise : NoiseModel
        As :class:`estimator.double_integrator.CooperativeEKF` (SI units): ``process_accel_std`` [m/s²],
        ``range_std`` [m] (> 0), ``azimuth_std`` [rad], ``gps_std`` [m], ``compass_std`` [rad],
        ``initial_position_std`` [m], ``initial_velocity_std`` [m/s] and ``gate_probability`` (in (0, 1), or
        None: no gate); ``initial_heading_std`` is unused.
    compiled : bool
        Fuse with the compiled kernel (``estimator/split_ci_kernel.py``, the default) or with the numpy
        reference (:meth:`_fuse`); the two agree to rounding (``tests/test_split_ci.py``).
    broadcast_horizon_steps : int
        How many past broadcasts of every agent are kept (>= 0): the oldest copy that can still be fused, in
        steps. 0 (the default): only this step's broadcasts are, and nothing is kept; a measurement with an
        older copy is counted and left out.
    broadcast_input_change_std : float or None
        σ_Δu [m/s²] (>= 0): a bound on the standard deviation, per axis, of the change of an agent's command
        over one step, which sizes the inflation ``U_a`` of a predicted copy (module docstring). Needed when
        ``broadcast_horizon_steps`` > 0.

    Attributes
    ----------
    x : (n_f, 4) float
        Each follower's ``[x, y, vx, vy]``, in ``follower_index`` order.
    P_i, P_d : (n_f, 4, 4) float
        The independent and dependent parts of each follower's covariance.
    used, gated : int
        Measurements fused, and rejected by the gate.
    unanchored, no_copy, expired, stale_fused : int
        Measurements left out: of a leader without a fix this step; without a copy of the target's broadcast;
        with only a copy older than the horizon. Measurements fused with a predicted (older) copy.
    omega : list of (M,) float arrays
        The ω of every fused measurement, one array per fusion round.
    """

    def __init__(
        self,
        kind: str,
        *,
        n_agents: int,
        leader_index: ArrayLike,
        follower_index: ArrayLike,
        dt: float,
        noise: NoiseModel,
        compiled: bool = True,
        broadcast_horizon_steps: int = 0,
        broadcast_input_change_std: float | None = None,
    ) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown filter kind {kind!r}; valid kinds: {', '.join(KINDS)}")
        self.name = kind
        self.compiled = bool(compiled)
        self.n_agents = int(n_agents)
        self.leader_index = np.asarray(leader_index, dtype=np.int64)
        self.follower_index = np.asarray(follower_index, dtype=np.int64)
        if np.sort(np.concatenate([self.leader_index, self.follower_index])).tolist() != list(range(self.n_agents)):
            raise ValueError("leader_index and follower_index must partition the rows 0..n_agents-1")
        self._row = np.full(self.n_agents, -1, dtype=np.int64)  # agent row -> follower position, -1: leader
        self._row[self.follower_index] = np.arange(self.follower_index.size)
        self._dt = models.positive(dt, "dt")
        self._sigma_accel = models.positive(noise.process_accel_std, "process_accel_std", allow_zero=True)
        sr, sa = models.positive(noise.range_std, "range_std"), models.positive(noise.azimuth_std, "azimuth_std")
        self.R = np.diag([sr**2, sa**2])
        self.gps_std = models.positive(noise.gps_std, "gps_std", allow_zero=True)
        self.compass_std = models.positive(noise.compass_std, "compass_std", allow_zero=True)
        self._compass = np.diag([0.0, self.compass_std**2])  # one heading error per observer and scan: dependent
        sp = models.positive(noise.initial_position_std, "initial_position_std")
        sv = models.positive(noise.initial_velocity_std, "initial_velocity_std")
        self._P0_diag = np.array([sp**2, sp**2, sv**2, sv**2])
        self.gate_threshold = gate_threshold(noise.gate_probability)
        self.leaders = LeaderTracker(
            self.leader_index.size, process_accel_std=self._sigma_accel, gps_std=self.gps_std,
            initial_position_std=sp, initial_velocity_std=sv,
        )  # fmt: skip
        horizon = broadcast_horizon_steps
        if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 0:
            raise ValueError(f"broadcast_horizon_steps must be an integer >= 0, got {horizon!r}")
        self.broadcast_horizon_steps = int(horizon)
        if self.broadcast_horizon_steps and broadcast_input_change_std is None:
            raise ValueError("broadcast_input_change_std is needed when broadcast_horizon_steps > 0")
        change = 0.0 if broadcast_input_change_std is None else broadcast_input_change_std
        self.broadcast_input_change_std = models.positive(change, "broadcast_input_change_std", allow_zero=True)
        self._copy_Phi, self._copy_Gamma, self._copy_Q = _copy_prediction(
            self._dt, self.broadcast_horizon_steps, self._sigma_accel, self.broadcast_input_change_std
        )
        self.x: NDArray[np.float64] | None = None

    # ------------------------------------------------------------------------------------------------------
    # Estimator protocol

    def reset(self, initial: InitialState, rng: np.random.Generator) -> None:
        """Draw each follower's start from N(survey, P0) (the same draws as the joint filter), then the leaders'."""
        r0, v0 = np.asarray(initial.r, dtype=np.float64), np.asarray(initial.v, dtype=np.float64)
        F = self.follower_index
        truth = np.concatenate([r0[F], v0[F]], axis=1)
        self.x = truth + (rng.standard_normal(4 * F.size) * np.sqrt(np.tile(self._P0_diag, F.size))).reshape(-1, 4)
        P0 = np.broadcast_to(np.diag(self._P0_diag), (F.size, 4, 4)).copy()
        zero = np.zeros_like(P0)
        # the initial errors are independent; CI counts every error as possibly correlated
        self.P_i, self.P_d = (P0, zero) if self.name == "decentralized" else (zero, P0)
        self.leaders.reset(r0[self.leader_index], v0[self.leader_index], rng)
        self._fix = self.leaders.r.copy()
        self.used = self.gated = 0
        self.unanchored = self.no_copy = self.expired = self.stale_fused = 0
        self._age_sum = self._age_count = self._age_max = 0
        self.omega: list[NDArray[np.float64]] = []
        # the broadcasts of the last ``broadcast_horizon_steps`` steps, a ring indexed by step % horizon
        H, N = self.broadcast_horizon_steps, self.n_agents
        self._sent_x, self._sent_P, self._sent_u = np.zeros((H, N, 4)), np.zeros((H, N, 4, 4)), np.zeros((H, N, 2))
        self._step = 0  # updates since reset: the step of the next update
        empty = np.empty(0, dtype=np.int64)
        self._innovations = (empty, empty, np.empty(0))

    def _check_ready(self) -> None:
        if self.x is None:
            raise RuntimeError("reset() the filter before using it")

    def predict(self, motion: Motion) -> None:
        """Each follower with its own input: ``x⁻ = F x + G u``; ``P_i⁻ = F P_i Fᵀ + Q``, ``P_d⁻ = F P_d Fᵀ``.

        The inputs join the last broadcasts (each agent's command goes out with the estimate it came from).
        """
        self._check_ready()
        u = np.asarray(motion.u, dtype=np.float64)
        if u.shape != (self.n_agents, 2):
            raise ValueError(f"u: expected shape ({self.n_agents}, 2), got {u.shape}")
        F, G = models.double_integrator(motion.dt)
        Q = models.double_integrator_Q(motion.dt, self._sigma_accel)
        self.x = self.x @ F.T + u[self.follower_index] @ G.T
        # process noise is each agent's own: independent (for CI, counted as dependent like everything)
        self.P_i, self.P_d = _propagate(self.P_i, self.P_d, F, Q, self.name == "decentralized")
        self.leaders.predict(u[self.leader_index], motion.dt)
        if self.broadcast_horizon_steps and self._step:
            self._sent_u[(self._step - 1) % self.broadcast_horizon_steps] = u

    def broadcasts(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """What every agent broadcasts now: position (N, 2) [m] and its covariance split (N, 2, 2) [m²].

        Followers: their estimate; leaders: their latest GPS fix, with independent noise ``gps_std² I``, or,
        without a fix this step, their GPS filter's position and its covariance, all of it dependent.
        """
        N, F, L = self.n_agents, self.follower_index, self.leader_index
        p, C_i, C_d = np.empty((N, 2)), np.zeros((N, 2, 2)), np.zeros((N, 2, 2))
        p[F], C_i[F], C_d[F] = self.x[:, :2], self.P_i[:, :2, :2], self.P_d[:, :2, :2]
        p[L], C_i[L] = self._fix, self.gps_std**2 * np.eye(2)
        lost = np.isnan(self._fix).any(axis=1)
        if lost.any():
            p[L[lost]], C_i[L[lost]] = self.leaders.r[lost], 0.0
            C_d[L[lost]] = self.leaders.position_covariances()[lost]
        return p, C_i, C_d

    def predicted_copies(self, target: ArrayLike, age: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Older broadcasts of agents, predicted to the step of the next update (module docstring).

        Within :meth:`update`, to the step being updated.

        Parameters
        ----------
        target : (M,) int
            Agent rows (id order).
        age : (M,) int
            How many steps before that step each copy was broadcast, in ``1 .. broadcast_horizon_steps`` and
            at most the number of updates since ``reset``.

        Returns
        -------
        x : (M, 4) float, [m, m, m/s, m/s]
            ``F^a x + Σ_{i<a} F^i G u`` of the copy's state and command.
        P : (M, 4, 4) float
            ``F^a P F^aᵀ + Σ_{i<a} F^i Q F^iᵀ + U_a``: all of it possibly correlated with the receiver.
        """
        self._check_ready()
        t, a = np.asarray(target, dtype=np.int64), np.asarray(age, dtype=np.int64)
        if t.ndim != 1 or a.shape != t.shape:
            raise ValueError(f"target (M,) and age (M,) expected, got {t.shape} and {a.shape}")
        if np.any((t < 0) | (t >= self.n_agents)):
            raise ValueError(f"target: agent rows in 0..{self.n_agents - 1} expected")
        held = min(self.broadcast_horizon_steps, self._step)
        if np.any((a < 1) | (a > held)):
            raise ValueError(f"age: 1..{held} expected (the broadcasts kept), got {a.min()}..{a.max()}")
        slot = (self._step - a) % self.broadcast_horizon_steps
        Phi = self._copy_Phi[a]
        x = np.einsum("mij,mj->mi", Phi, self._sent_x[slot, t]) + np.einsum(
            "mij,mj->mi", self._copy_Gamma[a], self._sent_u[slot, t]
        )
        P = _sym(Phi @ self._sent_P[slot, t] @ np.swapaxes(Phi, -1, -2) + self._copy_Q[a])
        return x, P

    def _record_broadcasts(self) -> None:
        """Keep what every agent broadcast after this update (its command joins in :meth:`predict`)."""
        H = self.broadcast_horizon_steps
        if H:
            slot, F, L = self._step % H, self.follower_index, self.leader_index
            self._sent_x[slot, F], self._sent_P[slot, F] = self.x, self.P_i + self.P_d
            self._sent_x[slot, L] = np.concatenate([self.leaders.r, self.leaders.v], axis=1)
            self._sent_P[slot, L] = np.kron(self.leaders.P, np.eye(2))  # [p, v] per axis -> [x, y, vx, vy]
            self._sent_u[slot] = 0.0
        self._step += 1

    def _copy_ages(self, rel: RangeAzimuth) -> NDArray[np.int64]:
        M = len(rel)
        if rel.copy_age is None:
            return np.zeros(M, dtype=np.int64)
        age = np.asarray(rel.copy_age)
        if age.dtype.kind not in "iu":
            raise ValueError(f"copy_age: integers expected, got dtype {age.dtype}")
        age = age.astype(np.int64)
        if np.any(age < -1):
            raise ValueError(f"copy_age: >= -1 expected (-1: no copy), got {int(age.min())}")
        return age

    def update(self, measurements: Measurements) -> None:
        """Leaders' fixes into their own filters; each follower fuses its own measurements (module docstring)."""
        self._check_ready()
        L = self.leader_index.size
        fix = np.asarray(measurements.gps_r, dtype=np.float64)
        if fix.shape != (L, 2):
            raise ValueError(f"gps_r: expected ({L}, 2), got {fix.shape}")
        rel = measurements.relative
        age_all = None if rel is None else self._copy_ages(rel)
        self._fix = fix.copy()
        self.leaders.update(fix)
        if rel is None or len(rel) == 0:
            empty = np.empty(0, dtype=np.int64)
            self._innovations = (empty, empty, np.empty(0))
            self._record_broadcasts()
            return
        obs_all, tgt_all = np.asarray(rel.observer, dtype=np.int64), np.asarray(rel.target, dtype=np.int64)
        nis_all = np.full(obs_all.size, np.nan)
        self._innovations = (obs_all.copy(), tgt_all.copy(), nis_all)
        keep = np.flatnonzero(self._row[obs_all] >= 0)  # leaders localise by GPS: their lidars enter no filter
        obs, tgt = obs_all[keep], tgt_all[keep]
        z, age = np.asarray(rel.z, dtype=np.float64)[keep], age_all[keep]
        if np.any(obs == tgt):
            raise ValueError("relative: an agent cannot measure itself (observer == target)")
        no_fix = np.zeros(self.n_agents, dtype=bool)  # leaders without a fix this step
        no_fix[self.leader_index] = np.isnan(self._fix).any(axis=1)
        left_out = [age < 0, age > min(self.broadcast_horizon_steps, self._step), (age == 0) & no_fix[tgt]]
        self.no_copy += int(left_out[0].sum())
        self.expired += int((left_out[1] & ~left_out[0]).sum())
        self.unanchored += int(left_out[2].sum())
        fusable = ~(left_out[0] | left_out[1] | left_out[2])
        if not fusable.all():
            keep, obs, tgt, z, age = keep[fusable], obs[fusable], tgt[fusable], z[fusable], age[fusable]
        self._age_sum += int(age.sum())
        self._age_count += age.size
        self._age_max = max(self._age_max, int(age.max(initial=0)))
        aged = age > 0
        if aged.any():  # the older copies, predicted to now: fixed for this step, every error dependent
            copy_x, copy_P = self.predicted_copies(tgt[aged], age[aged])
            copy_p, copy_C = np.zeros((age.size, 2)), np.zeros((age.size, 2, 2))
            copy_p[aged], copy_C[aged] = copy_x[:, :2], copy_P[:, :2, :2]
        fuse_group = self._fuse_compiled if self.compiled else self._fuse
        for wave in _waves(obs, tgt, self._row, aged if aged.any() else None):
            p_b, Ci_b, Cd_b = self.broadcasts()  # the targets' current estimates
            t = tgt[wave]
            p, Ci, Cd = p_b[t], Ci_b[t], Cd_b[t]
            # a leader's fix is an anchor, independent of the observer; a neighbour's estimate and any
            # predicted copy are not (module docstring)
            neighbour = self._row[t] >= 0
            old = aged[wave]
            if old.any():
                p = np.where(old[:, None], copy_p[wave], p)
                Ci = np.where(old[:, None, None], 0.0, Ci)
                Cd = np.where(old[:, None, None], copy_C[wave], Cd)
                neighbour = neighbour | old
            for group in _rounds(obs[wave]):
                g = wave[group]
                nis_all[keep[g]] = fuse_group(obs[g], z[g], p[group], Ci[group], Cd[group], neighbour[group])
        if aged.any():
            with np.errstate(invalid="ignore"):
                self.stale_fused += int((nis_all[keep[aged]] <= self.gate_threshold).sum())
        self._record_broadcasts()

    def innovations(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
        """The NIS of the last update's relative measurements, in the order they were given.

        Returns
        -------
        observer, target : (M,) int
            Agent rows, as in ``Measurements.relative``.
        nis : (M,) float
            ``yᵀ S⁻¹ y`` (chi-square(2) for a consistent filter; computed before the gate, so a rejected
            measurement has one too); NaN where nothing was computed: a leader's observation (no filter
            here), no copy or an expired one, a leader without a fix.
        """
        self._check_ready()
        observer, target, nis = self._innovations
        return observer.copy(), target.copy(), nis.copy()

    def _fuse_compiled(self, obs, z, p, Ci, Cd, neighbour) -> NDArray[np.float64]:
        """:meth:`_fuse` by the compiled kernel (``estimator/split_ci_kernel.py``), the same arithmetic."""
        from estimator.split_ci_kernel import fuse_round

        M = obs.size
        omega, accept, nis = np.empty(M), np.empty(M, dtype=np.bool_), np.empty(M)
        fuse_round(
            self.x, self.P_i, self.P_d, self._row[obs], np.ascontiguousarray(p), np.ascontiguousarray(Ci),
            np.ascontiguousarray(Cd), np.ascontiguousarray(neighbour), np.ascontiguousarray(z), self.R,
            self._compass, self.name == "ci", self.gate_threshold, OMEGAS, _U, _V, _VANDERMONDE_INV[self.x.shape[1]],
            _DET_S, _DET_R1, _PAIRS, omega, accept, nis,
        )  # fmt: skip
        used = int(accept.sum())
        self.used += used
        self.gated += M - used
        if used:
            self.omega.append(omega[accept])
        return nis

    def _fuse(self, obs, z, p, Ci, Cd, neighbour) -> NDArray[np.float64]:
        """Fuse a round of M measurements (no observer twice) of targets whose copies are given.

        Parameters
        ----------
        obs : (M,) int
            Observer rows.
        z : (M, 2) float, [m, rad]
        p : (M, 2) float, [m]; Ci, Cd : (M, 2, 2) float, [m²]
            The copy of each target's broadcast: position and covariance split.
        neighbour : (M,) bool
            The copy's error may be correlated with the observer's (False: an anchor, this step's fix).

        Returns
        -------
        (M,) float
            The NIS of each measurement.
        """
        k = self._row[obs]
        M = k.size
        h, H_a, H_b = models.range_azimuth_linearized(self.x[k, :2], p)
        y = models.range_azimuth_residual(z, h)
        H = np.zeros((M, 2, 4))
        H[:, :, :2] = H_a
        # the sensor's noise is independent of everything; a neighbour's whole error may be correlated with
        # the observer's prior (the observer fused its earlier broadcasts, and errors persist in time), while
        # an anchor's (a leader's fix) is independent of it
        Hb = H_b[:, None]
        spread = Hb @ np.stack([Ci, Cd], axis=1) @ np.swapaxes(Hb, -1, -2)
        spread_i, spread_d = spread[:, 0], spread[:, 1]
        R_i = self.R + np.where(neighbour[:, None, None], 0.0, spread_i)
        R_d = self._compass + spread_d + np.where(neighbour[:, None, None], spread_i, 0.0)
        R_fresh = np.broadcast_to(self.R, (M, 2, 2))
        P_i, P_d = self.P_i[k], self.P_d[k]
        if self.name == "ci":  # everything counts as possibly correlated (an anchor's error is independent)
            R_d = np.where(neighbour[:, None, None], R_i + R_d, R_d)
            R_i = np.where(neighbour[:, None, None], 0.0, R_i)
            R_fresh = np.zeros((M, 2, 2))
        S = H @ (P_i + P_d) @ np.swapaxes(H, -1, -2) + R_i + R_d
        with np.errstate(invalid="ignore"):
            nis = nis_2d(S, y)
            accept = nis <= self.gate_threshold
        self.used += int(accept.sum())
        self.gated += int(M - accept.sum())
        if not accept.any():
            return nis
        if not accept.all():
            a = np.flatnonzero(accept)
            k, P_i, P_d, H, y, R_i, R_d, R_fresh = k[a], P_i[a], P_d[a], H[a], y[a], R_i[a], R_d[a], R_fresh[a]
        x, P_i_post, P_d_post, omega = fuse(self.x[k], P_i, P_d, H, y, R_i, R_d, R_fresh)
        self.x[k], self.P_i[k], self.P_d[k] = x, P_i_post, P_d_post
        self.omega.append(omega)
        return nis

    def estimate(self) -> Estimate:
        """Every follower's own estimate and position covariance; the leaders' from their GPS filters."""
        self._check_ready()
        N, F, L = self.n_agents, self.follower_index, self.leader_index
        r, v, P = np.empty((N, 2)), np.empty((N, 2)), np.empty((N, 2, 2))
        r[F], v[F], P[F] = self.x[:, :2], self.x[:, 2:], (self.P_i + self.P_d)[:, :2, :2]
        r[L], v[L], P[L] = self.leaders.r, self.leaders.v, self.leaders.position_covariances()
        return Estimate(r, v, P)

    def stats(self) -> dict[str, Any]:
        """Measurements used, gated and left out, the copies of broadcasts they used, and the ω chosen.

        ``measurements``: ``used``, ``gated``, ``unanchored`` (of a leader without a fix this step),
        ``indefinite`` (0: the observer check of the joint filter is not kept); ``broadcast``: ``no_copy``
        and ``expired`` (left out: no copy of the target's broadcast, or only one older than the horizon),
        ``stale_fused`` (fused with a predicted older copy), ``mean_age`` and ``max_age`` [steps] of the
        copies of the measurements offered to the gate (None before any). Every follower's measurement is in
        exactly one of used, gated, unanchored, no_copy and expired.
        """
        omega = np.concatenate(self.omega) if self.omega else np.empty(0)
        return {
            "measurements": {
                "used": int(self.used), "gated": int(self.gated), "indefinite": 0, "unanchored": int(self.unanchored),
            },
            "broadcast": {
                "no_copy": int(self.no_copy),
                "expired": int(self.expired),
                "stale_fused": int(self.stale_fused),
                "mean_age": self._age_sum / self._age_count if self._age_count else None,
                "max_age": int(self._age_max) if self._age_count else None,
            },
            "sigma_max_obs": {"mean": None, "max": None},
            "omega": {
                "mean": float(omega.mean()) if omega.size else None,
                "exact_fraction": float(np.mean((omega == 0.0) | (omega == 1.0))) if omega.size else None,
            },
        }  # fmt: skip


class SplitCIUnicycle:
    """Per-robot unicycle filters fused by split CI (``decentralized``) or CI (``ci``).

    The interface of :class:`estimator.unicycle.UnicycleCL` that the MRCLAM replay and the episode adapter
    use (``reset``, ``predict_increment``, ``update``, ``update_position``, ``poses``,
    ``position_covariances``, ``pose_covariances``, ``x``, ``used``, ``gated``, settable ``landmarks``).
    Subjects ``0..N-1`` are the robots, ``N..N+L-1`` the landmarks (anchors, independent survey error).
    In one :meth:`update` every robot fuses its own measurements, one after another, with what its targets
    broadcast once they have fused theirs (pose position and covariance split; :func:`_waves`).

    Parameters
    ----------
    kind : {"decentralized", "ci"}
    n_robots : int
    landmarks : (L, 2) float, [m], optional
    landmark_cov : (L, 2, 2) float, [m²], optional
    gate_probability : float or None
    """

    def __init__(
        self,
        kind: str,
        *,
        n_robots: int,
        landmarks: ArrayLike | None = None,
        landmark_cov: ArrayLike | None = None,
        gate_probability: float | None,
    ) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown filter kind {kind!r}; valid kinds: {', '.join(KINDS)}")
        self.name = kind
        self.n_robots = int(n_robots)
        if self.n_robots < 1:
            raise ValueError(f"n_robots must be >= 1, got {n_robots!r}")
        self.landmarks, self.landmark_cov = check_landmarks(landmarks, landmark_cov)
        self.gate_threshold = gate_threshold(gate_probability)
        self.X: NDArray[np.float64] | None = None

    def reset(self, x0: ArrayLike, P0: ArrayLike) -> None:
        """Start from poses ``x0`` (N, 3) with covariance ``P0`` (3, 3) or (N, 3, 3), all independent."""
        self.X, P0 = check_start(x0, P0, self.n_robots)
        zero = np.zeros_like(P0)
        self.P_i, self.P_d = (P0, zero) if self.name == "decentralized" else (zero, P0)
        self.used = self.gated = 0
        self.omega: list[NDArray[np.float64]] = []

    def _check_ready(self) -> None:
        if self.X is None:
            raise RuntimeError("reset() the filter before using it")

    @property
    def x(self) -> NDArray[np.float64]:
        """(3N,) stacked poses (as UnicycleCL's state)."""
        self._check_ready()
        return self.X.ravel()

    @property
    def poses(self) -> NDArray[np.float64]:
        self._check_ready()
        return self.X.copy()

    def pose_covariances(self) -> NDArray[np.float64]:
        self._check_ready()
        return self.P_i + self.P_d

    def position_covariances(self) -> NDArray[np.float64]:
        return self.pose_covariances()[:, :2, :2].copy()

    def predict_increment(self, delta: ArrayLike, cov: ArrayLike) -> None:
        """Compound every robot's pose with its odometry increment; its noise is the robot's own."""
        self._check_ready()
        N = self.n_robots
        D, Sig = np.asarray(delta, dtype=np.float64), np.asarray(cov, dtype=np.float64)
        if D.shape != (N, 3) or Sig.shape != (N, 3, 3):
            raise ValueError(f"delta (N, 3) and cov (N, 3, 3) expected with N={N}, got {D.shape}, {Sig.shape}")
        F, G = compound_jacobians(self.X, D)
        self.X = compound(self.X, D)
        Q = G @ Sig @ np.swapaxes(G, 1, 2)
        self.P_i, self.P_d = _propagate(self.P_i, self.P_d, F, Q, self.name == "decentralized")

    def update(self, observer: ArrayLike, target: ArrayLike, z: ArrayLike, R: ArrayLike) -> NDArray[np.bool_]:
        """Range/body-frame bearing measurements ``z`` (M, 2) of ``target`` subjects by ``observer`` robots.

        Returns
        -------
        (M,) bool
            Which measurements passed the gate.
        """
        self._check_ready()
        N = self.n_robots
        obs, tgt, z = check_relative(observer, target, z, N, self.landmarks.shape[0])
        M = obs.size
        R = np.broadcast_to(np.asarray(R, dtype=np.float64), (M, 2, 2))
        accepted = np.zeros(M, dtype=bool)
        L = self.landmarks.shape[0]
        subjects = np.concatenate([np.arange(N), np.full(L, -1)])  # landmarks are anchors
        for wave in _waves(obs, tgt, subjects):
            # what the targets broadcast now: robots' positions and covariance splits, landmarks' surveys
            p_b = np.concatenate([self.X[:, :2], self.landmarks])
            Ci_b = np.concatenate([self.P_i[:, :2, :2], self.landmark_cov])
            Cd_b = np.concatenate([self.P_d[:, :2, :2], np.zeros((L, 2, 2))])
            for group in _rounds(obs[wave]):
                g = wave[group]
                accepted[g] = self._fuse(obs[g], tgt[g], z[g], R[g], p_b, Ci_b, Cd_b)
        return accepted

    def _fuse(self, o, t, z, R, p_b, Ci_b, Cd_b) -> NDArray[np.bool_]:
        h = models.range_bearing(self.X[o], p_b[t])
        H, H_b = models.range_bearing_jacobians(self.X[o], p_b[t])
        y = models.range_azimuth_residual(z, h)
        Hbt = np.swapaxes(H_b, -1, -2)
        R_i, R_d, R_fresh = R + H_b @ Ci_b[t] @ Hbt, H_b @ Cd_b[t] @ Hbt, np.array(R)
        if self.name == "ci":  # a robot neighbour's estimate counts as possibly correlated; landmarks do not
            robot = t < self.n_robots
            R_d = np.where(robot[:, None, None], R_i + R_d, R_d)
            R_i = np.where(robot[:, None, None], 0.0, R_i)
            R_fresh = np.zeros_like(R_fresh)
        accept = self._gate(H, y, o, R_i, R_d)
        if accept.any():
            self._apply(o, accept, H, y, R_i, R_d, R_fresh)
        return accept

    def update_position(self, robot: ArrayLike, z: ArrayLike, R: ArrayLike) -> NDArray[np.bool_]:
        """Absolute position fixes (GPS) ``z`` (M, 2) [m] of ``robot`` rows: independent measurements."""
        self._check_ready()
        rob, z = check_fixes(robot, z, self.n_robots)
        M = rob.size
        R_i = np.broadcast_to(np.asarray(R, dtype=np.float64), (M, 2, 2)).copy()
        accepted = np.zeros(M, dtype=bool)
        for group in _rounds(rob):
            o = rob[group]
            H = np.zeros((o.size, 2, 3))
            H[:, 0, 0] = H[:, 1, 1] = 1.0
            y = z[group] - self.X[o, :2]
            R_d = np.zeros_like(R_i[group])
            accept = self._gate(H, y, o, R_i[group], R_d)
            if accept.any():
                fresh = R_i[group] if self.name == "decentralized" else np.zeros_like(R_d)
                self._apply(o, accept, H, y, R_i[group], R_d, fresh)
            accepted[group] = accept
        return accepted

    def _gate(self, H, y, o, R_i, R_d) -> NDArray[np.bool_]:
        S = H @ (self.P_i[o] + self.P_d[o]) @ np.swapaxes(H, -1, -2) + R_i + R_d
        with np.errstate(invalid="ignore"):
            accept = nis_2d(S, y) <= self.gate_threshold
        self.used += int(accept.sum())
        self.gated += int(accept.size - accept.sum())
        return accept

    def _apply(self, o, accept, H, y, R_i, R_d, R_fresh) -> None:
        a = np.flatnonzero(accept)
        k = o[a]
        x, P_i, P_d, omega = fuse(self.X[k], self.P_i[k], self.P_d[k], H[a], y[a], R_i[a], R_d[a], R_fresh[a])
        x[:, 2] = models.wrap_angle(x[:, 2])
        self.X[k], self.P_i[k], self.P_d[k] = x, P_i, P_d
        self.omega.append(omega)
