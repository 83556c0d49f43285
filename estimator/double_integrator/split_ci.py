"""The per-follower double-integrator filters fused by split CI or CI (kinds ``decentralized``, ``ci``).

:class:`SplitCIFollowers` is the :class:`estimator.base.Estimator` of the episode loop: one filter per follower,
fused with its neighbours' broadcasts by the step of :mod:`estimator.split_ci_common` (which says what split
CI and CI are, how ω is chosen and the gate), and fusing late or lost broadcasts as predicted copies.

**Imperfect communication** (:class:`SplitCIFollowers` with ``broadcast_horizon_steps`` > 0). Broadcasts
may be lost or late: a measurement then comes with the age ``a`` in steps of the newest copy of its target's
broadcast that the observer holds (``RangeAzimuth.copy_age``, filled by the channel). ``a = 0`` is this
step's broadcast, fused in waves (:func:`estimator.split_ci_common.waves`). A copy of age ``a >= 1`` was
broadcast at step ``k - a`` once its sender had fused that step's measurements, together with the command
``u`` the sender computed from that estimate and applied next; every filter keeps the last
``broadcast_horizon_steps`` broadcasts of every agent (a follower's ``[x, y, vx, vy]`` and ``P_i + P_d``, a
leader's GPS-filter ``[r, v]`` and covariance; memory O(agents x horizon)). The receiver fuses the newest
copy it has, its age accounted for by prediction with the double integrator, the command held
(:meth:`SplitCIFollowers.predicted_copies`)::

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

**Cycles.** Before a follower fuses a copy that may carry its own current independent part (it measures a
neighbour that has fused its earlier broadcasts, directly or through others), that part joins its dependent
part (:mod:`estimator.split_ci_common`, "Cycles"; :class:`estimator.split_ci_common.Holdings` keeps which
estimates carry which followers' parts). A predicted copy is taken to carry what its sender's estimate
carries now (at least what it carried when it was sent: conservative). Nothing moves on an acyclic graph.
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
from estimator.split_ci_common import (
    DET_R1,
    DET_S,
    KINDS,
    OMEGAS,
    PAIRS,
    VANDERMONDE_INV,
    Holdings,
    U,
    V,
    fuse,
    propagate,
    rounds,
    sym,
    waves,
)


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
    return Phi, Gamma, sym(noise + terms * input_change_std**2 * W)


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
        As :class:`estimator.double_integrator.ekf.CooperativeEKF`.
    noise : NoiseModel
        As :class:`estimator.double_integrator.ekf.CooperativeEKF` (SI units): ``process_accel_std`` [m/s²],
        ``range_std`` [m] (> 0), ``azimuth_std`` [rad], ``gps_std`` [m], ``compass_std`` [rad],
        ``initial_position_std`` [m], ``initial_velocity_std`` [m/s] and ``gate_probability`` (in (0, 1), or
        None: no gate); ``initial_heading_std`` is unused.
    compiled : bool
        Fuse with the compiled kernel (``estimator/double_integrator/split_ci_kernel.py``, the default) or with
        the numpy reference (:meth:`_fuse`); the two agree to rounding (``tests/test_split_ci.py``).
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
    holdings : Holdings or None
        Which followers' estimates may carry which followers' current independent parts (``decentralized``;
        follower positions, ``follower_index`` order).
    moved : int
        Fusions before which the observer moved its independent part into its dependent part (cycles).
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
        # CI counts everything as dependent already: nothing to move, nothing to keep
        self.holdings = Holdings(F.size, compiled=self.compiled) if self.name == "decentralized" else None
        self.moved = 0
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
        self.P_i, self.P_d = propagate(self.P_i, self.P_d, F, Q, self.name == "decentralized")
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
        P = sym(Phi @ self._sent_P[slot, t] @ np.swapaxes(Phi, -1, -2) + self._copy_Q[a])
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
        holdings = self.holdings
        if holdings is not None:  # follower positions of observers and targets (-1: a leader)
            holdings.start_step(self._row[obs], self._row[tgt])
        for wave in waves(obs, tgt, self._row, aged if aged.any() else None):
            p_b, Ci_b, Cd_b = self.broadcasts()  # the targets' current estimates
            t = tgt[wave]
            if holdings is not None:  # what the copies carry (a predicted one: what its sender carries now)
                holdings.start_wave(wave)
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
            for group in rounds(obs[wave]):
                g = wave[group]
                # the copies that may carry their observer's own current independent part (a cycle)
                shared = np.zeros(g.size, dtype=bool) if holdings is None else holdings.holds(g)
                nis, accept = fuse_group(obs[g], z[g], p[group], Ci[group], Cd[group], neighbour[group], shared)
                nis_all[keep[g]] = nis
                if holdings is not None:
                    self.moved += holdings.fused(g, accept, shared)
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

    def _fuse_compiled(self, obs, z, p, Ci, Cd, neighbour, shared) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """:meth:`_fuse` by the compiled kernel (``estimator/double_integrator/split_ci_kernel.py``), the same
        arithmetic."""
        from estimator.double_integrator.split_ci_kernel import fuse_round

        M = obs.size
        omega, accept, nis = np.empty(M), np.empty(M, dtype=np.bool_), np.empty(M)
        fuse_round(
            self.x, self.P_i, self.P_d, self._row[obs], np.ascontiguousarray(p), np.ascontiguousarray(Ci),
            np.ascontiguousarray(Cd), np.ascontiguousarray(neighbour), np.ascontiguousarray(shared),
            np.ascontiguousarray(z), self.R,
            self._compass, self.name == "ci", self.gate_threshold, OMEGAS, U, V, VANDERMONDE_INV[self.x.shape[1]],
            DET_S, DET_R1, PAIRS, omega, accept, nis,
        )  # fmt: skip
        used = int(accept.sum())
        self.used += used
        self.gated += M - used
        if used:
            self.omega.append(omega[accept])
        return nis, accept

    def _fuse(self, obs, z, p, Ci, Cd, neighbour, shared) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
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
        shared : (M,) bool
            The copy may carry the observer's own current independent part, which then joins its dependent
            part before the update (:func:`estimator.split_ci_common.fuse`).

        Returns
        -------
        nis : (M,) float
            The NIS of each measurement.
        accept : (M,) bool
            Which passed the gate and were fused.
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
            return nis, accept
        if not accept.all():
            a = np.flatnonzero(accept)
            k, P_i, P_d, H, y, R_i, R_d, R_fresh = k[a], P_i[a], P_d[a], H[a], y[a], R_i[a], R_d[a], R_fresh[a]
            shared = shared[a]
        x, P_i_post, P_d_post, omega = fuse(self.x[k], P_i, P_d, H, y, R_i, R_d, R_fresh, shared)
        self.x[k], self.P_i[k], self.P_d[k] = x, P_i_post, P_d_post
        self.omega.append(omega)
        return nis, accept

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
        exactly one of used, gated, unanchored, no_copy and expired. Split CI adds ``cycles``: ``moves`` (how
        often an observer moved its independent part into its dependent part before fusing a copy that may
        carry it), ``slots`` and ``exact`` (whether every agent had a slot of its own in
        :class:`estimator.split_ci_common.Holdings`, so that no move was a conservative extra).
        """
        # per round, not concatenated: at 10,000 followers the ω of a run are half a GB
        fused = sum(w.size for w in self.omega)
        omega_mean = sum(float(w.sum()) for w in self.omega) / fused if fused else None
        exact = sum(int(np.count_nonzero((w == 0.0) | (w == 1.0))) for w in self.omega) / fused if fused else None
        cycles = {} if self.holdings is None else {"cycles": {
            "moves": int(self.moved), "slots": self.holdings.slots, "exact": self.holdings.exact,
        }}  # fmt: skip
        return cycles | {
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
            "omega": {"mean": omega_mean, "exact_fraction": exact},
        }  # fmt: skip
