"""Association of unlabelled range/azimuth detections to robots: Mahalanobis gate, global assignment, ambiguity.

A real lidar returns points, not robot ids: with ``[sensor] association = "gated"`` the sensor delivers each
detection with ``RangeAzimuth.target = -1`` and the estimator decides which robot it is, on its own
predicted positions. :class:`AssociatingEstimator` wraps any filter of the :class:`estimator.base.Estimator`
protocol and does that in ``update`` before handing the filter labelled measurements; :func:`associate` is
the decision itself, vectorised over every detection of a batch.

**Cost.** For detection ``z = [ρ, θ]`` of observer o and candidate robot t (t ≠ o), with the prior (predicted)
positions ``p̂_o``, ``p̂_t`` and 2x2 position covariances ``P_o``, ``P_t`` (``Estimate.P``), the innovation is
``ν = z - h(p̂_t - p̂_o)`` (the azimuth wrapped; ``h = [|Δ|, atan2(Δ)]``) and the cost is its squared
Mahalanobis distance ``d² = νᵀ S⁻¹ ν`` with

    S = H (P_o + P_t) Hᵀ + diag(σ_ρ², σ_θ² + σ_ψ²),   H = ∂h/∂Δ = [[Δᵀ/ρ̂], [(-Δ_y, Δ_x)/ρ̂²]]

(``estimator.models.range_azimuth_linearized``). The cross-covariance ``C`` of o and t is ignored (the
per-robot ``Estimate`` holds none): the innovation's covariance is really ``H (P_o + P_t - C - Cᵀ) Hᵀ + R``,
so ``S`` is too large (a wider gate, more ambiguity) where relative measurements have correlated the two
positively, as the joint filters' do, and too small where the correlation is negative. σ_ψ is the
heading's: a world-frame azimuth of the MuJoCo lidar carries its observer's compass error
(``heading_std``); a body-frame bearing (``frame="body"``, the unicycle filters) is turned into a world
azimuth with the observer's heading, the filter's estimate (``Estimate.heading``) with its variance
(``heading_variance``) where it keeps one, else the compass reading (``Measurements.heading``, σ =
``heading_std``); the position-heading cross-covariance of the observer is ignored as well.

**Candidates** are found with a k-d tree on the predicted positions (``scipy.spatial.cKDTree``; up to
:data:`DENSE_ROBOTS` robots, from all observer-robot distances), never an N x N array above that. A
candidate must pass the range half of the gate, ``|ρ - |p̂_t - p̂_o|| <= sqrt(γ (λ_o + Λ + σ_ρ²))`` (λ the
largest eigenvalue of a position covariance, Λ the largest over all robots), which every candidate that
passes the full gate does (``d² >= ν_ρ² / S_ρρ`` and ``S_ρρ <= λ_o + λ_t + σ_ρ²``), so the search is exact;
the tree returns the robots within ``ρ + sqrt(...)`` of each observer.

**Gate.** ``d² <= γ``, the chi-square(2) quantile of ``gate_probability`` (``[estimator] gate_probability``,
0.9999 by default: γ = 18.42).

**Assignment.** One detection per robot and one robot per detection, for each observer (and each step a
batch of late detections was taken at): a global nearest-neighbour assignment minimising the sum of the d²
of the assigned detections plus γ for each detection left out. All observers' problems are one problem on
the sparse biadjacency of the gated pairs: a column is an (observer, robot) pair, so the blocks never mix,
and each detection also has a column of its own at cost γ (left out), so that a full matching always
exists. A detection that shares no column with another is decided alone, exactly: it takes its cheapest
pair (every gated cost is at most γ). The coupled rest goes to one solver call for all observers,
``scipy.sparse.csgraph.min_weight_full_bipartite_matching`` (LAPJVsp), or, up to :data:`DENSE_ASSIGNMENT`
entries, ``scipy.optimize.linear_sum_assignment`` on the dense matrix (the same optimum, without the sparse
solver's overhead) (:func:`assign_pairs`). Memory and time are those of the gated pairs.

**Ambiguity.** An assignment (i, t) is kept only if no other gated pair in its row or its column is within
``margin`` of it: no other candidate t' of detection i and no other detection j of the same observer has
``d² < d²_it + margin``. The default margin, 9.0, is a likelihood ratio of ``e^{4.5}`` ≈ 90 between the
assignment and its nearest rival. This includes the plain test that a detection's second-best candidate is
within the margin of its best (when the assignment gave it its best; when it gave it another, its best is
the rival), and also drops the pair when two detections compete for one robot at close cost. Dropped
ambiguous detections are lost information, not wrong information: the filter just does not get them.

**Outcomes** (:data:`OUTCOMES`): ``made`` (given to the filter), ``dropped_ambiguous``, ``dropped_ungated``
(no robot within the gate), ``dropped_conflict`` (within the gate of robots the assignment gave to other
detections at a cost lower by more than the margin), ``dropped_not_in_graph`` (unambiguously a robot the
observer is not meant to measure: not a localization-graph pair, unless ``all_detections``). The sensor
delivers every robot it sees, since which is which is only known after association.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_array
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from estimator.base import Estimate, Estimator, InitialState, Motion
from estimator.covariance import gate_threshold, nis_2d
from estimator.measurements import Measurements, RangeAzimuth
from estimator.models import range_azimuth_linearized, wrap_angle

OUTCOMES = ("made", "dropped_ambiguous", "dropped_ungated", "dropped_conflict", "dropped_not_in_graph")
MADE, AMBIGUOUS, UNGATED, CONFLICT, NOT_IN_GRAPH = range(len(OUTCOMES))
AMBIGUITY_MARGIN = 9.0  # d² units: a likelihood ratio of e^4.5 (about 90) between an assignment and its rival
VARIANCE_FLOOR = 1e-12  # [m², rad²] added to S's diagonal so exact sensors and exact anchors keep S invertible
FRAMES = ("world", "body")
DENSE_ASSIGNMENT = 4096  # entries up to which a coupled assignment problem is solved dense (assign_pairs)
DENSE_ROBOTS = 64  # up to this many robots the candidates come from all observer-robot distances, not a k-d tree
EMPTY = np.empty(0, dtype=np.int64)


@dataclass(frozen=True)
class Prior:
    """What the association reads of the estimator at the step a batch was taken.

    Attributes
    ----------
    r : (N, 2) float, [m]
        Predicted positions (NaN rows: no estimate, never a candidate).
    P : (N, 2, 2) float, [m²]
        Their covariances.
    heading : (N,) float or None, [rad]
        The filter's headings (``Estimate.heading``), NaN where it keeps none.
    heading_var : (N,) float or None, [rad²]
        Their variances, NaN where unknown.
    compass : (N,) float or None, [rad]
        The heading sensor's readings (``Measurements.heading``).
    """

    r: NDArray[np.float64]
    P: NDArray[np.float64]
    heading: NDArray[np.float64] | None = None
    heading_var: NDArray[np.float64] | None = None
    compass: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class Association:
    """The decision for each detection of a batch.

    Attributes
    ----------
    target : (M,) int
        Robot row the detection was associated with (kept or not: a ``dropped_not_in_graph`` detection has
        one), -1 when none.
    outcome : (M,) int
        Index into :data:`OUTCOMES`.
    d2 : (M,) float
        d² of the chosen pair, NaN when none.
    """

    target: NDArray[np.int64]
    outcome: NDArray[np.int64]
    d2: NDArray[np.float64]


def largest_eigenvalue(P: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N,) largest eigenvalue of symmetric 2x2 matrices ``P`` (N, 2, 2), in closed form."""
    a, b, c = P[:, 0, 0], 0.5 * (P[:, 0, 1] + P[:, 1, 0]), P[:, 1, 1]
    return 0.5 * (a + c) + np.hypot(0.5 * (a - c), b)


def _expand(group: NDArray[np.int64], counts: NDArray[np.int64], starts: NDArray[np.int64]) -> NDArray[np.int64]:
    """For each entry g of ``group``, the indices ``starts[g] .. starts[g] + counts[g] - 1``, concatenated."""
    n = counts[group]
    total = int(n.sum())
    if total == 0:
        return EMPTY
    ends = np.cumsum(n)
    return np.repeat(starts[group] - (ends - n), n) + np.arange(total)


def candidate_pairs(
    observer: NDArray[np.int64], rho: NDArray[np.float64], r: NDArray[np.float64], P: NDArray[np.float64],
    gate: float, range_var: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:  # fmt: skip
    """(detection, robot) pairs that may pass the gate: the range half of the gate, found with a k-d tree.

    Parameters
    ----------
    observer : (M,) int
        Observer row of each detection.
    rho : (M,) float, [m]
        Measured ranges.
    r : (N, 2) float, [m]
        Predicted positions; rows with a NaN (in ``r`` or ``P``) are never candidates nor observers.
    P : (N, 2, 2) float, [m²]
    gate : float
        γ, in d² units.
    range_var : float, [m²]
        σ_ρ².

    Returns
    -------
    det, robot : (E,) int
        Sorted by detection, then robot; every pair passing the gate is among them (module docstring).
    """
    finite = np.isfinite(r).all(axis=1) & np.isfinite(P).all(axis=(1, 2))
    if not np.count_nonzero(finite) or observer.size == 0:
        return EMPTY, EMPTY
    lam = np.where(finite, largest_eigenvalue(np.where(finite[:, None, None], P, 0.0)), np.nan)
    big = float(np.nanmax(lam))
    ok = finite[observer] & np.isfinite(rho)
    margin = np.sqrt(gate * (np.where(ok, lam[observer], 0.0) + big + range_var)) + 1e-9  # (M,) [m]
    reach = np.where(ok, rho + margin, -1.0)
    seen, inv = np.unique(observer[ok], return_inverse=True)  # observers with detections
    if seen.size == 0:
        return EMPTY, EMPTY
    per_observer = np.full(seen.size, -np.inf)
    np.maximum.at(per_observer, inv, reach[ok])
    rows = np.flatnonzero(finite)
    if r.shape[0] <= DENSE_ROBOTS:  # a few robots: all observer-robot distances at once beat two k-d trees
        gap = r[rows][None, :, :] - r[seen][:, None, :]
        u, j = np.nonzero(np.hypot(gap[..., 0], gap[..., 1]) <= per_observer[:, None])
        dist = np.hypot(gap[u, j, 0], gap[u, j, 1])
    else:
        near = cKDTree(r[seen]).sparse_distance_matrix(cKDTree(r[rows]), float(per_observer.max()),
                                                      output_type="ndarray")  # fmt: skip
        u, j, dist = near["i"].astype(np.int64), near["j"].astype(np.int64), near["v"]
    t = rows[j]
    keep = (dist <= per_observer[u]) & (t != seen[u])
    u, t, dist = u[keep], t[keep], dist[keep]
    # each (observer, robot) pair to each detection of that observer, then the range test per detection
    dets = np.flatnonzero(ok)[np.argsort(inv, kind="stable")]  # detections grouped by observer
    counts = np.bincount(inv, minlength=seen.size)
    starts = np.cumsum(counts) - counts
    edge = _expand(u, counts, starts)
    det = dets[edge]
    robot, dist = np.repeat(t, counts[u]), np.repeat(dist, counts[u])
    keep = np.abs(dist - rho[det]) <= margin[det]
    det, robot = det[keep], robot[keep]
    order = np.lexsort((robot, det))
    return det[order], robot[order]


def world_azimuth(
    observer: NDArray[np.int64], azimuth: NDArray[np.float64], prior: Prior, frame: str, heading_std: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World-frame azimuths of the detections and the heading variance σ_ψ² [rad²] each carries.

    ``frame="world"``: the azimuth as measured, σ_ψ = ``heading_std`` (the compass error the lidar's world
    azimuth holds). ``frame="body"``: bearing + the observer's heading, the filter's where ``prior.heading``
    and ``prior.heading_var`` are finite, else the compass reading (σ_ψ = ``heading_std``).

    Raises
    ------
    ValueError
        In the body frame, for an observer with neither an estimated heading (with its variance) nor a
        compass reading.
    """
    if frame == "world":
        return azimuth, np.full(azimuth.size, heading_std**2)
    psi, var = np.full(observer.size, np.nan), np.full(observer.size, np.nan)
    if prior.heading is not None and prior.heading_var is not None:
        h, v = np.asarray(prior.heading)[observer], np.asarray(prior.heading_var)[observer]
        known = np.isfinite(h) & np.isfinite(v)
        psi[known], var[known] = h[known], v[known]
    if prior.compass is not None:
        c = np.asarray(prior.compass)[observer]
        use = ~np.isfinite(psi) & np.isfinite(c)
        psi[use], var[use] = c[use], heading_std**2
    if not np.isfinite(psi).all():
        rows = sorted(set(observer[~np.isfinite(psi)].tolist()))
        raise ValueError(
            f"body-frame detections of observer rows {rows}: turning a bearing into a world azimuth needs the "
            "observer's heading, and the estimate keeps none (Estimate.heading with heading_variance) and no "
            "compass reading was delivered (Measurements.heading)"
        )
    return wrap_angle(azimuth + psi), var


def pair_costs(
    det: NDArray[np.int64], robot: NDArray[np.int64], observer: NDArray[np.int64], z: NDArray[np.float64],
    r: NDArray[np.float64], P: NDArray[np.float64], range_var: float, azimuth_var: NDArray[np.float64],
) -> NDArray[np.float64]:  # fmt: skip
    """d² of each (detection, robot) pair (module docstring), NaN where undefined (coincident positions).

    Parameters
    ----------
    det, robot : (E,) int
    observer : (M,) int
    z : (M, 2) float, [m, rad]
        Range and world-frame azimuth of each detection.
    r, P : (N, 2), (N, 2, 2) float, [m], [m²]
    range_var : float, [m²]
    azimuth_var : (M,) float, [rad²]
        σ_θ² + σ_ψ² of each detection.
    """
    o = observer[det]
    with np.errstate(divide="ignore", invalid="ignore"):
        h, _, H = range_azimuth_linearized(r[o], r[robot])
        S = H @ (P[o] + P[robot]) @ np.swapaxes(H, 1, 2)
        S[:, 0, 0] += range_var + VARIANCE_FLOOR
        S[:, 1, 1] += azimuth_var[det] + VARIANCE_FLOOR
        nu = z[det] - h
        nu[:, 1] = wrap_angle(nu[:, 1])
        return nis_2d(S, nu)


def _rival(key: NDArray[np.int64], cost: NDArray[np.float64], chosen: NDArray[np.bool_]) -> NDArray[np.float64]:
    """For each entry, the smallest cost among the *other* entries with the same ``key`` (inf when none); inf
    where not ``chosen``."""
    order = np.lexsort((cost, key))
    k, c = key[order], cost[order]
    first = np.concatenate([[True], k[1:] != k[:-1]])
    start = np.flatnonzero(first)
    group = np.cumsum(first) - 1
    second = np.full(start.size, np.inf)  # each key's second smallest cost
    more = np.diff(np.append(start, c.size)) > 1
    second[more] = c[start[more] + 1]
    rival = np.where(first, second[group], c[start][group])  # the smallest is rivalled by the second
    out = np.empty(c.size)
    out[order] = rival
    return np.where(chosen, out, np.inf)


def assign_pairs(
    row: NDArray[np.int64], col: NDArray[np.int64], cost: NDArray[np.float64], gate: float, solve_all: bool = False
) -> NDArray[np.bool_]:
    """The global assignment of the gated pairs: which of them are chosen (module docstring).

    Minimises the chosen pairs' summed cost plus ``gate`` for each row left without a pair, with each row and
    each column chosen at most once, by ``scipy.sparse.csgraph.min_weight_full_bipartite_matching`` on the
    sparse biadjacency, each row with a "left out" column of its own at cost ``gate`` (problems of at most
    :data:`DENSE_ASSIGNMENT` entries by ``scipy.optimize.linear_sum_assignment`` on the dense matrix, missing
    pairs at inf: the same optimum, without the sparse solver's overhead). Rows that share no
    column with another row are decided alone, exactly and without the solver: such a row takes its cheapest
    pair (every gated cost is at most ``gate``). Only the rows coupled through a shared column go to the
    solver (``solve_all``: every row, for tests).

    Parameters
    ----------
    row, col : (E,) int
        Row (detection) and column ((block, robot)) of each pair, each in ``0 .. count - 1``; a (row, col)
        pair at most once.
    cost : (E,) float
        d² of each pair, each <= ``gate``.
    gate : float

    Returns
    -------
    (E,) bool
    """
    e = row.size
    chosen = np.zeros(e, dtype=bool)
    if e == 0:
        return chosen
    per_col = np.bincount(col)
    coupled = np.zeros(int(row.max()) + 1, dtype=bool)
    coupled[row[per_col[col] > 1]] = True  # rows with a column another row also has
    if solve_all:
        coupled[:] = True
    alone = ~coupled[row]
    if np.count_nonzero(alone):  # each such row: its cheapest pair
        idx = np.flatnonzero(alone)
        order = idx[np.lexsort((cost[idx], row[idx]))]
        first = np.concatenate([[True], row[order][1:] != row[order][:-1]])
        chosen[order[first]] = True
    if not np.count_nonzero(coupled):
        return chosen
    idx = np.flatnonzero(~alone)
    sub_rows, r = np.unique(row[idx], return_inverse=True)
    _, c = np.unique(col[idx], return_inverse=True)
    nr, nc = sub_rows.size, int(c.max()) + 1
    if nr * (nc + nr) <= DENSE_ASSIGNMENT:  # small: the dense solver, missing pairs at inf (scipy's overhead)
        matrix = np.full((nr, nc + nr), np.inf)
        matrix[r, c] = cost[idx]
        matrix[np.arange(nr), nc + np.arange(nr)] = gate
        row_ind, col_ind = linear_sum_assignment(matrix)
    else:
        data = np.concatenate([cost[idx], np.full(nr, gate)]) + 1.0  # + 1: the solver needs weights != 0
        matrix = csr_array((data, (np.concatenate([r, np.arange(nr)]), np.concatenate([c, nc + np.arange(nr)]))),
                           shape=(nr, nc + nr))  # fmt: skip
        row_ind, col_ind = min_weight_full_bipartite_matching(matrix)
    got = np.full(nr, -1, dtype=np.int64)
    got[row_ind] = col_ind
    chosen[idx] = got[r] == c
    return chosen


def associate(
    observer: NDArray[np.int64], z: NDArray[np.float64], block: NDArray[np.int64], priors: list[Prior],
    prior_of: NDArray[np.int64], *, n_agents: int, range_std: float, azimuth_std: float, gate: float,
    margin: float = AMBIGUITY_MARGIN, frame: str = "world", heading_std: float = 0.0,
    graph: NDArray[np.int64] | None = None,
) -> Association:  # fmt: skip
    """Associate M unlabelled detections to robots (module docstring).

    Parameters
    ----------
    observer : (M,) int
        Observer rows.
    z : (M, 2) float, [m, rad]
        Range and azimuth (in ``frame``).
    block : (M,) int
        Which assignment problem each detection is in: detections of one observer taken at one step share
        one (each robot is assigned at most once per block).
    priors : list of Prior
        The estimates the detections are compared with, one per step they were taken at.
    prior_of : (M,) int
        Index into ``priors`` of each detection.
    n_agents : int
        N, the rows of the priors.
    range_std, azimuth_std : float, [m], [rad]
        Measurement noise σ_ρ, σ_θ.
    gate : float
        γ, in d² units (``estimator.covariance.gate_threshold``).
    margin : float
        Ambiguity margin in d² units (:data:`AMBIGUITY_MARGIN`).
    frame : {"world", "body"}
    heading_std : float, [rad]
        σ of the compass reading (module docstring).
    graph : (G,) int or None
        Sorted keys ``observer * n_agents + target`` of the pairs the observers are meant to measure; an association
        to another robot is ``dropped_not_in_graph``. None: every robot (``all_detections``).

    Returns
    -------
    Association
    """
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {', '.join(FRAMES)}, got {frame!r}")
    observer = np.asarray(observer, dtype=np.int64)
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    m = observer.size
    target, outcome, d2 = np.full(m, -1, dtype=np.int64), np.full(m, UNGATED, dtype=np.int64), np.full(m, np.nan)
    if m == 0:
        return Association(target, outcome, d2)
    range_var = float(range_std) ** 2
    dets, robots, costs = [], [], []
    for g in np.unique(prior_of).tolist():  # one per step the batch's detections were taken at (a handful)
        mine = np.flatnonzero(prior_of == g)
        prior = priors[g]
        world, head_var = world_azimuth(observer[mine], z[mine, 1], prior, frame, float(heading_std))
        zw = np.column_stack([z[mine, 0], world])
        det, robot = candidate_pairs(observer[mine], z[mine, 0], prior.r, prior.P, gate, range_var)
        cost = pair_costs(det, robot, observer[mine], zw, prior.r, prior.P, range_var, azimuth_std**2 + head_var)
        passed = cost <= gate  # NaN fails
        dets.append(mine[det[passed]]), robots.append(robot[passed]), costs.append(cost[passed])
    det, robot, cost = np.concatenate(dets), np.concatenate(robots), np.concatenate(costs)
    if det.size == 0:
        return Association(target, outcome, d2)
    n = int(n_agents)
    # rows: detections with a gated pair; columns: (block, robot) pairs
    rows, row_of = np.unique(det, return_inverse=True)
    _, col_of = np.unique(block[det] * n + robot, return_inverse=True)
    chosen = assign_pairs(row_of, col_of, cost, gate)  # (E,) the assigned pairs
    outcome[rows] = CONFLICT  # within a gate, but the assignment left it out (unless it got a robot, below)
    rival = np.minimum(_rival(row_of, cost, chosen), _rival(col_of, cost, chosen))
    pick = np.flatnonzero(chosen)
    i = rows[row_of[pick]]
    target[i], d2[i] = robot[pick], cost[pick]
    clear = rival[pick] >= cost[pick] + margin
    outcome[i] = np.where(clear, MADE, AMBIGUOUS)
    if graph is not None:
        key = observer[i] * n + robot[pick]
        at = np.minimum(np.searchsorted(graph, key), max(graph.size - 1, 0))
        outside = graph[at] != key if graph.size else np.ones(key.size, dtype=bool)
        outcome[i[clear & outside]] = NOT_IN_GRAPH
    return Association(target, outcome, d2)


class AssociatingEstimator:
    """An estimator that associates unlabelled detections (``target = -1``) before its inner filter sees them.

    Implements the :class:`estimator.base.Estimator` protocol around ``inner`` (module docstring). A batch
    with no unlabelled detection is passed on untouched, so with labelled returns the run is the inner
    filter's bit for bit. Other public attributes are read through from ``inner``.

    Parameters
    ----------
    inner : Estimator
        The filter (possibly itself wrapped, e.g. in :class:`estimator.replay.LateMeasurementBuffer`).
    n_agents : int
    pairs : (G, 2) int
        ``(observer, target)`` rows of the localization graph: what each observer is meant to measure.
    range_std, azimuth_std : float, [m], [rad]
        The measurement noise the association assumes (the filter's model).
    gate_probability : float
        In (0, 1): the gate is its chi-square(2) quantile.
    frame : {"world", "body"}
        The frame of the azimuths (``"body"``: the unicycle filters' bearings).
    heading_std : float, [rad]
        σ of the compass reading: in the world frame the error every azimuth carries, in the body frame the
        σ of the compass heading used where the estimate keeps none.
    all_detections : bool
        Keep associations to any robot (else only localization-graph pairs).
    margin : float
        Ambiguity margin, d² units.
    history_steps : int
        Steps of priors kept for late detections (``RangeAzimuth.taken``): a detection taken at step j is
        compared with the prediction at j when j is within the history, with the current one otherwise
        (counted, ``stale_prior``). 0: only the current prior (no latency).
    heading_variance : callable () -> (N,) float or None, [rad²]
        The variance of ``Estimate.heading`` (NaN where unknown); None: the estimated heading is not used.

    Attributes
    ----------
    inner : Estimator
    counts : dict
        Outcomes since ``reset`` (:data:`OUTCOMES`), and ``stale_prior``.
    last_labelled : RangeAzimuth or None
        The batch the last ``update`` handed the inner filter (labelled), None when it had none.
    """

    def __init__(
        self,
        inner: Estimator,
        *,
        n_agents: int,
        pairs: NDArray[np.int64],
        range_std: float,
        azimuth_std: float,
        gate_probability: float,
        frame: str = "world",
        heading_std: float = 0.0,
        all_detections: bool = False,
        margin: float = AMBIGUITY_MARGIN,
        history_steps: int = 0,
        heading_variance: Callable[[], NDArray[np.float64]] | None = None,
    ) -> None:
        if frame not in FRAMES:
            raise ValueError(f"frame: expected one of {', '.join(FRAMES)}, got {frame!r}")
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be finite and >= 0, got {margin!r}")
        if history_steps < 0:
            raise ValueError(f"history_steps must be >= 0, got {history_steps!r}")
        for name, value in (("range_std", range_std), ("azimuth_std", azimuth_std), ("heading_std", heading_std)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        self.inner = inner
        self.n_agents = int(n_agents)
        self.range_std, self.azimuth_std, self.heading_std = float(range_std), float(azimuth_std), float(heading_std)
        self.gate = gate_threshold(gate_probability)
        self.frame, self.all_detections, self.margin = frame, bool(all_detections), float(margin)
        self.history_steps = int(history_steps)
        self.heading_variance = heading_variance
        self.set_pairs(pairs)
        self._reset_state()

    @property
    def name(self) -> str:
        """The inner estimator's name."""
        return self.inner.name

    def __getattr__(self, attr: str) -> Any:
        """Any other public attribute is the inner estimator's (its filter, counters, covariances), read
        through: the wrapper adds association, it hides nothing."""
        inner = self.__dict__.get("inner")
        if attr.startswith("_") or inner is None:
            raise AttributeError(attr)
        return getattr(inner, attr)

    def set_pairs(self, pairs: NDArray[np.int64]) -> None:
        """Keep associations to the ``(observer, target)`` rows of ``pairs`` (M, 2) from now on (a reconfigured
        localization graph)."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self._graph = np.unique(pairs[:, 0] * self.n_agents + pairs[:, 1])

    def _reset_state(self) -> None:
        self.counts = dict.fromkeys((*OUTCOMES, "stale_prior"), 0)
        self._priors: dict[int, Prior] = {}
        self._log: list[tuple[NDArray[Any], ...]] = []
        self._next_step = 0
        self.last_labelled: RangeAzimuth | None = None

    # ------------------------------------------------------------------------------------------------------
    # Estimator protocol

    def reset(self, initial: InitialState, rng: np.random.Generator) -> None:
        """Reset the inner estimator (which draws with ``rng``), the priors kept and the counters and log."""
        self.inner.reset(initial, rng)
        self._reset_state()

    def _prior(self, measurements: Measurements) -> Prior:
        est: Estimate = self.inner.estimate()
        heading = getattr(est, "heading", None)
        var = None
        if heading is not None and self.heading_variance is not None:
            var = np.asarray(self.heading_variance(), dtype=np.float64)
        compass = measurements.heading
        return Prior(
            np.array(est.r, dtype=np.float64), np.array(est.P, dtype=np.float64),
            None if heading is None else np.array(heading, dtype=np.float64), var,
            None if compass is None else np.array(compass, dtype=np.float64),
        )  # fmt: skip

    def update(self, measurements: Any) -> None:
        """Associate the unlabelled detections of ``measurements.relative`` and update the inner filter with
        the labelled ones (those already labelled with them), in stable (observer, target) order: the order of
        the lidar's labelled returns and of ``estimator.replay``'s batches, so that a run whose associations
        are all right is the labelled run bit for bit. A batch with nothing to associate is passed on as it is.

        Parameters
        ----------
        measurements : Measurements (or what the inner filter takes)
            ``relative.target`` -1 marks an unlabelled detection; ``relative.taken`` (late detections) picks
            the prior it is compared with; ``heading``, the compass readings (body frame).
        """
        if not isinstance(measurements, Measurements):
            self.last_labelled = None
            self.inner.update(measurements)
            return
        k = self._next_step if measurements.step is None else int(measurements.step)
        self._next_step = k + 1
        rel = measurements.relative
        unlabelled = None if rel is None else np.asarray(rel.target) < 0
        needed = unlabelled is not None and bool(unlabelled.any())
        if self.history_steps > 0 or needed:
            self._priors[k] = self._prior(measurements)
            for old in [s for s in self._priors if s < k - self.history_steps]:
                del self._priors[old]
        if not needed:
            self.last_labelled = rel
            self.inner.update(measurements)
            return
        self.last_labelled = self._associate(k, rel, unlabelled)
        self.inner.update(dataclasses.replace(measurements, relative=self.last_labelled))

    def _associate(self, k: int, rel: RangeAzimuth, unlabelled: NDArray[np.bool_]) -> RangeAzimuth:
        """``rel`` with its unlabelled detections labelled, those dropped left out; logs every decision."""
        index = np.flatnonzero(unlabelled)
        observer = np.asarray(rel.observer, dtype=np.int64)[index]
        z = np.asarray(rel.z, dtype=np.float64)[index]
        taken = np.full(index.size, k, dtype=np.int64) if rel.taken is None else np.asarray(rel.taken)[index]
        steps = sorted(set(taken.tolist()))
        priors, stale = [], 0
        for s in steps:
            prior = self._priors.get(s)
            if prior is None:  # older than the history: the current prior
                prior = self._priors[k]
                stale += int(np.count_nonzero(taken == s))
            priors.append(prior)
        self.counts["stale_prior"] += stale
        prior_of = np.searchsorted(np.array(steps, dtype=np.int64), taken)
        block = prior_of * self.n_agents + observer  # one assignment problem per observer and step taken
        graph = None if self.all_detections else self._graph
        result = associate(
            observer, z, block, priors, prior_of, n_agents=self.n_agents, range_std=self.range_std,
            azimuth_std=self.azimuth_std, gate=self.gate, margin=self.margin, frame=self.frame,
            heading_std=self.heading_std, graph=graph,
        )  # fmt: skip
        for code, name in enumerate(OUTCOMES):
            self.counts[name] += int(np.count_nonzero(result.outcome == code))
        tag = np.full(index.size, -1, dtype=np.int64) if rel.tag is None else np.asarray(rel.tag, np.int64)[index]
        self._log.append((np.full(index.size, k, dtype=np.int64), index.astype(np.int64), tag, observer,
                          result.target, result.outcome, result.d2))  # fmt: skip
        target = np.array(rel.target, dtype=np.int64)
        target[index] = result.target
        keep = ~unlabelled
        keep[index[result.outcome == MADE]] = True
        rows = np.flatnonzero(keep)
        observer = np.asarray(rel.observer, dtype=np.int64)
        rows = rows[np.lexsort((target[rows], observer[rows]))]  # (observer, target) order, stable

        def pick(a: Any) -> Any:
            return None if a is None else np.asarray(a)[rows]

        return RangeAzimuth(observer[rows], target[rows], np.asarray(rel.z)[rows], pick(rel.taken), pick(rel.copy_age),
                            pick(rel.tag))  # fmt: skip

    def estimate(self) -> Estimate:
        """The inner estimator's current estimate."""
        return self.inner.estimate()

    def predict(self, motion: Motion) -> None:
        """Propagate the inner estimator."""
        self.inner.predict(motion)

    def stats(self) -> dict[str, Any]:
        """The inner estimator's counters, and ``association``: the outcomes counted (:data:`OUTCOMES`) and
        ``stale_prior`` (late detections compared with the current prior)."""
        return {**self.inner.stats(), "association": {k: int(v) for k, v in self.counts.items()}}

    def innovations(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
        """The inner estimator's ``innovations()`` (labelled rows: what it fused)."""
        return self.inner.innovations()

    # ------------------------------------------------------------------------------------------------------

    def assignment_log(self) -> dict[str, NDArray[Any]]:
        """Every association decision since ``reset``, for scoring after the run
        (``sim/sensors/association_score.py``).

        Returns
        -------
        dict of (D,) arrays
            ``step`` (the update it was made at), ``index`` (the detection's position in that update's batch),
            ``tag`` (``RangeAzimuth.tag``, -1 when the batch had none), ``observer``, ``target`` (the robot
            chosen, -1 for none), ``outcome`` (index into :data:`OUTCOMES`), ``d2``.
        """
        names = ("step", "index", "tag", "observer", "target", "outcome", "d2")
        if not self._log:
            return {name: (np.empty(0) if name == "d2" else EMPTY) for name in names}
        return {name: np.concatenate(col) for name, col in zip(names, zip(*self._log, strict=True), strict=True)}
