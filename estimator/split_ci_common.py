"""Split covariance intersection, shared by the per-agent filters of both motion models: the fusion step.

The per-agent filters (:class:`estimator.double_integrator.split_ci.SplitCIFollowers`,
:class:`estimator.unicycle.split_ci.SplitCIUnicycle`) keep, for every agent, only its own state and
covariance, and at each measurement time fuse what it measured with what each measured neighbour broadcast:
that neighbour's estimate and covariance (for split CI, the covariance split into an independent and a
dependent part). No matrix spans more than one agent plus the one neighbour being fused, and agent i's
update is a function of its own prior, its own measurements and its targets' broadcasts only (:func:`fuse`
is the step one robot runs). A target broadcasts once it has fused its own measurements of the time, so the
measurements of one time are fused in waves (:func:`waves`: first those of anchors, then those whose target
is done; agents measuring each other in a cycle use what they have); an agent that measures several
neighbours fuses them one after another (:func:`rounds`). Everything is vectorised over the agents that fuse
at once, so a step costs O(measurements) and memory is O(agents): split CI's record of whose independent part
each estimate may carry (:class:`Holdings`, "Cycles" below) is a fixed row of clock stamps per agent, which a
robot would broadcast with its estimate.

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

**Cycles: an agent's own independent part coming back to it.** ``P_i`` may count as independent only of
estimates that do not carry it. Once agent i's broadcast has been fused by j, j's estimate carries i's
independent error of that time (``P_i`` of i propagated since), and so does every estimate that later fuses
j's. When the measurement graph has a cycle (j measures i and i measures j, or a longer loop, possibly over
several steps) i eventually fuses a copy that carries its own independent error; counting that error as
independent of the copy's lets ω weigh it as new information, and i becomes overconfident. So the split
that must change is the *observer's*, at the fusion of such a copy: **before agent i fuses a copy that may
carry i's current independent part, i moves that part into its dependent part** (``P_d += P_i``, ``P_i = 0``;
the sum is unchanged, the gate is not affected), and the fusion's ω then bounds the correlation as CI does.
The errors i takes on after that (process noise, its own later sensor noise) are independent of everything
sent before, and form the next independent part. Moving at that fusion rather than when the broadcast is
fused elsewhere changes nothing on graphs whose information never comes back to its sender (an acyclic graph
never moves anything), and moves what is needed where it does. Which estimates carry which agents' current
independent parts is bookkept by :class:`Holdings` with clock stamps: a fusion gives the observer the
stamps of its target's copy, a move starts a new part that no earlier stamp reaches; exact up to
:data:`SLOTS` agents and conservative beyond (agents share slots, so "may carry" can err only towards
carried). The same rule bounds the
*neighbour's* independent part: it may count as independent of the observer's prior only when that prior
does not carry it (:meth:`Holdings.holding`; the double-integrator filters count a neighbour's whole error
as dependent in any case, which is more conservative and needs no check).

**Covariance intersection** (kind ``ci``): the same with everything counted as dependent (``P_i = 0``,
``R_i = 0``), the classical CI of two estimates with unknown correlation; more conservative.

**ω** minimises the determinant of the posterior covariance (invariant to the units of the state, unlike
the trace), over a grid of :data:`OMEGAS`. A measurement with no dependent part on either side (an anchor
such as a landmark or a leader's GPS fix, before anything was learnt from a neighbour) is an exact Kalman
update (``ω`` plays no role). In ``ci`` a measurement of an anchor is fused exactly as well: an anchor's
error is independent of the observer's (as CoLo's LS-CI does).

Gating: a measurement is rejected when its NIS ``yᵀ S⁻¹ y``, with ``S = H (P_i + P_d) Hᵀ + R_i + R_d``,
exceeds the chi-square(2) gate (:meth:`estimator.double_integrator.split_ci.SplitCIFollowers.innovations`: the
NIS of the last update's measurements).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

KINDS = ("decentralized", "ci")
OMEGAS = (np.arange(40) + 0.5) / 40  # the grid ω is chosen on, in (0, 1)

# On the grid, with u = 1/ω and v = 1/(1 - ω): S = u A + v R_d + C (A = H P_d Hᵀ, C = H P_i Hᵀ + R_i) and
# R1 = v R_d + R_i. Their determinants are linear in the mixed terms m of the pairs below, with the
# coefficients of the rows of DET_S and DET_R1 (one row per grid point).
PAIRS = np.array([(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2), (3, 3), (1, 3)])  # of (A, R_d, C, R_i)
U, V = 1.0 / OMEGAS, 1.0 / (1.0 - OMEGAS)
_ZERO, _HALF = np.zeros_like(U), np.full_like(U, 0.5)
# inverses of the Vandermonde matrices at u = 0 .. n-1 (increasing powers): _det_pencil and the compiled kernel
VANDERMONDE_INV = {n: np.linalg.inv(np.vander(np.arange(n, dtype=np.float64), n, increasing=True)) for n in (3, 4)}
DET_S = np.stack([U**2 / 2, V**2 / 2, _HALF, U * V, U, V, _ZERO, _ZERO], axis=1)  # (G, 8)
DET_R1 = np.stack([_ZERO, V**2 / 2, _ZERO, _ZERO, _ZERO, _ZERO, _HALF, V], axis=1)


def sym(P: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(P + Pᵀ) / 2`` over the last two axes."""
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def propagate(P_i, P_d, F, Q, split: bool):
    """``F P Fᵀ`` of both parts, the process noise Q joining the independent part (split CI) or, for CI,
    the dependent one (everything counts as possibly correlated)."""
    Ft = np.swapaxes(F, -1, -2)
    if split:
        return sym(F @ P_i @ Ft + Q), sym(F @ P_d @ Ft)
    return sym(F @ P_i @ Ft), sym(F @ P_d @ Ft + Q)


def fuse(
    x: NDArray[np.float64],
    P_i: NDArray[np.float64],
    P_d: NDArray[np.float64],
    H: NDArray[np.float64],
    y: NDArray[np.float64],
    R_i: NDArray[np.float64],
    R_d: NDArray[np.float64],
    R_fresh: NDArray[np.float64],
    shared: NDArray[np.bool_] | None = None,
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
    shared : (M,) bool, optional
        Fusions whose target's copy may carry the agent's own current independent part
        (:meth:`Holdings.holds`): that part joins the dependent one before the update (module docstring,
        "Cycles"). None: none does.

    Returns
    -------
    x, P_i, P_d : the posteriors, shapes as given
    omega : (M,) float
        The ω chosen; 1 (0) where the measurement (the prior) had no dependent part, an exact Kalman update.
    """
    M, n = x.shape
    if shared is not None and shared.any():  # the agent's own independent part came back: it is dependent now
        s = shared[:, None, None]
        P_i, P_d = np.where(s, 0.0, P_i), np.where(s, P_d + P_i, P_d)
    prior_free = ~P_d.reshape(M, -1).any(axis=1)  # nothing dependent in the prior: ω -> 0 is exact
    meas_free = ~R_d.reshape(M, -1).any(axis=1)  # nothing dependent in the measurement: ω -> 1 is exact
    search = ~(prior_free | meas_free)
    omega = np.where(meas_free, 1.0, 0.0)
    # P1 = P_i + a P_d and R1 = R_i + b R_d, with a = 1/ω and b = 1/(1 - ω) where ω is searched; an exact
    # update has a = b = 1 (the side with no dependent part plays no role)
    if search.all():  # the common case, without the masking below (the same arithmetic)
        best = _best_omega(P_i, P_d, H, R_i, R_d)
        omega, a, b = OMEGAS[best], U[best], V[best]
    else:
        a, b = np.ones(M), np.ones(M)
        if search.any():
            best = _best_omega(P_i[search], P_d[search], H[search], R_i[search], R_d[search])
            omega[search], a[search], b[search] = OMEGAS[best], U[best], V[best]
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
    post = sym(A @ parts @ np.swapaxes(A, -1, -2) + Kb @ noise @ np.swapaxes(Kb, -1, -2))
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
    vinv = VANDERMONDE_INV.get(n)
    if vinv is None:
        vinv = np.linalg.inv(np.vander(u, n, increasing=True))
    low = vinv @ (values - np.outer(u**n, lead))  # (n, M)
    powers = U[:, None] ** np.arange(n + 1)[None]  # (G, n + 1)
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
    mixed = _mixed_2x2(mats[PAIRS[:, 0]], mats[PAIRS[:, 1]])  # (8, M)
    det_S, det_R1 = DET_S @ mixed, DET_R1 @ mixed  # (G, M)
    valid = (det_S > 0) & (det_R1 > 0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ratio = factor * det_R1 / det_S  # det P⁺ up to a factor of the fusion's own
    return np.argmin(np.where(valid, ratio, np.inf), axis=0)


SLOTS = 128  # Holdings' slots per estimate: exact up to this many agents, conservative beyond


def _kernels():
    """The compiled Holdings kernels (imported on first use: numba compiles or loads them then)."""
    from estimator.double_integrator import split_ci_kernel

    return split_ci_kernel


STAMP = np.int32  # Holdings' clock stamps (its docstring: half the traffic of int64)
CLOCK_LIMIT = int(np.iinfo(STAMP).max)


class Holdings:
    """Which agents' current independent parts each agent's estimate may carry (module docstring, "Cycles").

    Kept with stamps of a logical clock that ticks at every wave's copies and every round's moves. Agent b's
    current independent part began at its last move, :attr:`last_move` ``[b]`` (0: its initial part). Row a
    of :attr:`stamps` holds, in slot ``b % slots``, the latest clock at which information left b on its way
    into a's estimate (a copy of b made at clock c carries b's part of clock c, and every stamp b's row holds
    then). So a's estimate may carry b's *current* part exactly when ``stamps[a, b % slots] > last_move[b]``:
    a move is one stamp (nothing to clear; the older stamps simply stop counting) and a fusion an element-wise
    maximum of two rows.

    With at least as many slots as agents (``slots = min(n, SLOTS)`` by default) every agent has its own slot
    and the answers are exact. With more agents, the agents ``b, b + slots, ...`` share a slot, which keeps
    the largest of their stamps: the answer "may carry" can then be true when only another agent of the slot
    is carried, never false when b is. Every wrong answer is a conservative one (an observer moves its
    independent part into its dependent part once more than needed; a neighbour's part is counted as
    dependent), so the filter stays consistent and memory stays ``4 slots`` bytes per agent (512 B; the exact
    bit matrix this replaces needed n²/8 bytes). The stamps are int32 (half the memory traffic of copying and
    merging rows, a sixth of a 10,000-follower step): the clock ticks a few dozen times a step, so 2^31 ticks
    are some 10^8 steps, ten times ``CDCL_MAX_STEPS``; beyond that :meth:`start_wave` raises. Row n is the
    anchors' (leaders, landmarks): it carries nothing.

    Used step by step and wave by wave: :meth:`start_step` takes a step's measurements (observers, targets),
    :meth:`start_wave` the copies of a wave's targets (made at its start), then each round asks :meth:`holds`
    (and :meth:`holding`) of some of the measurements and records what it fused with :meth:`fused`.
    Everything is vectorised over the measurements of a wave or round; with ``compiled``, :meth:`start_wave`
    and :meth:`fused` run the kernels of ``estimator/double_integrator/split_ci_kernel.py`` instead (one call
    each, the same stamps: ``tests/test_split_ci_cycles.py``), as numpy's per-call overhead is most of the
    cost of this integer work on a filter step.
    """

    def __init__(self, n: int, compiled: bool = False, slots: int | None = None) -> None:
        self.n = int(n)
        self.compiled = bool(compiled)
        self.slots = max(1, min(self.n, SLOTS) if slots is None else int(slots))
        self.stamps = np.zeros((self.n + 1, self.slots), dtype=STAMP)  # row n: the anchors, all zero
        self.last_move = np.zeros(self.n, dtype=np.int64)
        self.clock = 0
        self.start_step(np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64))

    @property
    def exact(self) -> bool:
        """Whether every agent has a slot of its own (every answer exact)."""
        return self.slots >= self.n

    def start_step(self, observers: NDArray[np.int64], targets: NDArray[np.int64]) -> None:
        """A step's measurements: ``observers`` (M,) measure ``targets`` (M,; ``-1``: an anchor)."""
        self._observers = np.ascontiguousarray(observers, dtype=np.int64)
        self._raw_targets = np.ascontiguousarray(targets, dtype=np.int64)
        self._targets = np.where(self._raw_targets < 0, self.n, self._raw_targets)  # anchors: the zero row
        self._rows = np.zeros((observers.size, self.slots), dtype=STAMP)  # the copies' stamps
        self._made = np.zeros(observers.size, dtype=np.int64)  # the clock at which each copy was made

    def start_wave(self, wave: NDArray[np.int64]) -> None:
        """The copies of the targets of the step's measurements ``wave``, made now."""
        self.clock += 1
        if self.clock >= CLOCK_LIMIT - 1:  # fused() may tick once more before the next wave
            raise OverflowError(f"split CI's cycle clock reached {self.clock}: the stamps are {STAMP.__name__}")
        if self.compiled:
            _kernels().holdings_wave(self.stamps, self._raw_targets, wave, self._rows, self._made, self.clock)
            return
        t = self._raw_targets[wave]
        rows = self.stamps[self._targets[wave]]
        robot = np.flatnonzero(t >= 0)
        rows[robot, t[robot] % self.slots] = self.clock  # a copy carries its sender's own current part
        self._rows[wave] = rows
        self._made[wave] = self.clock

    def holds(self, members: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Whether the copy of each of the measurements ``members`` (of the current wave) may carry its
        observer's current independent part (an observer that has moved it since the copy was made has a new
        one, which no copy carries)."""
        o = self._observers[members]
        return self._rows[members, o % self.slots] > self.last_move[o]

    def holding(self, members: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Whether each observer's estimate (now) may carry the independent part of its target's copy: the
        target's current one, or, if the target moved since the copy was made, the copy's older one (which the
        observer may have fused: counted as carried). Nobody carries an anchor's."""
        t = self._raw_targets[members]
        robot = t >= 0
        b = np.where(robot, t, 0)
        since = self.last_move[b]
        carried = (self.stamps[self._observers[members], b % self.slots] > since) | (since > self._made[members])
        return robot & carried

    def fused(self, members: NDArray[np.int64], accept: NDArray[np.bool_], shared: NDArray[np.bool_]) -> int:
        """Record a round of fusions (observers distinct): of the measurements ``members`` (of the current
        wave), those ``accept`` flags were fused, after the observers of those also flagged ``shared`` moved
        their independent parts (:meth:`holds`). Returns the number of moves."""
        moves = int(np.count_nonzero(accept & shared))
        if moves:
            self.clock += 1
        if self.compiled:
            _kernels().holdings_fused(self.stamps, self._rows, self._observers, members, accept, shared,
                                      self.last_move, self.clock)  # fmt: skip
            return moves
        members = members[accept]
        o = self._observers[members]
        if moves:
            self.last_move[o[shared[accept]]] = self.clock
        self.stamps[o] = np.maximum(self.stamps[o], self._rows[members])
        return moves


def waves(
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
    found = []
    while pending.any():
        busy = np.zeros(row.size, dtype=bool)
        busy[observer[pending]] = True  # agents that still have measurements to fuse
        ready = pending & ~busy[target] if fixed is None else pending & (~busy[target] | fixed)
        if not ready.any():  # a cycle: fuse what is left with the current broadcasts
            ready = pending.copy()
        found.append(np.flatnonzero(ready))
        pending &= ~ready
    return found


def rounds(observer: NDArray[np.int64]) -> list[NDArray[np.int64]]:
    """Measurement indices grouped so that no group has an observer twice: the k-th of every observer."""
    order = np.argsort(observer, kind="stable")
    sorted_obs = observer[order]
    first = np.searchsorted(sorted_obs, sorted_obs, side="left")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size) - first
    return [np.flatnonzero(rank == k) for k in range(int(rank.max(initial=-1)) + 1)]
