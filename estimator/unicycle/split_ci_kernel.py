"""The per-robot split-CI (and CI) fusion of one round of range/bearing measurements of unicycle poses, compiled.

:class:`estimator.unicycle.split_ci.SplitCIUnicycle` fuses a round (no fuser twice) with :func:`fuse_round`:
the geometry and Jacobians of each fusion, forward (the observer fuses the target's broadcast) or reverse (the
measured robot fuses the observer's broadcast pose, heading included), the spreads of the source's covariance
parts, the gate, the ω search and the Joseph update of both parts, written into the filter's arrays in place.
It is the arithmetic of that class's numpy path (``_fuse``, ``_gate``, ``_apply`` and
:func:`estimator.split_ci_common.fuse`, kept as the reference and selected with ``compiled=False``), written as a
loop over fusions with the 2x3 and 3x3 algebra unrolled by numba: in a replay almost every call fuses one or two
measurements, and numpy's per-call overhead (a few µs per operation) was most of the filter's cost.

The ω search evaluates :func:`estimator.split_ci_common._best_omega`'s score in the same order of operations
(closed-form 3x3 determinants, the Vandermonde solve, the grid's powers of 1/ω given by the caller), so both
paths pick the same grid point and agree to rounding (``tests/test_unicycle_split_ci_kernel.py``).

:func:`predict` is the filter's prediction (odometry compounding and the propagation of both covariance parts),
compiled for the same reason.

Compiled on first use (a few seconds) and cached as :func:`estimator.numba_jit.jit_cached` does.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.double_integrator.split_ci_kernel import _joseph, _mixed, _wrap
from estimator.numba_jit import jit_cached as _jit


@_jit
def _det3(A):
    """Determinant of a 3x3 matrix, the expression of ``estimator.split_ci_common._det`` (the same rounding)."""
    return (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
            - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
            + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))  # fmt: skip


@_jit
def _sandwich(H, C, out):
    """out = (H C) Hᵀ for a 2x3 H and a 3x3 C (numpy's order: the product with C first)."""
    for i in range(2):
        h0 = H[i, 0] * C[0, 0] + H[i, 1] * C[1, 0] + H[i, 2] * C[2, 0]
        h1 = H[i, 0] * C[0, 1] + H[i, 1] * C[1, 1] + H[i, 2] * C[2, 1]
        h2 = H[i, 0] * C[0, 2] + H[i, 1] * C[1, 2] + H[i, 2] * C[2, 2]
        for j in range(2):
            out[i, j] = h0 * H[j, 0] + h1 * H[j, 1] + h2 * H[j, 2]


@_jit
def _best_omega(Pi, Pd, A, C, Ri, Rd, U, vinv, powers, det_s, det_r1, pairs, mats, mixed, B, values, coef):
    """Index of the grid's ω minimising det P⁺ (``estimator.split_ci_common._best_omega``, its arithmetic),
    given ``A = H P_d Hᵀ`` and ``C = H P_i Hᵀ``; the rest are scratch arrays."""
    n = 3
    for q in range(n):  # det(P_i + u P_d) at u = 0 .. n - 1 (_det_pencil)
        for i in range(n):
            for j in range(n):
                B[i, j] = Pi[i, j] + float(q) * Pd[i, j]
        values[q] = _det3(B)
    lead = _det3(Pd)
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += vinv[i, j] * (values[j] - float(j) ** n * lead)
        coef[i] = s
    coef[n] = lead
    for i in range(2):
        for j in range(2):
            mats[0, i, j] = A[i, j]
            mats[1, i, j] = Rd[i, j]
            mats[2, i, j] = C[i, j] + Ri[i, j]
            mats[3, i, j] = Ri[i, j]
    for p in range(8):
        mixed[p] = _mixed(mats[pairs[p, 0]], mats[pairs[p, 1]])
    best = 0
    best_val = np.inf
    for g in range(U.size):
        dS = 0.0
        dR = 0.0
        for p in range(8):
            dS += det_s[g, p] * mixed[p]
            dR += det_r1[g, p] * mixed[p]
        if dS > 0.0 and dR > 0.0:  # a grid point whose S or R1 is not positive definite is never chosen
            f = 0.0
            for i in range(n + 1):
                f += powers[g, i] * coef[i]
            r = f * dR / dS
            if r != r:  # NaN: np.argmin takes the first one
                return g
            if r < best_val:
                best_val = r
                best = g
    return best


@_jit
def fuse_round(
    X, P_i, P_d, members, fuser, source, rev, row, z, R, bX, bPi, bPd, landmarks, landmark_cov, shared, held,
    ci, gate, omegas, U, V, vinv, powers, det_s, det_r1, pairs, omega_out, accept_out,
):  # fmt: skip
    """Fuse the fusions ``members`` of an update (fusers all distinct) into ``X``, ``P_i``, ``P_d`` in place.

    Parameters
    ----------
    X : (N, 3) float; P_i, P_d : (N, 3, 3) float
        The robots' poses and covariance parts, updated in place at the fusers' rows.
    members : (K,) int
        The round's fusions, indices into ``fuser``, ``source``, ``rev`` and ``row``.
    fuser, source : (F,) int
        The robot that fuses and the subject whose broadcast it fuses (``>= N``: landmark ``source - N``).
    rev : (F,) bool
        The fuser is the measurement's subject and the source its observer, whose broadcast pose (heading
        included) the measurement depends on; False: the fuser observed the source.
    row : (F,) int
        The measurement of each fusion, a row of ``z`` and ``R``.
    z : (M, 2) float; R : (M, 2, 2) float
        Range [m] and body-frame bearing [rad], and the sensor's noise.
    bX, bPi, bPd : (N, 3), (N, 3, 3) float
        The robots' broadcasts of the wave (a copy made at its start).
    landmarks : (L, 2) float; landmark_cov : (L, 2, 2) float
        The landmarks' surveyed positions and survey covariances (independent).
    shared, held : (K,) bool
        The source's copy may carry the fuser's own current independent part (it then joins the dependent part
        once the gate lets the measurement in); the fuser's estimate may carry the source's independent part
        (which then counts as dependent).
    ci : bool
        Plain CI: a robot source's whole error counts as dependent, and no sensor noise stays independent.
    gate : float
        NIS threshold (inf: no gate).
    omegas, U, V : (G,) float
        The ω grid, 1/ω and 1/(1 - ω).
    vinv : (3, 3) float; powers : (G, 4) float
        Inverse of the Vandermonde matrix at u = 0, 1, 2 (increasing powers) and ``U[:, None] ** [0, 1, 2, 3]``.
    det_s, det_r1 : (G, 8) float; pairs : (8, 2) int
        As ``estimator.split_ci_common.DET_S``, ``DET_R1`` and ``PAIRS``.
    omega_out : (K,) float; accept_out : (K,) bool
        Written: the ω chosen (NaN where gated; 1, or 0, for an exact update) and whether the gate let the
        measurement in.
    """
    N = X.shape[0]
    n = 3
    # scratch, allocated once per round
    H = np.zeros((2, n))
    Hs = np.zeros((2, n))
    sq = np.empty((9, n, n))
    Ci, Cd, Pi, Pd, P1, Pd1, I_KH, tmp, new_i = sq[0], sq[1], sq[2], sq[3], sq[4], sq[5], sq[6], sq[7], sq[8]
    new_d = np.empty((n, n))
    two = np.empty((12, 2, 2))
    si, sd, Ri, Rd, Rf, A, C, S, R1, Rd1, S1, Sinv = (two[0], two[1], two[2], two[3], two[4], two[5], two[6],
                                                       two[7], two[8], two[9], two[10], two[11])  # fmt: skip
    mats = np.empty((4, 2, 2))
    mixed = np.empty(8)
    B = np.empty((n, n))
    values = np.empty(n)
    coef = np.empty(n + 1)
    PHt = np.empty((n, 2))
    K = np.empty((n, 2))
    for q in range(members.size):
        f = members[q]
        o = fuser[f]
        t = source[f]
        r = rev[f]
        mz = row[f]
        robot = t < N
        # the source's broadcast: a robot's pose and covariance parts, or a landmark's survey (no heading)
        if robot:
            sx = bX[t, 0]
            sy = bX[t, 1]
            sth = bX[t, 2]
            for i in range(n):
                for j in range(n):
                    Ci[i, j] = bPi[t, i, j]
                    Cd[i, j] = bPd[t, i, j]
        else:
            lm = t - N
            sx = landmarks[lm, 0]
            sy = landmarks[lm, 1]
            sth = 0.0
            for i in range(n):
                for j in range(n):
                    Ci[i, j] = landmark_cov[lm, i, j] if i < 2 and j < 2 else 0.0
                    Cd[i, j] = 0.0
        # the measurement's observer pose and target point: forward, the fuser's pose and the source's
        # position; reverse, the source's broadcast pose and the fuser's position
        if r:
            ox, oy, oth, px, py = sx, sy, sth, X[o, 0], X[o, 1]
        else:
            ox, oy, oth, px, py = X[o, 0], X[o, 1], X[o, 2], sx, sy
        dx = px - ox
        dy = py - oy
        rho2 = dx * dx + dy * dy
        rho = math.sqrt(rho2)
        y0 = z[mz, 0] - rho
        y1 = _wrap(z[mz, 1] - _wrap(_wrap(math.atan2(dy, dx)) - oth))
        # H_pose = [H_a, (0, -1)ᵀ] on the observer's pose, H_pt = [-H_a, 0] on the target's point; the fuser's
        # Jacobian is the one of its own role, the source's the other
        a00, a01, a10, a11 = -dx / rho, -dy / rho, dy / rho2, -dx / rho2
        Hp, Ht = (Hs, H) if r else (H, Hs)
        Hp[0, 0], Hp[0, 1], Hp[0, 2], Hp[1, 0], Hp[1, 1], Hp[1, 2] = a00, a01, 0.0, a10, a11, -1.0
        Ht[0, 0], Ht[0, 1], Ht[0, 2], Ht[1, 0], Ht[1, 1], Ht[1, 2] = -a00, -a01, 0.0, -a10, -a11, 0.0
        _sandwich(Hs, Ci, si)
        _sandwich(Hs, Cd, sd)
        # a robot neighbour's independent part is independent of the fuser's prior unless the prior carries it
        hd = held[q]
        for i in range(2):
            for j in range(2):
                if hd:
                    Ri[i, j] = R[mz, i, j]
                    Rd[i, j] = sd[i, j] + si[i, j]
                else:
                    Ri[i, j] = R[mz, i, j] + si[i, j]
                    Rd[i, j] = sd[i, j]
                # the sensor's noise stays independent in the observer's posterior only
                Rf[i, j] = 0.0 if r or ci else R[mz, i, j]
                if ci and robot:  # a robot neighbour's estimate counts as possibly correlated
                    Rd[i, j] = Ri[i, j] + Rd[i, j]
                    Ri[i, j] = 0.0
        for i in range(n):
            for j in range(n):
                Pi[i, j] = P_i[o, i, j]
                Pd[i, j] = P_d[o, i, j]
                B[i, j] = Pi[i, j] + Pd[i, j]
        _sandwich(H, B, S)
        for i in range(2):
            for j in range(2):
                S[i, j] = S[i, j] + Ri[i, j] + Rd[i, j]
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        quad = S[1, 1] * y0**2 - (S[0, 1] + S[1, 0]) * y0 * y1 + S[0, 0] * y1**2
        if not quad / det <= gate:  # NaN fails too
            accept_out[q] = False
            omega_out[q] = np.nan
            continue
        accept_out[q] = True
        if shared[q]:  # the fuser's own independent part came back with the copy: it is dependent now
            for i in range(n):
                for j in range(n):
                    Pd[i, j] = Pd[i, j] + Pi[i, j]
                    Pi[i, j] = 0.0
        prior_free = True
        for i in range(n):
            for j in range(n):
                if Pd[i, j] != 0.0:
                    prior_free = False
        meas_free = Rd[0, 0] == 0.0 and Rd[0, 1] == 0.0 and Rd[1, 0] == 0.0 and Rd[1, 1] == 0.0
        a = 1.0
        b = 1.0
        if meas_free:
            omega_out[q] = 1.0
        elif prior_free:
            omega_out[q] = 0.0
        else:
            _sandwich(H, Pd, A)
            _sandwich(H, Pi, C)
            best = _best_omega(Pi, Pd, A, C, Ri, Rd, U, vinv, powers, det_s, det_r1, pairs, mats, mixed, B,
                               values, coef)  # fmt: skip
            omega_out[q] = omegas[best]
            a = U[best]
            b = V[best]
        # the update with P1 = P_i + a P_d, R1 = R_i + b R_d (estimator.split_ci_common.fuse)
        for i in range(n):
            for j in range(n):
                P1[i, j] = Pi[i, j] + a * Pd[i, j]
                Pd1[i, j] = P1[i, j] - Pi[i, j]
        for i in range(2):
            for j in range(2):
                R1[i, j] = Ri[i, j] + b * Rd[i, j]
                Rd1[i, j] = R1[i, j] - Rf[i, j]
        for i in range(n):
            for j in range(2):
                PHt[i, j] = P1[i, 0] * H[j, 0] + P1[i, 1] * H[j, 1] + P1[i, 2] * H[j, 2]
        for i in range(2):
            for j in range(2):
                S1[i, j] = H[i, 0] * PHt[0, j] + H[i, 1] * PHt[1, j] + H[i, 2] * PHt[2, j] + R1[i, j]
        d1 = S1[0, 0] * S1[1, 1] - S1[0, 1] * S1[1, 0]
        Sinv[0, 0] = S1[1, 1] / d1
        Sinv[1, 1] = S1[0, 0] / d1
        Sinv[0, 1] = -S1[0, 1] / d1
        Sinv[1, 0] = -S1[1, 0] / d1
        for i in range(n):
            for j in range(2):
                K[i, j] = PHt[i, 0] * Sinv[0, j] + PHt[i, 1] * Sinv[1, j]
        for i in range(n):
            for j in range(n):
                I_KH[i, j] = (1.0 if i == j else 0.0) - (K[i, 0] * H[0, j] + K[i, 1] * H[1, j])
        _joseph(I_KH, Pi, K, Rf, tmp, new_i, n)
        _joseph(I_KH, Pd1, K, Rd1, tmp, new_d, n)
        for i in range(n):
            X[o, i] += K[i, 0] * y0 + K[i, 1] * y1
            for j in range(n):
                P_i[o, i, j] = new_i[i, j]
                P_d[o, i, j] = new_d[i, j]
        X[o, 2] = _wrap(X[o, 2])


@_jit
def predict(X, P_i, P_d, D, Sig, split):
    """:meth:`estimator.unicycle.split_ci.SplitCIUnicycle.predict_increment` in place, the arithmetic of its
    numpy path (``compound``, ``compound_jacobians`` and ``estimator.split_ci_common.propagate``): every pose
    compounded with its odometry increment ``D`` (N, 3) of noise ``Sig`` (N, 3, 3), which joins the
    independent part (``split``) or, for CI, the dependent one."""
    n = 3
    F = np.eye(n)
    G = np.zeros((n, n))
    G[2, 2] = 1.0
    Q = np.empty((n, n))
    tmp = np.empty((n, n))
    out = np.empty((n, n))
    for k in range(X.shape[0]):
        c = math.cos(X[k, 2])
        s = math.sin(X[k, 2])
        F[0, 2] = -(s * D[k, 0] + c * D[k, 1])
        F[1, 2] = c * D[k, 0] - s * D[k, 1]
        G[0, 0] = c
        G[1, 1] = c
        G[0, 1] = -s
        G[1, 0] = s
        X[k, 0] = X[k, 0] + c * D[k, 0] - s * D[k, 1]
        X[k, 1] = X[k, 1] + s * D[k, 0] + c * D[k, 1]
        X[k, 2] = _wrap(X[k, 2] + D[k, 2])
        _product(G, Sig[k], Q, tmp)  # G Σ Gᵀ
        for part in range(2):
            P = P_i[k] if part == 0 else P_d[k]
            _product(F, P, out, tmp)
            if (part == 0) == split:
                for i in range(n):
                    for j in range(n):
                        out[i, j] += Q[i, j]
            for i in range(n):
                for j in range(n):
                    P[i, j] = 0.5 * (out[i, j] + out[j, i])


@_jit
def _product(A, P, out, tmp):
    """out = (A P) Aᵀ of 3x3 matrices."""
    for i in range(3):
        for j in range(3):
            tmp[i, j] = A[i, 0] * P[0, j] + A[i, 1] * P[1, j] + A[i, 2] * P[2, j]
    for i in range(3):
        for j in range(3):
            out[i, j] = tmp[i, 0] * A[j, 0] + tmp[i, 1] * A[j, 1] + tmp[i, 2] * A[j, 2]
