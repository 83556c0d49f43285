"""The per-follower split-CI (and CI) fusion of one round of range/azimuth measurements, compiled.

:class:`estimator.double_integrator.split_ci.SplitCIFollowers` fuses a round (no observer twice) of M
measurements with :func:`fuse_round`. It is the same arithmetic as the numpy path of that class (``_fuse``
and :func:`estimator.split_ci_common.fuse`, kept as the reference and selected with ``compiled=False``),
written as a loop over measurements with 2x2 and n x n algebra unrolled by numba: numpy spends about 1 µs per
small matrix per operation on a stack of thousands, which made the fusion rounds 80% of a 1,000-follower step.
``tests/test_split_ci.py`` runs both paths on the same measurements; they agree to rounding.

:func:`holdings_wave` and :func:`holdings_fused` are the compiled bookkeeping of
:class:`estimator.split_ci_common.Holdings` (whose estimates carry whose independent parts, for cycles): integer
work, the same stamps as its numpy path (``tests/test_split_ci_cycles.py``).

The kernel is compiled on first use (a few seconds) and cached next to this file, or in the user's cache
folder (``cache=True``); where neither can be written (a read-only install run by a user without a home),
numba refuses to cache and each process compiles it again instead.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.numba_jit import jit_cached as _jit


@_jit
def _wrap(a):
    return np.mod(a + np.pi, 2.0 * np.pi) - np.pi


@_jit
def _det(A, n, M):
    """Determinant of the leading n x n block of A by Gaussian elimination with partial pivoting, in the
    scratch M (at least n x n: no allocation per call, five calls per fusion)."""
    for i in range(n):
        for j in range(n):
            M[i, j] = A[i, j]
    det = 1.0
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(M[r, c]) > abs(M[p, c]):
                p = r
        if M[p, c] == 0.0:
            return 0.0
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            det = -det
        det *= M[c, c]
        for r in range(c + 1, n):
            f = M[r, c] / M[c, c]
            for j in range(c, n):
                M[r, j] -= f * M[c, j]
    return det


@_jit
def _mixed(X, Y):
    return X[0, 0] * Y[1, 1] + X[1, 1] * Y[0, 0] - X[0, 1] * Y[1, 0] - X[1, 0] * Y[0, 1]


@_jit
def _sandwich(Ha, C, out):
    """out = Ha C Haᵀ of 2x2 matrices (C may be the leading block of a larger one)."""
    for i in range(2):
        for j in range(2):
            s = 0.0
            for a in range(2):
                for b in range(2):
                    s += Ha[i, a] * C[a, b] * Ha[j, b]
            out[i, j] = s


@_jit
def _joseph(A, P, K, R, tmp, out, n):
    """out = sym(A P Aᵀ + K R Kᵀ) for n x n A and P, n x 2 K and 2 x 2 R."""
    for i in range(n):
        for j in range(n):
            s = 0.0
            for q in range(n):
                s += A[i, q] * P[q, j]
            tmp[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for q in range(n):
                s += tmp[i, q] * A[j, q]
            for a in range(2):
                for b in range(2):
                    s += K[i, a] * R[a, b] * K[j, b]
            out[i, j] = s
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (out[i, j] + out[j, i])
            out[i, j] = v
            out[j, i] = v


@_jit
def fuse_round(
    x, P_i, P_d, rows, p_b, Ci_b, Cd_b, neighbour, shared, z, R, compass, ci, gate, omegas, U, V, vinv, det_s,
    det_r1, pairs, omega_out, accept_out, nis_out,
):  # fmt: skip
    """Fuse M measurements (observers all distinct) into ``x``, ``P_i``, ``P_d`` in place.

    Parameters
    ----------
    x : (F, n) float; P_i, P_d : (F, n, n) float
        The followers' states and covariance parts, updated in place at ``rows``.
    rows : (M,) int
        Follower position of each measurement's observer.
    p_b : (M, 2) float; Ci_b, Cd_b : (M, 2, 2) float
        The copy of the target's broadcast each measurement is fused with: position and its independent and
        dependent covariance parts.
    neighbour : (M,) bool
        The copy's error may be correlated with the observer's (a follower's estimate, or any predicted older
        copy); False: an anchor, a leader's fix of this step.
    shared : (M,) bool
        The copy may carry the observer's own current independent part: once the gate lets the measurement
        in, that part joins the dependent one before the update (``estimator.split_ci_common``, "Cycles").
    z : (M, 2) float
        Range [m] and world-frame azimuth [rad].
    R, compass : (2, 2) float
        The sensor's noise and the dependent heading-noise term.
    ci : bool
        Plain CI (everything but an anchor's error counts as dependent).
    gate : float
        NIS threshold (inf: no gate).
    omegas, U, V : (G,) float
        The ω grid, 1/ω and 1/(1 - ω).
    vinv : (n, n) float
        Inverse of the Vandermonde matrix at u = 0 .. n-1 (increasing powers).
    det_s, det_r1 : (G, 8) float; pairs : (8, 2) int
        As ``estimator.split_ci_common.DET_S``, ``DET_R1`` and ``PAIRS``.
    omega_out : (M,) float; accept_out : (M,) bool; nis_out : (M,) float
        Written: the ω chosen, whether the gate let the measurement in, and its NIS ``yᵀ S⁻¹ y`` (computed
        before the gate, so a rejected measurement has one too).
    """
    n = x.shape[1]
    G = omegas.size
    # scratch, allocated once per round
    mats = np.empty((4, 2, 2))
    two = np.empty((12, 2, 2))
    Ha, si, sd, Ri, Rd, Rf, A, C = two[0], two[1], two[2], two[3], two[4], two[5], two[6], two[7]
    R1, Rd1, S1, Sinv = two[8], two[9], two[10], two[11]
    sq = np.empty((8, n, n))
    B, P1, Pd1, I_KH, tmp, new_i, new_d, elim = sq[0], sq[1], sq[2], sq[3], sq[4], sq[5], sq[6], sq[7]
    PHt = np.empty((n, 2))
    K = np.empty((n, 2))
    values = np.empty(n)
    coef = np.empty(n + 1)
    mixed = np.empty(8)
    for m in range(rows.size):
        k = rows[m]
        dx = p_b[m, 0] - x[k, 0]
        dy = p_b[m, 1] - x[k, 1]
        rho2 = dx * dx + dy * dy
        rho = math.sqrt(rho2)
        y0 = z[m, 0] - rho
        y1 = _wrap(z[m, 1] - _wrap(math.atan2(dy, dx)))
        Ha[0, 0] = -dx / rho
        Ha[0, 1] = -dy / rho
        Ha[1, 0] = dy / rho2
        Ha[1, 1] = -dx / rho2
        _sandwich(Ha, Ci_b[m], si)  # the target's spread (H_b = -H_a: the sign cancels)
        _sandwich(Ha, Cd_b[m], sd)
        nb = neighbour[m]
        for i in range(2):
            for j in range(2):
                if nb:
                    Ri[i, j] = R[i, j]
                    Rd[i, j] = compass[i, j] + sd[i, j] + si[i, j]
                else:
                    Ri[i, j] = R[i, j] + si[i, j]
                    Rd[i, j] = compass[i, j] + sd[i, j]
                Rf[i, j] = R[i, j]
                if ci:
                    if nb:
                        Rd[i, j] += Ri[i, j]
                        Ri[i, j] = 0.0
                    Rf[i, j] = 0.0
        Pi_k = P_i[k]
        Pd_k = P_d[k]
        _sandwich(Ha, Pd_k, A)  # H P_d Hᵀ (H is Ha on the position columns)
        _sandwich(Ha, Pi_k, C)
        S00 = A[0, 0] + C[0, 0] + Ri[0, 0] + Rd[0, 0]
        S01 = A[0, 1] + C[0, 1] + Ri[0, 1] + Rd[0, 1]
        S10 = A[1, 0] + C[1, 0] + Ri[1, 0] + Rd[1, 0]
        S11 = A[1, 1] + C[1, 1] + Ri[1, 1] + Rd[1, 1]
        nis = (S11 * y0 * y0 - (S01 + S10) * y0 * y1 + S00 * y1 * y1) / (S00 * S11 - S01 * S10)
        nis_out[m] = nis
        if not nis <= gate:  # NaN fails too
            accept_out[m] = False
            omega_out[m] = np.nan
            continue
        accept_out[m] = True
        if shared[m]:  # the observer's own independent part came back with the copy: it is dependent now
            for i in range(n):
                for j in range(n):
                    Pd_k[i, j] = Pd_k[i, j] + Pi_k[i, j]
                    Pi_k[i, j] = 0.0
            _sandwich(Ha, Pd_k, A)
            _sandwich(Ha, Pi_k, C)
        prior_free = True
        for i in range(n):
            for j in range(n):
                if Pd_k[i, j] != 0.0:
                    prior_free = False
        meas_free = Rd[0, 0] == 0.0 and Rd[0, 1] == 0.0 and Rd[1, 0] == 0.0 and Rd[1, 1] == 0.0
        a = 1.0
        b = 1.0
        if meas_free:
            omega_out[m] = 1.0
        elif prior_free:
            omega_out[m] = 0.0
        else:
            # det P1 on the grid: a polynomial in u = 1/ω (estimator.split_ci_common._det_pencil)
            for q in range(n):
                for i in range(n):
                    for j in range(n):
                        B[i, j] = Pi_k[i, j] + q * Pd_k[i, j]
                values[q] = _det(B, n, elim)
            lead = _det(Pd_k, n, elim)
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
            for g in range(G):
                dS = 0.0
                dR = 0.0
                for p in range(8):
                    dS += det_s[g, p] * mixed[p]
                    dR += det_r1[g, p] * mixed[p]
                if dS > 0.0 and dR > 0.0:
                    f = coef[n]
                    for i in range(n - 1, -1, -1):  # Horner
                        f = f * U[g] + coef[i]
                    r = f * dR / dS
                    if r < best_val:
                        best_val = r
                        best = g
            omega_out[m] = omegas[best]
            a = U[best]
            b = V[best]
        # the update with P1 = P_i + a P_d, R1 = R_i + b R_d (estimator.split_ci_common.fuse)
        for i in range(n):
            for j in range(n):
                P1[i, j] = Pi_k[i, j] + a * Pd_k[i, j]
                Pd1[i, j] = P1[i, j] - Pi_k[i, j]
        for i in range(2):
            for j in range(2):
                R1[i, j] = Ri[i, j] + b * Rd[i, j]
                Rd1[i, j] = R1[i, j] - Rf[i, j]
        for i in range(n):
            for j in range(2):
                PHt[i, j] = P1[i, 0] * Ha[j, 0] + P1[i, 1] * Ha[j, 1]
        for i in range(2):
            for j in range(2):
                S1[i, j] = Ha[i, 0] * PHt[0, j] + Ha[i, 1] * PHt[1, j] + R1[i, j]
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
                I_KH[i, j] = 1.0 if i == j else 0.0
            for j in range(2):
                I_KH[i, j] -= K[i, 0] * Ha[0, j] + K[i, 1] * Ha[1, j]
        _joseph(I_KH, Pi_k, K, Rf, tmp, new_i, n)
        _joseph(I_KH, Pd1, K, Rd1, tmp, new_d, n)
        for i in range(n):
            x[k, i] += K[i, 0] * y0 + K[i, 1] * y1
            for j in range(n):
                P_i[k, i, j] = new_i[i, j]
                P_d[k, i, j] = new_d[i, j]


@_jit
def holdings_wave(stamps, targets, wave, rows, made, clock):
    """:meth:`estimator.split_ci_common.Holdings.start_wave` compiled: the copies' stamps of the measurements
    ``wave`` into ``rows`` (a copy carries its sender's row, and its own part stamped ``clock``; an anchor,
    target -1, the zero row), the clock into ``made``."""
    W = stamps.shape[1]
    anchors = stamps.shape[0] - 1
    for q in range(wave.size):
        m = wave[q]
        t = targets[m]
        src = anchors if t < 0 else t
        for b in range(W):
            rows[m, b] = stamps[src, b]
        if t >= 0:
            rows[m, t % W] = clock
        made[m] = clock


@_jit
def holdings_fused(stamps, rows, observers, members, accept, shared, last_move, clock):
    """:meth:`estimator.split_ci_common.Holdings.fused` compiled (the same stamps): the observers of the accepted
    and shared ``members`` move (their part starts at ``clock``), then every accepted observer's row takes the
    element-wise maximum with its copy's."""
    W = stamps.shape[1]
    for q in range(members.size):
        if accept[q]:
            m = members[q]
            o = observers[m]
            if shared[q]:
                last_move[o] = clock
            for b in range(W):
                if rows[m, b] > stamps[o, b]:
                    stamps[o, b] = rows[m, b]
