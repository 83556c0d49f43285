"""Covariance helpers shared by both filter families: the conservative block truncation, 2-D NIS, the gate.

The truncation's derivation is in ``estimator/double_integrator/ekf.py`` (the ``decentralized`` kind); the
unicycle filters use the same bound with 3x3 pose blocks.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2


def gate_threshold(gate_probability: float | None) -> float:
    """The NIS above which a 2-D measurement is rejected: the chi-square(2) quantile of ``gate_probability``.

    ``None`` disables the gate (``inf``); otherwise ``gate_probability`` must be in (0, 1) (ValueError).
    """
    if gate_probability is None:
        return np.inf
    if not 0.0 < float(gate_probability) < 1.0:
        raise ValueError(f"gate_probability must be in (0, 1) or None, got {gate_probability!r}")
    return float(chi2.ppf(float(gate_probability), 2))


def conservative_truncation(P: ArrayLike, keep: ArrayLike, block: int = 4) -> NDArray[np.float64]:
    """Drop the off-diagonal blocks of a covariance not in ``keep`` and inflate the diagonal blocks so that
    the result is an upper bound: ``P' ⪰ P`` in the positive semidefinite (Loewner) order.

    For each dropped pair (i, j) with block ``C = P_ij`` (see the module docstring, ``decentralized``):
    ``L_i⁻¹ C L_j⁻ᵀ = U Σ Vᵀ`` with ``L_i L_iᵀ = P_ii`` (Σ: the canonical correlations of the two blocks),
    ``P'_ii += L_i U Σ Uᵀ L_iᵀ``, ``P'_jj += L_j V Σ Vᵀ L_jᵀ``, ``P'_ij = 0``, every pair computed from
    ``P`` itself. A block that is exactly zero is left alone.

    Parameters
    ----------
    P : (n, n) float
        Symmetric covariance, ``n = n_b · block``; the diagonal blocks of the dropped pairs must be positive
        definite.
    keep : (n_b, n_b) bool
        Symmetric block pattern, True on the diagonal: which blocks of ``P`` are kept.
    block : int
        Size of one block (4 for a follower's ``[x, y, vx, vy]``).

    Returns
    -------
    (n, n) float
        ``P'``: symmetric, zero outside ``keep``, ``P' - P`` positive semidefinite.

    Raises
    ------
    ValueError
        For inconsistent shapes, a ``keep`` that is not symmetric with a True diagonal, or a diagonal block
        that is not positive definite.
    """
    P = np.asarray(P, dtype=np.float64)
    keep = np.asarray(keep, dtype=bool)
    block = int(block)
    if block < 1 or P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] % block:
        raise ValueError(f"P: expected a square matrix of n_b blocks of {block}, got shape {P.shape}")
    n_b = P.shape[0] // block
    if keep.shape != (n_b, n_b) or not np.array_equal(keep, keep.T) or not keep.diagonal().all():
        raise ValueError(f"keep: expected a symmetric ({n_b}, {n_b}) bool pattern with a True diagonal")
    first, second = np.nonzero(np.triu(~keep, 1))
    try:
        return drop_blocks_conservatively(P, first, second, block)
    except np.linalg.LinAlgError:
        raise ValueError("P: a diagonal block of a dropped pair is not positive definite") from None


def drop_blocks_conservatively(
    P: NDArray[np.float64], first: NDArray[np.int64], second: NDArray[np.int64], block: int
) -> NDArray[np.float64]:
    """:func:`conservative_truncation` for the block pairs ``(first[p], second[p])``, ``first < second``.

    Shared with the unicycle filter (``block`` = 3 there); the diagonal blocks involved must be positive
    definite (``numpy.linalg.LinAlgError`` otherwise).
    """
    n_b = P.shape[0] // block
    C = P.reshape(n_b, block, n_b, block)[first, :, second, :]  # (p, block, block)
    nonzero = C.any(axis=(1, 2))
    out = P.copy()
    if not nonzero.any():
        return out
    first, second, C = first[nonzero], second[nonzero], C[nonzero]
    blocks = out.reshape(n_b, block, n_b, block)  # a view of out
    involved = np.unique(np.concatenate([first, second]))
    L = np.zeros((n_b, block, block))
    L[involved] = np.linalg.cholesky(blocks[involved, :, involved, :])  # L_i L_iᵀ = P_ii
    L_inv = np.zeros_like(L)
    L_inv[involved] = np.linalg.inv(L[involved])
    K = L_inv[first] @ C @ L_inv[second].transpose(0, 2, 1)  # L_i⁻¹ C L_j⁻ᵀ, the whitened cross-covariance
    U, sigma, Vt = np.linalg.svd(K)
    # P' - P = Σ w wᵀ, w = [W_i; -W_j] in the rows of i and j: W_i W_jᵀ = L_i U Σ Vᵀ L_jᵀ = C.
    root = np.sqrt(sigma)[:, None, :]
    W_i = (L[first] @ U) * root
    W_j = (L[second] @ Vt.transpose(0, 2, 1)) * root
    inflation = np.zeros((n_b, block, block))
    np.add.at(inflation, first, W_i @ W_i.transpose(0, 2, 1))
    np.add.at(inflation, second, W_j @ W_j.transpose(0, 2, 1))
    blocks[first, :, second, :] = 0.0
    blocks[second, :, first, :] = 0.0
    k = np.arange(n_b)
    blocks[k, :, k, :] += inflation
    return 0.5 * (out + out.T)


def nis_2d(S: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """``yᵀ S⁻¹ y`` of M 2-D innovations in closed form (a batched solve costs more at this size).

    Parameters
    ----------
    S : (M, 2, 2) float
    y : (M, 2) float
    """
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    quad = S[:, 1, 1] * y[:, 0] ** 2 - (S[:, 0, 1] + S[:, 1, 0]) * y[:, 0] * y[:, 1] + S[:, 0, 0] * y[:, 1] ** 2
    return quad / det
