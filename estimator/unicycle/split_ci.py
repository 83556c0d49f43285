"""The per-robot unicycle filters fused by split CI or CI (kinds ``decentralized``, ``ci``).

:class:`SplitCIUnicycle` keeps one pose filter per robot, with the interface of
:class:`estimator.unicycle.ekf.UnicycleCL` (the MRCLAM replay and the episode adapter use either), and fuses
its measurements of robots and landmarks by the step of :mod:`estimator.split_ci_common`.

Robots measure each other both ways (the MRCLAM team does), so a robot's estimate comes back to it through
its neighbours; :class:`estimator.split_ci_common.Holdings` keeps which robots' estimates carry which robots'
current independent parts (module docstring there, "Cycles"). Before a robot fuses a copy that carries its own
current independent part, that part joins its dependent part; a robot neighbour's independent part counts as
independent only while the observer's estimate does not carry it (it does from the first fusion of that
neighbour on, until the neighbour moves its own); a landmark's survey error is always an anchor's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import models
from estimator.covariance import gate_threshold, nis_2d
from estimator.split_ci_common import KINDS, Holdings, fuse, propagate, rounds, waves
from estimator.unicycle.ekf import (
    check_fixes,
    check_landmarks,
    check_relative,
    check_start,
    compound,
    compound_jacobians,
)


class SplitCIUnicycle:
    """Per-robot unicycle filters fused by split CI (``decentralized``) or CI (``ci``).

    The interface of :class:`estimator.unicycle.ekf.UnicycleCL` that the MRCLAM replay and the episode adapter
    use (``reset``, ``predict_increment``, ``update``, ``update_position``, ``poses``,
    ``position_covariances``, ``pose_covariances``, ``x``, ``used``, ``gated``, settable ``landmarks``).
    Subjects ``0..N-1`` are the robots, ``N..N+L-1`` the landmarks (anchors, independent survey error).
    In one :meth:`update` every robot fuses its own measurements, one after another, with what its targets
    broadcast once they have fused theirs (pose position and covariance split; :func:`estimator.split_ci_common.waves`).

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
        # which robots' estimates carry which robots' current independent parts (CI: everything is dependent)
        self.holdings = Holdings(self.n_robots) if self.name == "decentralized" else None
        self.moved = 0  # fusions before which the observer moved its independent part (cycles)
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
        self.P_i, self.P_d = propagate(self.P_i, self.P_d, F, Q, self.name == "decentralized")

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
        holdings = self.holdings
        if holdings is not None:  # landmarks are anchors (-1)
            holdings.start_step(obs, subjects[tgt])
        for wave in waves(obs, tgt, subjects):
            # what the targets broadcast now: robots' positions and covariance splits, landmarks' surveys
            p_b = np.concatenate([self.X[:, :2], self.landmarks])
            Ci_b = np.concatenate([self.P_i[:, :2, :2], self.landmark_cov])
            Cd_b = np.concatenate([self.P_d[:, :2, :2], np.zeros((L, 2, 2))])
            if holdings is not None:  # what the copies carry
                holdings.start_wave(wave)
            for group in rounds(obs[wave]):
                g = wave[group]
                o = obs[g]
                if holdings is None:
                    shared = held = np.zeros(g.size, dtype=bool)
                else:
                    shared = holdings.holds(g)  # the copy carries o's own independent part
                    held = holdings.holding(g)  # o's estimate carries the copy's
                accept = self._fuse(o, tgt[g], z[g], R[g], p_b, Ci_b, Cd_b, shared, held)
                accepted[g] = accept
                if holdings is not None:
                    self.moved += holdings.fused(g, accept, shared)
        return accepted

    def _fuse(self, o, t, z, R, p_b, Ci_b, Cd_b, shared, held) -> NDArray[np.bool_]:
        h = models.range_bearing(self.X[o], p_b[t])
        H, H_b = models.range_bearing_jacobians(self.X[o], p_b[t])
        y = models.range_azimuth_residual(z, h)
        Hbt = np.swapaxes(H_b, -1, -2)
        # a robot neighbour's independent part is independent of the observer's prior unless the prior carries it
        spread_i, held = H_b @ Ci_b[t] @ Hbt, held[:, None, None]
        R_i, R_d = R + np.where(held, 0.0, spread_i), H_b @ Cd_b[t] @ Hbt + np.where(held, spread_i, 0.0)
        R_fresh = np.array(R)
        if self.name == "ci":  # a robot neighbour's estimate counts as possibly correlated; landmarks do not
            robot = t < self.n_robots
            R_d = np.where(robot[:, None, None], R_i + R_d, R_d)
            R_i = np.where(robot[:, None, None], 0.0, R_i)
            R_fresh = np.zeros_like(R_fresh)
        accept = self._gate(H, y, o, R_i, R_d)
        if accept.any():
            self._apply(o, accept, H, y, R_i, R_d, R_fresh, shared)
        return accept

    def update_position(self, robot: ArrayLike, z: ArrayLike, R: ArrayLike) -> NDArray[np.bool_]:
        """Absolute position fixes (GPS) ``z`` (M, 2) [m] of ``robot`` rows: independent measurements."""
        self._check_ready()
        rob, z = check_fixes(robot, z, self.n_robots)
        M = rob.size
        R_i = np.broadcast_to(np.asarray(R, dtype=np.float64), (M, 2, 2)).copy()
        accepted = np.zeros(M, dtype=bool)
        for group in rounds(rob):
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

    def _apply(self, o, accept, H, y, R_i, R_d, R_fresh, shared=None) -> None:
        a = np.flatnonzero(accept)
        k = o[a]
        s = None if shared is None else shared[a]
        x, P_i, P_d, omega = fuse(self.X[k], self.P_i[k], self.P_d[k], H[a], y[a], R_i[a], R_d[a], R_fresh[a], s)
        x[:, 2] = models.wrap_angle(x[:, 2])
        self.X[k], self.P_i[k], self.P_d[k] = x, P_i, P_d
        self.omega.append(omega)
