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

Both ends
---------
With ``two_way`` (the MRCLAM replay's filters) a robot-to-robot measurement is fused at both of its ends:
by the observer with the target's broadcast position, and by the subject with the observer's broadcast pose,
the measurement having been sent to it as a message. The bearing is in the observer's frame, so in the
subject's fusion the observer's heading uncertainty joins the noise (``R + H_o C_o H_oᵀ`` with ``H_o`` the
2x3 Jacobian in the observer's pose). The two fusions share the sensor's noise: it stays independent in the
observer's posterior and counts as dependent in the subject's, and :class:`Holdings` records the subject's
fusion like any other, so that later fusions between the two treat what they share as shared. Without this a
robot is corrected only by what it measures itself: a robot that sees no landmark drifts with its heading
(MRCLAM under CoLo's protocol: robot 4 ended 3.9 m off with ANEES 7.6; with both ends 0.13 m). In episodes
followers fuse one way: the communication model there carries broadcasts of estimates, not measurements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import models
from estimator.covariance import gate_threshold, nis_2d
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
    waves,
)
from estimator.unicycle.ekf import (
    check_fixes,
    check_landmarks,
    check_relative,
    check_start,
    compound,
    compound_jacobians,
)

# the grid's powers of 1/ω that split_ci_common._det_pencil evaluates its polynomial with (the same rounding)
_POWERS = np.ascontiguousarray(U[:, None] ** np.arange(4)[None])


@dataclass(frozen=True)
class _Broadcast:
    """What every source broadcasts at the start of a wave: robots their poses and covariance parts, then the
    landmarks their surveyed positions (heading 0, not used) and survey covariances (independent)."""

    pose: NDArray[np.float64]  # (N + L, 3)
    P_i: NDArray[np.float64]  # (N + L, 3, 3)
    P_d: NDArray[np.float64]  # (N + L, 3, 3)


def _mask(value: ArrayLike, M: int, name: str) -> NDArray[np.bool_]:
    out = np.asarray(value)
    if out.shape != (M,) or out.dtype != bool:
        raise ValueError(f"{name}: expected (M,) bool with M={M}, got {out.dtype} {out.shape}")
    return out.copy()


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
    two_way : bool
        Robots fuse the measurements others made of them by default (``subject_fuses`` of :meth:`update`).
    compiled : bool
        Fuse each round (and predict) with the compiled kernels of ``estimator/unicycle/split_ci_kernel.py`` (the
        default) or with the numpy path (``_fuse``, the reference: the same arithmetic,
        ``tests/test_unicycle_split_ci_kernel.py``).
    """

    def __init__(
        self,
        kind: str,
        *,
        n_robots: int,
        landmarks: ArrayLike | None = None,
        landmark_cov: ArrayLike | None = None,
        gate_probability: float | None,
        two_way: bool = False,
        compiled: bool = True,
    ) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown filter kind {kind!r}; valid kinds: {', '.join(KINDS)}")
        self.name = kind
        self.n_robots = int(n_robots)
        if self.n_robots < 1:
            raise ValueError(f"n_robots must be >= 1, got {n_robots!r}")
        self.landmarks, self.landmark_cov = check_landmarks(landmarks, landmark_cov)
        self.gate_threshold = gate_threshold(gate_probability)
        self.two_way = bool(two_way)
        self.compiled = bool(compiled)
        self.X: NDArray[np.float64] | None = None

    def reset(self, x0: ArrayLike, P0: ArrayLike) -> None:
        """Start from poses ``x0`` (N, 3) with covariance ``P0`` (3, 3) or (N, 3, 3), all independent."""
        self.X, P0 = check_start(x0, P0, self.n_robots)
        zero = np.zeros_like(P0)
        self.P_i, self.P_d = (P0, zero) if self.name == "decentralized" else (zero, P0)
        # which robots' estimates carry which robots' current independent parts (CI: everything is dependent)
        self.holdings = Holdings(self.n_robots, compiled=self.compiled) if self.name == "decentralized" else None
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
        if self.compiled:  # new arrays, as the numpy path makes (a caller may hold the old ones)
            from estimator.unicycle.split_ci_kernel import predict

            X, P_i, P_d = self.X.copy(), self.P_i.copy(), self.P_d.copy()
            predict(X, P_i, P_d, np.ascontiguousarray(D), np.ascontiguousarray(Sig), self.name == "decentralized")
            self.X, self.P_i, self.P_d = X, P_i, P_d
            return
        F, G = compound_jacobians(self.X, D)
        self.X = compound(self.X, D)
        Q = G @ Sig @ np.swapaxes(G, 1, 2)
        self.P_i, self.P_d = propagate(self.P_i, self.P_d, F, Q, self.name == "decentralized")

    def update(
        self,
        observer: ArrayLike,
        target: ArrayLike,
        z: ArrayLike,
        R: ArrayLike,
        *,
        observer_fuses: ArrayLike | None = None,
        subject_fuses: ArrayLike | None = None,
    ) -> NDArray[np.bool_]:
        """Range/body-frame bearing measurements ``z`` (M, 2) of ``target`` subjects by ``observer`` robots.

        A measurement can be fused twice, by each end of it (module docstring, "Both ends"): by its observer
        with the target's broadcast, and, for a robot target, by the target with the observer's (the
        measurement sent to it as a message).

        Parameters
        ----------
        observer_fuses : (M,) bool, optional
            Which measurements the observer fuses (default: all); False where the target's broadcast did not
            arrive.
        subject_fuses : (M,) bool, optional
            Which measurements of robots their subjects fuse (default: all when the filter is ``two_way``,
            none otherwise); False where the message did not arrive. Ignored for landmarks.

        Returns
        -------
        (M,) bool
            Which measurements were fused by at least one end (passed its gate).
        """
        self._check_ready()
        N = self.n_robots
        obs, tgt, z = check_relative(observer, target, z, N, self.landmarks.shape[0])
        M = obs.size
        R = np.broadcast_to(np.asarray(R, dtype=np.float64), (M, 2, 2))
        forward = np.ones(M, dtype=bool) if observer_fuses is None else _mask(observer_fuses, M, "observer_fuses")
        reverse = np.full(M, self.two_way) if subject_fuses is None else _mask(subject_fuses, M, "subject_fuses")
        reverse &= tgt < N
        # one fusion per end: the fuser takes the source's broadcast (a robot's pose, or a landmark's survey)
        m = np.concatenate([np.flatnonzero(forward), np.flatnonzero(reverse)])
        rev = np.arange(m.size) >= np.count_nonzero(forward)
        fuser, source = np.where(rev, tgt[m], obs[m]), np.where(rev, obs[m], tgt[m])
        accepted = np.zeros(M, dtype=bool)
        L = self.landmarks.shape[0]
        subjects = np.concatenate([np.arange(N), np.full(L, -1)])  # landmarks are anchors
        if self.compiled:  # the kernel reads the landmarks' surveys itself and the rows of z, R by index
            lm = np.ascontiguousarray(self.landmarks, dtype=np.float64)
            lm_cov = np.ascontiguousarray(self.landmark_cov, dtype=np.float64)
            z, R = np.ascontiguousarray(z), np.ascontiguousarray(R)
        else:
            lm_pose, lm_cov, lm_zero = np.zeros((L, 3)), np.zeros((L, 3, 3)), np.zeros((L, 3, 3))
            lm_pose[:, :2], lm_cov[:, :2, :2] = self.landmarks, self.landmark_cov
        holdings = self.holdings
        if holdings is not None:  # landmarks are anchors (-1)
            holdings.start_step(fuser, subjects[source])
        no = np.zeros(m.size, dtype=bool)  # CI: nothing shared or held
        # one measurement (the common case of a replay): one wave of one round, as waves() and rounds() find
        # (its two ends, if both fuse, wait for each other: a cycle, fused together)
        single = M == 1
        for wave in [np.arange(m.size)] if single else waves(fuser, source, subjects):
            # what the sources broadcast now: robots' poses and covariance splits, landmarks' surveys
            if self.compiled:
                b = self.X.copy(), self.P_i.copy(), self.P_d.copy()
            else:
                b = _Broadcast(np.concatenate([self.X, lm_pose]), np.concatenate([self.P_i, lm_cov]),
                               np.concatenate([self.P_d, lm_zero]))  # fmt: skip
            if holdings is not None:  # what the copies carry
                holdings.start_wave(wave)
            for group in [wave] if single else rounds(fuser[wave]):
                g = wave[group]
                if holdings is None:
                    shared = held = no[: g.size]
                else:
                    shared = holdings.holds(g)  # the copy carries the fuser's own independent part
                    held = holdings.holding(g)  # the fuser's estimate carries the copy's
                if self.compiled:
                    accept = self._fuse_compiled(g, fuser, source, rev, m, z, R, b, lm, lm_cov, shared, held)
                else:
                    accept = self._fuse(fuser[g], source[g], rev[g], z[m[g]], R[m[g]], b, shared, held)
                accepted[m[g]] |= accept
                if holdings is not None:
                    self.moved += holdings.fused(g, accept, shared)
        return accepted

    def _fuse_compiled(self, g, fuser, source, rev, m, z, R, b, lm, lm_cov, shared, held) -> NDArray[np.bool_]:
        """:meth:`_fuse` of the fusions ``g`` by the compiled kernel (``estimator/unicycle/split_ci_kernel.py``,
        the same arithmetic, the same bookkeeping), in one call: ``m`` maps fusions to rows of ``z`` and ``R``,
        ``b`` is the robots' broadcasts (poses and covariance parts), ``lm``, ``lm_cov`` the landmarks'."""
        from estimator.unicycle.split_ci_kernel import fuse_round

        K = g.size
        omega, accept = np.empty(K), np.empty(K, dtype=np.bool_)
        fuse_round(
            self.X, self.P_i, self.P_d, g, fuser, source, rev, m, z, R, *b, lm, lm_cov, shared, held,
            self.name == "ci", self.gate_threshold, OMEGAS, U, V, VANDERMONDE_INV[3], _POWERS, DET_S, DET_R1, PAIRS,
            omega, accept,
        )  # fmt: skip
        used = int(accept.sum())
        self.used += used
        self.gated += K - used
        if used:
            self.omega.append(omega[accept])
        return accept

    def _fuse(self, o, t, rev, z, R, b, shared, held) -> NDArray[np.bool_]:
        """Fusions by robots ``o`` of sources ``t`` (robot or landmark rows), ``rev``: ``o`` is the subject
        of the measurement and ``t`` its observer, whose pose (heading included) the measurement depends on."""
        n = o.size
        r = rev[:, None]
        src = b.pose[t]
        # the measurement's observer pose and target point: forward, o's pose and t's position; reverse, t's
        # broadcast pose and o's position
        h_pose = np.where(r, src, self.X[o])
        h_point = np.where(r, self.X[o, :2], src[:, :2])
        # models.range_bearing and its Jacobians in one pass (H_pose = [-H_point, (0, -1)ᵀ])
        h_az, H_pose2, _ = models.range_azimuth_linearized(h_pose[:, :2], h_point)
        h = np.column_stack([h_az[:, 0], models.wrap_angle(h_az[:, 1] - h_pose[:, 2])])
        H_pose, H_pt = np.zeros((n, 2, 3)), np.zeros((n, 2, 3))
        H_pose[:, :, :2], H_pose[:, 1, 2] = H_pose2, -1.0
        H_pt[:, :, :2] = -H_pose2
        r = rev[:, None, None]
        H, H_src = np.where(r, H_pt, H_pose), np.where(r, H_pose, H_pt)
        # the source's broadcast covariance parts (pose; a landmark's survey, no heading): forward, only its
        # position block enters (H_src has no heading column)
        C_i, C_d = b.P_i[t], b.P_d[t]
        y = models.range_azimuth_residual(z, h)
        Hst = np.swapaxes(H_src, -1, -2)
        # a robot neighbour's independent part is independent of the fuser's prior unless the prior carries it
        spread_i, held = H_src @ C_i @ Hst, held[:, None, None]
        R_i, R_d = R + np.where(held, 0.0, spread_i), H_src @ C_d @ Hst + np.where(held, spread_i, 0.0)
        # the sensor's noise stays independent in the observer's posterior only: the subject shares it with
        # the observer, which fuses the same measurement
        R_fresh = np.where(rev[:, None, None], 0.0, R)
        if self.name == "ci":  # a robot neighbour's estimate counts as possibly correlated; landmarks do not
            robot = (t < self.n_robots)[:, None, None]
            R_d = np.where(robot, R_i + R_d, R_d)
            R_i = np.where(robot, 0.0, R_i)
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
