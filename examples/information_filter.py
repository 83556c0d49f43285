"""A user's filter: one information-form EKF per follower, neighbours' estimates taken as inflated noise.

Not a copy of a built-in filter. Each follower ``i`` keeps its own state ``x_i = [x, y, vx, vy]`` and
covariance, and nothing about the others: a relative measurement of a neighbour ``j`` is linearised at the
two estimates, and the neighbour's position uncertainty enters as noise,
``R_eff = R + H_j P_j H_jᵀ`` (its GPS noise for a leader). In information form each measurement then adds
``ΔY = H_iᵀ R_eff⁻¹ H_i`` and ``Δy = H_iᵀ R_eff⁻¹ (z - h + H_i x_i)`` to its observer, so all of a step's
measurements are summed (``np.add.at``) before one inversion per follower. It ignores the correlation between
an observer's estimate and its neighbour's (the term split covariance intersection keeps track of), so on a
graph with cycles it can grow overconfident; on paper10's graph, where information flows down from the leaders,
it localises the followers well enough to fly the manoeuvre.

Leaders run the package's GPS filter (``estimator.leaders.LeaderTracker``), as every built-in filter does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimator import models
from estimator.base import Estimate, InitialState, Motion
from estimator.leaders import LeaderTracker
from estimator.measurements import Measurements
from estimator.registry import Capabilities, FilterContext

_STATE = 4  # x, y, vx, vy


class InformationFilter:
    """Per-follower information filters (module docstring); the :class:`estimator.base.Estimator` protocol."""

    name = "information"

    def __init__(self, context: FilterContext) -> None:
        noise = context.noise
        self.n = int(context.n_agents)
        self.L = np.asarray(context.leader_index, dtype=np.int64)
        self.F = np.asarray(context.follower_index, dtype=np.int64)
        self.dt = float(context.dt)
        self.noise = noise
        self.R = np.diag([noise.range_std**2, noise.azimuth_std**2])  # (2, 2) [m^2, rad^2]
        self._col = np.full(self.n, -1, dtype=np.int64)  # agent row -> follower position, -1: a leader
        self._col[self.F] = np.arange(self.F.size)
        self._lead = np.full(self.n, -1, dtype=np.int64)  # agent row -> leader position
        self._lead[self.L] = np.arange(self.L.size)
        self.leaders = LeaderTracker(
            self.L.size, process_accel_std=noise.process_accel_std, gps_std=noise.gps_std,
            initial_position_std=noise.initial_position_std, initial_velocity_std=noise.initial_velocity_std,
        )  # fmt: skip
        self.x: NDArray[np.float64] | None = None  # (F, 4)
        self.P: NDArray[np.float64] | None = None  # (F, 4, 4)
        self._fix = np.full((self.L.size, 2), np.nan)
        self.used = 0

    def reset(self, initial: InitialState, rng: np.random.Generator) -> None:
        sp, sv = self.noise.initial_position_std, self.noise.initial_velocity_std
        sd = np.array([sp, sp, sv, sv])
        start = np.concatenate([initial.r[self.F], initial.v[self.F]], axis=1)
        self.x = start + sd * rng.standard_normal(start.shape)
        self.P = np.broadcast_to(np.diag(sd**2), (self.F.size, _STATE, _STATE)).copy()
        self.leaders.reset(initial.r[self.L], initial.v[self.L], rng)
        self._fix = self.leaders.r.copy()
        self.used = 0

    def update(self, measurements: Measurements) -> None:
        self.leaders.update(measurements.gps_r)
        self._fix = np.asarray(measurements.gps_r, dtype=np.float64)
        z = measurements.relative
        if z is None or not len(z):
            return
        assert self.x is not None and self.P is not None
        obs, tgt = np.asarray(z.observer), np.asarray(z.target)
        o = self._col[obs]
        keep = o >= 0  # a leader's own measurements do not concern these filters
        t_col, t_lead = self._col[tgt], self._lead[tgt]
        p_t = np.where((t_col >= 0)[:, None], self.x[np.maximum(t_col, 0), :2], self._fix[np.maximum(t_lead, 0)])
        keep &= np.isfinite(p_t).all(axis=1)  # a leader without a fix anchors nothing
        if not keep.any():
            return
        o, t_col, p_t, zk = o[keep], t_col[keep], p_t[keep], np.asarray(z.z)[keep]
        C_t = np.where((t_col >= 0)[:, None, None], self.P[np.maximum(t_col, 0), :2, :2],
                       self.noise.gps_std**2 * np.eye(2))  # fmt: skip
        h, H_o, H_t = models.range_azimuth_linearized(self.x[o, :2], p_t)
        R_eff = self.R + H_t @ C_t @ np.swapaxes(H_t, 1, 2)  # (M, 2, 2)
        W = np.linalg.inv(R_eff)
        H = np.zeros((o.size, 2, _STATE))
        H[:, :, :2] = H_o
        Ht_W = np.swapaxes(H, 1, 2) @ W  # (M, 4, 2)
        innovation = models.range_azimuth_residual(zk, h) + np.einsum("mij,mj->mi", H, self.x[o])
        Y = np.linalg.inv(self.P)  # (F, 4, 4) information matrices
        y = np.einsum("fij,fj->fi", Y, self.x)
        np.add.at(Y, o, Ht_W @ H)
        np.add.at(y, o, np.einsum("mij,mj->mi", Ht_W, innovation))
        touched = np.unique(o)
        self.P[touched] = np.linalg.inv(Y[touched])
        self.P[touched] = 0.5 * (self.P[touched] + np.swapaxes(self.P[touched], 1, 2))
        self.x[touched] = np.einsum("fij,fj->fi", self.P[touched], y[touched])
        self.used += int(o.size)

    def estimate(self) -> Estimate:
        assert self.x is not None and self.P is not None, "reset() the filter before using it"
        r, v, P = np.empty((self.n, 2)), np.empty((self.n, 2)), np.empty((self.n, 2, 2))
        r[self.F], v[self.F], P[self.F] = self.x[:, :2], self.x[:, 2:], self.P[:, :2, :2]
        r[self.L], v[self.L], P[self.L] = self.leaders.r, self.leaders.v, self.leaders.position_covariances()
        return Estimate(r, v, P)

    def predict(self, motion: Motion) -> None:
        assert self.x is not None and self.P is not None
        dt, sa = motion.dt, self.noise.process_accel_std
        A = np.eye(_STATE)
        A[0, 2] = A[1, 3] = dt
        G = np.zeros((_STATE, 2))
        G[0, 0] = G[1, 1] = 0.5 * dt**2
        G[2, 0] = G[3, 1] = dt
        u = np.asarray(motion.u)[self.F]
        self.x = self.x @ A.T + u @ G.T
        self.P = A @ self.P @ A.T + sa**2 * (G @ G.T)
        self.leaders.predict(np.asarray(motion.u)[self.L], dt)

    def stats(self) -> dict[str, Any]:
        return {"measurements": {"used": self.used, "gated": 0}}


def make(context: FilterContext) -> InformationFilter:
    """Per-follower information filters with neighbours' uncertainty as noise (``examples/information_filter.py``)."""
    return InformationFilter(context)


# What it can do beyond the protocol: a covariance (NEES, ellipses) and nothing else, the defaults. Said
# explicitly, as a user's plug-in would.
make.capabilities = Capabilities(keeps_covariance=True)  # type: ignore[attr-defined]
make.motion_models = ("double_integrator",)  # type: ignore[attr-defined]
