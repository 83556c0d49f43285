"""Unlabelled detections and their association (``[sensor] association = "gated"``).

The association (``estimator/association.py``) against a brute-force second implementation written here
(every assignment of small cases enumerated, d² from an explicit Jacobian and a dense solve), its k-d tree
and its solvers against their dense twins; two robots close together give ambiguous detections that are
dropped, a detection far from every estimate is dropped as ungated, late detections meet the prior of the
step they were taken at, body-frame bearings need a heading. The lidar's blobs
(``sim/sensors/lidar_detection.segment_blobs``): one blob per robot, through ray 0 too, and two robots side
by side give two blobs or none, never one mis-fitted blob. paper10 on the point plant is bit for bit the
oracle run when every association is right, and the score (``sim/sensors/association_score.py``) counts the
wrong ones of a swapped prior.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

import estimator.association as assoc
from estimator.association import (
    AMBIGUITY_MARGIN,
    OUTCOMES,
    VARIANCE_FLOOR,
    AssociatingEstimator,
    Prior,
    assign_pairs,
    associate,
    candidate_pairs,
)
from estimator.base import Estimate, InitialState, Motion
from estimator.covariance import gate_threshold
from estimator.measurements import Measurements, RangeAzimuth
from estimator.models import wrap_angle
from sim.sensors.association_score import TruthLog, score
from sim.sensors.range_azimuth import RangeAzimuthSensor

GATE = gate_threshold(0.9999)  # 18.42
SIGMA = (0.03, 0.01)  # [m], [rad]
CODE = {name: k for k, name in enumerate(OUTCOMES)}


def spd(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """(n, 2, 2) random covariances with standard deviations in [lo, hi] m."""
    angle = rng.uniform(0, np.pi, n)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    d = rng.uniform(lo, hi, (n, 2)) ** 2
    return rot @ (d[:, :, None] * np.swapaxes(rot, 1, 2))


def measure(p_o, p_t) -> np.ndarray:
    d = np.asarray(p_t, float) - np.asarray(p_o, float)
    return np.array([np.hypot(d[..., 0], d[..., 1]), np.arctan2(d[..., 1], d[..., 0])]).T


# ----------------------------------------------------------------------------------------------------------
# the brute-force second implementation


def reference_d2(z, o, t, r, P, range_std, azimuth_var) -> float:
    """d² of one (detection, robot) pair, written out: explicit Jacobian, dense solve."""
    d = r[t] - r[o]
    rho = np.hypot(*d)
    if rho == 0 or not np.all(np.isfinite(r[[o, t]])):
        return np.inf
    H = np.array([[d[0] / rho, d[1] / rho], [-d[1] / rho**2, d[0] / rho**2]])  # ∂h/∂p_t
    S = H @ (P[o] + P[t]) @ H.T + np.diag([range_std**2, azimuth_var]) + VARIANCE_FLOOR * np.eye(2)
    nu = np.array([z[0] - rho, wrap_angle(z[1] - np.arctan2(d[1], d[0]))])
    return float(nu @ np.linalg.solve(S, nu))


def reference_associate(observer, z, r, P, range_std, azimuth_std, gate, margin, graph=None, azimuth_var=None):
    """Every injective partial assignment of each observer's detections enumerated; the cheapest (sum of d²,
    ``gate`` for each detection left out) kept, then the ambiguity and graph rules of the module docstring."""
    m, n = len(observer), r.shape[0]
    var = np.full(m, azimuth_std**2) if azimuth_var is None else azimuth_var
    cost = np.full((m, n), np.inf)
    for i, t in itertools.product(range(m), range(n)):
        if t != observer[i]:
            cost[i, t] = reference_d2(z[i], observer[i], t, r, P, range_std, var[i])
    gated = cost <= gate
    target, outcome = np.full(m, -1), np.full(m, CODE["dropped_ungated"])
    for o in sorted(set(observer.tolist())):
        dets = [i for i in range(m) if observer[i] == o]
        options = [[None] + [t for t in range(n) if gated[i, t]] for i in dets]
        best, best_cost = None, np.inf
        for choice in itertools.product(*options):
            used = [t for t in choice if t is not None]
            if len(used) != len(set(used)):
                continue
            c = sum(gate if t is None else cost[i, t] for i, t in zip(dets, choice, strict=True))
            if c < best_cost:
                best, best_cost = choice, c
        for i, t in zip(dets, best, strict=True):
            if t is None:
                outcome[i] = CODE["dropped_conflict"] if gated[i].any() else CODE["dropped_ungated"]
                continue
            rivals = [cost[i, u] for u in range(n) if u != t and gated[i, u]]
            rivals += [cost[j, t] for j in dets if j != i and gated[j, t]]
            target[i] = t
            if rivals and min(rivals) < cost[i, t] + margin:
                outcome[i] = CODE["dropped_ambiguous"]
            elif graph is not None and (o, t) not in graph:
                outcome[i] = CODE["dropped_not_in_graph"]
            else:
                outcome[i] = CODE["made"]
    return target, outcome, cost


def random_case(seed: int, n: int = 6, observers: int = 2, extent: float = 6.0):
    """Priors of ``n`` robots, their true positions off by about their covariance, and each observer's
    detections of a few of them plus, sometimes, one of nothing."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0, extent, (n, 2))
    P = spd(rng, n, 0.02, rng.choice([0.1, 0.4, 1.0]))
    true = r + np.einsum("nij,nj->ni", np.linalg.cholesky(P), rng.normal(size=(n, 2)))
    obs, z = [], []
    for o in rng.choice(n, observers, replace=False):
        seen = rng.choice([t for t in range(n) if t != o], rng.integers(1, 4), replace=False)
        for t in seen:
            obs.append(o), z.append(measure(true[o], true[t]) + rng.normal(size=2) * SIGMA)
        if rng.random() < 0.3:
            obs.append(o), z.append(np.array([rng.uniform(0.5, 8), rng.uniform(-np.pi, np.pi)]))
    return np.array(obs), np.array(z), r, P


@pytest.mark.parametrize("seed", range(150))
def test_association_equals_the_brute_force_enumeration(seed: int) -> None:
    observer, z, r, P = random_case(seed)
    graph = {(int(o), int(t)) for o in observer for t in range(r.shape[0]) if (o + t) % 2 == 0}  # some pairs
    keys = np.array(sorted(o * r.shape[0] + t for o, t in graph))
    got = associate(observer, z, observer, [Prior(r, P)], np.zeros(observer.size, int), n_agents=r.shape[0],
                    range_std=SIGMA[0], azimuth_std=SIGMA[1], gate=GATE, graph=keys)  # fmt: skip
    target, outcome, cost = reference_associate(observer, z, r, P, *SIGMA, GATE, AMBIGUITY_MARGIN, graph)
    assert_array_equal(got.outcome, outcome)
    assert_array_equal(got.target, target)
    has = target >= 0
    assert_allclose(got.d2[has], cost[has, target[has]], rtol=1e-9)


def test_the_brute_force_cases_exercise_every_outcome() -> None:
    seen = set()
    for seed in range(150):
        observer, z, r, P = random_case(seed)
        graph = {(int(o), int(t)) for o in observer for t in range(r.shape[0]) if (o + t) % 2 == 0}
        seen |= set(reference_associate(observer, z, r, P, *SIGMA, GATE, AMBIGUITY_MARGIN, graph)[1].tolist())
    assert seen == set(range(len(OUTCOMES)))


@pytest.mark.parametrize("seed", range(5))
def test_candidates_contain_every_gated_pair_and_the_k_d_tree_agrees_with_dense(seed: int, monkeypatch) -> None:
    rng = np.random.default_rng(100 + seed)
    n = 150  # above DENSE_ROBOTS: the k-d tree
    r = rng.uniform(0, 30, (n, 2))
    P = spd(rng, n, 0.05, 0.6)
    P[rng.choice(n, 3)] *= 25.0  # a few lost robots: the largest eigenvalue sets everyone's search radius
    r[rng.choice(n, 2)] = np.nan  # no estimate: never a candidate nor an observer's anchor
    observer = rng.choice(n, 60)
    z = np.column_stack([rng.uniform(0.5, 6, 60), rng.uniform(-np.pi, np.pi, 60)])
    det, robot = candidate_pairs(observer, z[:, 0], r, P, GATE, SIGMA[0] ** 2)
    found = set(zip(det.tolist(), robot.tolist(), strict=True))
    var = np.full(60, SIGMA[1] ** 2)
    want = {(i, t) for i in range(60) for t in range(n)
            if t != observer[i] and reference_d2(z[i], observer[i], t, r, P, SIGMA[0], var[i]) <= GATE}  # fmt: skip
    assert want <= found and len(want) > 10
    kd = associate(observer, z, observer, [Prior(r, P)], np.zeros(60, int), n_agents=n, range_std=SIGMA[0],
                   azimuth_std=SIGMA[1], gate=GATE)  # fmt: skip
    monkeypatch.setattr(assoc, "DENSE_ROBOTS", 10**6)
    dense = associate(observer, z, observer, [Prior(r, P)], np.zeros(60, int), n_agents=n, range_std=SIGMA[0],
                      azimuth_std=SIGMA[1], gate=GATE)  # fmt: skip
    assert_array_equal(kd.outcome, dense.outcome) and assert_array_equal(kd.target, dense.target)


@pytest.mark.parametrize("seed", range(40))
def test_the_solver_shortcut_and_both_solvers_give_the_optimal_assignment(seed: int, monkeypatch) -> None:
    rng = np.random.default_rng(seed)
    rows, cols = rng.integers(2, 9), rng.integers(2, 9)
    mask = rng.random((rows, cols)) < 0.4
    row, col = np.nonzero(mask)
    cost = rng.uniform(0, GATE, row.size)
    full = np.full((rows, cols), np.inf)
    full[row, col] = cost

    def objective(chosen):
        assert np.bincount(row[chosen], minlength=rows).max(initial=0) <= 1
        assert np.bincount(col[chosen], minlength=cols).max(initial=0) <= 1
        return cost[chosen].sum() + GATE * (rows - np.count_nonzero(chosen))

    best = min(
        sum(GATE if c is None else full[i, c] for i, c in enumerate(choice))
        for choice in itertools.product(*[[None] + list(np.flatnonzero(mask[i])) for i in range(rows)])
        if len([c for c in choice if c is not None]) == len({c for c in choice if c is not None})
    )
    picks = [assign_pairs(row, col, cost, GATE), assign_pairs(row, col, cost, GATE, solve_all=True)]
    monkeypatch.setattr(assoc, "DENSE_ASSIGNMENT", 0)  # the sparse solver
    picks += [assign_pairs(row, col, cost, GATE, solve_all=True)]
    for chosen in picks:
        assert objective(chosen) == pytest.approx(best, rel=1e-12)


# ----------------------------------------------------------------------------------------------------------
# the rules on constructed cases


def two_robots(gap: float, sd: float = 0.1):
    """Observer 0 at the origin (exact), robots 1 and 2 at (5, 0) and (5, gap), σ ``sd`` per axis."""
    r = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, gap]])
    P = np.array([np.eye(2) * 1e-6, np.eye(2) * sd**2, np.eye(2) * sd**2])
    return r, P, np.array([0, 0]), measure(r[[0, 0]], r[[1, 2]])


def test_two_robots_close_together_give_ambiguous_detections_that_are_dropped() -> None:
    r, P, observer, z = two_robots(gap=0.3)
    got = associate(observer, z, observer, [Prior(r, P)], np.zeros(2, int), n_agents=3, range_std=SIGMA[0],
                    azimuth_std=SIGMA[1], gate=GATE)  # fmt: skip
    assert [OUTCOMES[k] for k in got.outcome] == ["dropped_ambiguous"] * 2
    # each detection is within the gate of both robots, and the rival within the margin
    d2 = [[reference_d2(z[i], 0, t, r, P, SIGMA[0], SIGMA[1] ** 2) for t in (1, 2)] for i in range(2)]
    assert np.all(np.array(d2) < GATE) and abs(d2[0][1] - d2[0][0]) < AMBIGUITY_MARGIN
    # apart, or without the margin, they are made (each to its robot)
    r, P, observer, z = two_robots(gap=2.0)
    far = associate(observer, z, observer, [Prior(r, P)], np.zeros(2, int), n_agents=3, range_std=SIGMA[0],
                    azimuth_std=SIGMA[1], gate=GATE)  # fmt: skip
    assert_array_equal(far.outcome, [CODE["made"]] * 2) and assert_array_equal(far.target, [1, 2])
    r, P, observer, z = two_robots(gap=0.3)
    bold = associate(observer, z, observer, [Prior(r, P)], np.zeros(2, int), n_agents=3, range_std=SIGMA[0],
                     azimuth_std=SIGMA[1], gate=GATE, margin=0.0)  # fmt: skip
    assert_array_equal(bold.outcome, [CODE["made"]] * 2) and assert_array_equal(bold.target, [1, 2])


def test_one_robot_and_two_detections_near_it_drop_both() -> None:
    """Robot 2's estimate is far off: its detection falls in robot 1's gate only, next to robot 1's own."""
    r = np.array([[0.0, 0.0], [5.0, 0.0], [20.0, 20.0]])
    P = np.array([np.eye(2) * 1e-6, np.eye(2) * 0.1**2, np.eye(2) * 0.1**2])
    z = measure(np.zeros((2, 2)), np.array([[5.0, 0.0], [5.0, 0.25]]))
    got = associate(np.array([0, 0]), z, np.array([0, 0]), [Prior(r, P)], np.zeros(2, int), n_agents=3,
                    range_std=SIGMA[0], azimuth_std=SIGMA[1], gate=GATE)  # fmt: skip
    assert sorted(OUTCOMES[k] for k in got.outcome) == ["dropped_ambiguous", "dropped_conflict"]


def test_a_detection_far_from_every_estimate_is_dropped_ungated() -> None:
    r, P, observer, z = two_robots(gap=2.0)
    z = np.vstack([z, [3.0, 2.0], [5.0, 1.0]])  # nothing is predicted there; nor at robot 1's range, 1 rad off
    observer = np.append(observer, [0, 0])
    got = associate(observer, z, observer, [Prior(r, P)], np.zeros(4, int), n_agents=3, range_std=SIGMA[0],
                    azimuth_std=SIGMA[1], gate=GATE)  # fmt: skip
    assert [OUTCOMES[k] for k in got.outcome] == ["made", "made", "dropped_ungated", "dropped_ungated"]
    assert_array_equal(got.target[2:], -1)
    # and a range off by a metre fails the gate too, though the azimuth is exact
    off = associate(np.array([0]), z[:1] + [1.0, 0.0], np.array([0]), [Prior(r, P)], np.zeros(1, int), n_agents=3,
                    range_std=SIGMA[0], azimuth_std=SIGMA[1], gate=GATE)  # fmt: skip
    assert OUTCOMES[off.outcome[0]] == "dropped_ungated"


class Inner:
    """A stand-in filter whose estimate is set by the test; it records what it is handed."""

    name = "stand-in"

    def __init__(self, r, P, heading=None) -> None:
        self.r, self.P, self.heading = np.asarray(r, float), np.asarray(P, float), heading
        self.got: list = []

    def reset(self, initial, rng) -> None:
        self.got = []

    def update(self, measurements) -> None:
        rel = measurements.relative
        assert rel is None or not len(rel) or np.asarray(rel.target).min() >= 0  # never an unlabelled one
        self.got.append(measurements)

    def estimate(self) -> Estimate:
        return Estimate(self.r.copy(), np.zeros_like(self.r), self.P.copy(), self.heading)

    def predict(self, motion) -> None:
        pass

    def stats(self) -> dict:
        return {"inner": 1}

    def innovations(self):
        return np.array([1]), np.array([2]), np.array([0.5])


def wrapped(inner: Inner, n: int, pairs, **kw) -> AssociatingEstimator:
    est = AssociatingEstimator(inner, n_agents=n, pairs=np.asarray(pairs), range_std=SIGMA[0], azimuth_std=SIGMA[1],
                               gate_probability=0.9999, **kw)  # fmt: skip
    est.reset(InitialState(inner.r, np.zeros_like(inner.r)), np.random.default_rng(0))
    return est


def test_the_wrapper_labels_keeps_graph_pairs_counts_and_passes_labelled_batches_untouched() -> None:
    r, P, observer, z = two_robots(gap=2.0)
    est = wrapped(Inner(r, P), 3, [[0, 2]])
    rel = RangeAzimuth(observer, np.full(2, -1), z, tag=np.array([7, 8]))
    est.update(Measurements(np.zeros((3, 2)), rel, step=0))
    handed = est.inner.got[-1].relative
    assert_array_equal(handed.target, [2]) and assert_array_equal(handed.tag, [8]) and est.last_labelled is handed
    # the labelled batch goes in (observer, target) order, whatever order the detections came in
    reversed_rel = RangeAzimuth(np.array([0, 0]), np.full(2, -1), z[::-1], tag=np.array([8, 7]))
    est.update(Measurements(np.zeros((3, 2)), reversed_rel, step=0))
    est.predict(Motion(np.zeros((3, 2)), 0.1))
    wide = wrapped(Inner(r, P), 3, [[0, 1], [0, 2]])
    wide.update(Measurements(np.zeros((3, 2)), reversed_rel, step=0))
    handed = wide.inner.got[-1].relative
    assert_array_equal(handed.target, [1, 2]) and assert_array_equal(handed.tag, [7, 8])
    est = wrapped(Inner(r, P), 3, [[0, 2]])
    est.update(Measurements(np.zeros((3, 2)), rel, step=0))
    assert est.stats() == {"inner": 1, "association": {"made": 1, "dropped_ambiguous": 0, "dropped_ungated": 0,
                                                       "dropped_conflict": 0, "dropped_not_in_graph": 1,
                                                       "stale_prior": 0}}  # fmt: skip
    log = est.assignment_log()
    assert_array_equal(log["tag"], [7, 8]) and assert_array_equal(log["target"], [1, 2])
    assert_array_equal(log["outcome"], [CODE["dropped_not_in_graph"], CODE["made"]])
    assert_array_equal(log["step"], [0, 0]) and assert_array_equal(log["index"], [0, 1])
    est.predict(Motion(np.zeros((3, 2)), 0.1))
    labelled = Measurements(np.zeros((3, 2)), RangeAzimuth(observer, np.array([1, 2]), z), step=1)
    est.update(labelled)
    assert est.inner.got[-1] is labelled  # nothing to associate: the very object
    assert est.name == "stand-in" and est.innovations()[2][0] == 0.5
    assert est.heading is None and est.got is est.inner.got  # other attributes: the inner filter's
    with pytest.raises(AttributeError):
        est.checkpoint  # noqa: B018 (the inner has none: nor has the wrapper)
    every = wrapped(Inner(r, P), 3, [[0, 2]], all_detections=True)
    every.update(Measurements(np.zeros((3, 2)), rel, step=0))
    assert_array_equal(every.inner.got[-1].relative.target, [1, 2])


def test_late_detections_meet_the_prior_of_the_step_they_were_taken_at() -> None:
    r, P, observer, z = two_robots(gap=2.0)
    inner = Inner(r, P)
    for history, outcome in ((3, "made"), (0, "dropped_ungated")):
        est = wrapped(inner, 3, [[0, 1], [0, 2]], history_steps=history)
        inner.r = r.copy()
        est.update(Measurements(np.zeros((3, 2)), None, step=0))
        est.predict(Motion(np.zeros((3, 2)), 0.1))
        inner.r = r + [[0.0, 0.0], [2.0, 0.0], [2.0, 0.0]]  # both targets moved on by 2 m
        late = RangeAzimuth(observer[:1], np.array([-1]), z[:1], taken=np.array([0]))
        est.update(Measurements(np.zeros((3, 2)), late, step=1))
        assert OUTCOMES[est.assignment_log()["outcome"][0]] == outcome
        assert est.counts["stale_prior"] == (0 if history else 1)


def test_body_frame_bearings_use_the_estimated_heading_or_the_compass_or_refuse() -> None:
    r, P, observer, z = two_robots(gap=2.0)
    psi = 0.7  # the observer's heading
    body = z.copy()
    body[:, 1] = wrap_angle(z[:, 1] - psi)
    rel = RangeAzimuth(observer, np.full(2, -1), body)
    compass = np.array([psi, 0.0, 0.0])
    est = wrapped(Inner(r, P), 3, [[0, 1], [0, 2]], frame="body", heading_std=0.01)
    est.update(Measurements(np.zeros((3, 2)), rel, step=0, heading=compass))
    assert_array_equal(est.inner.got[-1].relative.target, [1, 2])
    # the filter's heading (with its variance) wins over the compass
    heading = np.array([psi, np.nan, np.nan])
    est = wrapped(Inner(r, P, heading), 3, [[0, 1], [0, 2]], frame="body",
                  heading_variance=lambda: np.array([1e-4, np.nan, np.nan]))  # fmt: skip
    est.update(Measurements(np.zeros((3, 2)), rel, step=0, heading=compass + 1.0))  # a compass 1 rad off
    assert_array_equal(est.inner.got[-1].relative.target, [1, 2])
    est = wrapped(Inner(r, P), 3, [[0, 1], [0, 2]], frame="body")
    with pytest.raises(ValueError, match=r"observer rows \[0\]: .* needs the observer's heading"):
        est.update(Measurements(np.zeros((3, 2)), rel, step=0))


# ----------------------------------------------------------------------------------------------------------
# scoring after the fact


def test_a_swapped_prior_makes_the_association_err_and_the_score_counts_it() -> None:
    """Robots 1 and 2 are where the filter believes the other is: both associations are wrong."""
    true = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [6.0, 6.0]])
    sensor = RangeAzimuthSensor(np.array([[0, 1], [0, 2], [0, 3]]), range_std=0.0, azimuth_std=0.0,
                                rng=np.random.default_rng(0), max_range=None, occlusion_radius=None,
                                outlier_fraction=0.0, outlier_range=0.0, outlier_start_step=0,
                                association="gated")  # fmt: skip
    believed = true[[0, 2, 1, 3]]
    est = wrapped(Inner(believed, np.tile(np.eye(2) * 0.01, (4, 1, 1))), 4, [[0, 1], [0, 2], [0, 3]])
    for k in range(3):
        rel = sensor.relative(true, k)
        assert_array_equal(rel.target, -1) and assert_array_equal(sensor.last_truth, [1, 2, 3])
        if k == 2:  # a channel between sensor and filter loses the first detection of this step
            rel = RangeAzimuth(rel.observer[1:], rel.target[1:], rel.z[1:], tag=rel.tag[1:])
        est.update(Measurements(np.zeros((3, 2)), rel, step=k))
        est.predict(Motion(np.zeros((4, 2)), 0.1))
    got = score(sensor.truth_log, est.assignment_log)
    assert (got["made"], got["wrong"], got["correct"]) == (8, 5, 3)
    assert (got["delivered"], got["reached"], got["untagged"], got["wanted"], got["wanted_made"]) == (9, 8, 0, 9, 3)
    assert got["wrong_fraction"] == 5 / 8 and got["dropped"]["dropped_ungated"] == 0


def test_truth_log_numbers_detections_and_the_score_reads_columns() -> None:
    log = TruthLog()
    assert_array_equal(log.issue(0, np.array([0, 0]), np.array([1, -1]), np.array([True, False])), [0, 1])
    assert_array_equal(log.issue(1, np.array([2]), np.array([0]), np.array([True])), [2])
    cols = log.arrays()
    assert_array_equal(cols["tag"], [0, 1, 2]) and assert_array_equal(cols["true_target"], [1, -1, 0])
    outcome = [CODE["made"], CODE["made"], CODE["dropped_not_in_graph"], CODE["made"]]
    decisions = {"tag": np.array([1, 0, 2, -1]), "target": np.array([1, 1, 0, 2]), "outcome": np.array(outcome)}
    got = score(log, decisions)
    # tag 1 was no robot: wrong whatever it was given; tag 2 assigned right but not fused; tag -1 unscored
    assert (got["made"], got["wrong"], got["assigned"], got["assigned_wrong"], got["untagged"]) == (2, 1, 3, 1, 1)


# ----------------------------------------------------------------------------------------------------------
# whole runs


def components_of(monkeypatch):
    """Capture the components ``run_episode`` makes."""
    import sim.episode as episode

    made = {}
    real = episode.make_components

    def spy(*a, **k):
        made["parts"] = real(*a, **k)
        return made["parts"]

    monkeypatch.setattr(episode, "make_components", spy)
    return made


def test_gated_paper10_on_the_point_plant_is_the_oracle_run_bit_for_bit(monkeypatch, paper10_setup) -> None:
    """The robots are far apart next to their covariances: every association is right, the measurements reach
    the filter in the sensor's order, so the run is the oracle's to the bit."""
    from sim.compose import RunOptions, Setup
    from sim.episode import run_episode
    from sim.scenario.schema import revise
    from sim.sensors.association_score import score_run

    made = components_of(monkeypatch)
    options = RunOptions(seed=0)
    oracle = run_episode(paper10_setup, options)
    assert "association" not in oracle.estimator_stats
    scenario = paper10_setup.scenario
    gated_scenario = revise(scenario, sensor=dataclasses.replace(scenario.sensor, association="gated"))
    gated_setup = Setup.from_scenario(gated_scenario)
    gated = run_episode(gated_setup, options)
    for field in ("r", "v", "r_hat", "v_hat", "P", "u"):
        assert_array_equal(getattr(gated, field), getattr(oracle, field))
    counts = gated.estimator_stats["association"]
    got = score_run(made["parts"].sensors, made["parts"].estimator)
    assert got["wrong"] == 0 and got["made"] == got["delivered"] == counts["made"] > 2000
    assert counts["made"] == sum(v for k, v in counts.items() if k in OUTCOMES)


# ----------------------------------------------------------------------------------------------------------
# the lidar's blobs (MuJoCo)


def lidar(p, pairs, rays=360, **kw):
    from sim.sensors.compass import Compass
    from sim.sensors.lidar import LidarSensor

    kw = {"all_detections": False, **kw}
    return LidarSensor(p.physics, np.asarray(pairs), range_std=0.0, azimuth_std=0.0, rng=np.random.default_rng(0),
                       rays=rays, max_range=20.0, min_hits=2, compass=Compass(p.physics, 0.0, np.random.default_rng(1)),
                       frame="world", **kw)  # fmt: skip


@pytest.mark.parametrize(("distance", "azimuth"), [(1.0, 0.0), (4.0, 0.7), (7.5, -2.0), (3.0, -np.pi + 0.002)])
def test_a_lone_robot_is_one_blob_measured_as_the_oracle_measures_it(distance, azimuth) -> None:
    """Azimuth 0 at heading 0: the blob runs through ray 0 (the ring is cyclic)."""
    from tests.conftest import mujoco_plant

    target = distance * np.array([np.cos(azimuth), np.sin(azimuth)])
    p = mujoco_plant([[0.0, 0.0], target], dt=0.1)
    oracle, gated = lidar(p, [[0, 1], [1, 0]]).relative(), lidar(p, [[0, 1], [1, 0]], association="gated")
    rel = gated.relative()
    assert_array_equal(rel.observer, [0, 1]) and assert_array_equal(rel.target, [-1, -1])
    assert_array_equal(gated.last_truth, [1, 0]) and assert_array_equal(rel.tag, [0, 1])
    assert_allclose(rel.z, oracle.z, atol=1e-12)
    assert gated.stats()["lidar_blobs"] == 2 and gated.stats()["lidar_missed_pairs"] == 0


def test_two_robots_side_by_side_give_two_blobs_or_none_never_one_misfitted() -> None:
    """Two robots 0.72 m apart (the closest the plant allows), side by side across the line of sight, at 5 to
    18 m: where a ray passes between them, two blobs, each measured to 1e-5 m; where none does, one blob of
    both whose circle fit misses its hits by 0.2 m or more (one robot's: 1e-7 m), rejected and counted."""
    from tests.conftest import mujoco_plant

    outcomes = set()
    for distance, offset in itertools.product((5.0, 10.0, 12.0, 18.0), (0.05, 0.1, 0.13)):
        p = mujoco_plant([[0.0, 0.0], [distance, -0.36 + offset], [distance, 0.36 + offset]], dt=0.1)
        s = lidar(p, [[0, 1], [0, 2]], association="gated")
        rel = s.relative()
        mine = rel.observer == 0
        truth = s.last_truth[mine]
        assert np.all(truth >= 0) and s.mixed_blobs == 0  # every delivered blob is one robot
        assert_allclose(rel.z[mine], measure(p.r[[0] * truth.size], p.r[truth]), atol=1e-5)
        outcomes.add((int(mine.sum()), s.rejected_blobs))
    assert (2, 0) in outcomes and (0, 1) in outcomes  # both happen in this sweep


def test_gated_lidar_delivers_every_observers_blobs_without_the_geom_map(monkeypatch) -> None:
    """Observers are the graph's (every robot with all_detections); the blobs are formed with the geom ids
    replaced by any chassis' (the detector knows only that a surface is a robot's): the same blobs."""
    from tests.conftest import PAPER10_REFERENCE, mujoco_plant

    p = mujoco_plant(PAPER10_REFERENCE, dt=0.1, initial_heading=np.linspace(0, 6, 10))
    pairs = np.array([[3, 0], [4, 1], [5, 2], [6, 3], [7, 8], [8, 4], [9, 5], [9, 6], [9, 7]])
    s = lidar(p, pairs, association="gated")
    rel = s.relative()
    assert set(rel.observer.tolist()) == set(pairs[:, 0].tolist()) and len(rel) > pairs.shape[0]
    keys = set(zip(rel.observer.tolist(), s.last_truth.tolist(), strict=True))
    assert set(map(tuple, pairs.tolist())) <= keys and s.stats()["lidar_missed_pairs"] == 0
    oracle = lidar(p, pairs, all_detections=True).relative()
    want = dict(zip(zip(oracle.observer.tolist(), oracle.target.tolist(), strict=True), oracle.z, strict=True))
    for o, t, z in zip(rel.observer.tolist(), s.last_truth.tolist(), rel.z, strict=True):
        assert_allclose(z, want[(o, t)], atol=1e-12)
    blind = lidar(p, pairs, association="gated")
    blind._geom_target = np.where(blind._geom_target >= 0, 0, -1)  # identity gone: the blobs cannot change
    again = blind.relative()
    assert_array_equal(again.z, rel.z) and assert_array_equal(again.observer, rel.observer)
    every = lidar(p, pairs, association="gated", all_detections=True).relative()
    assert set(every.observer.tolist()) == set(range(10))


@pytest.mark.slow
def test_gated_paper10_on_mujoco_associates_every_detection_right_and_is_the_oracle_run(monkeypatch) -> None:
    """Every blob a lidar sees is delivered and associated right; the graph pairs' blobs are the oracle's
    detections (the same hits, fitted in the same order, the oracle's noise rows) and reach the filter in the
    oracle's order: the run is the oracle's bit for bit."""
    from sim.compose import RunOptions, Setup
    from sim.episode import run_episode
    from sim.scenario import load_scenario
    from sim.scenario.schema import revise
    from sim.sensors.association_score import score_run
    from tests.conftest import SCENARIOS

    made = components_of(monkeypatch)
    scenario = load_scenario(SCENARIOS / "paper10_mujoco.toml")
    assert scenario.sensor.association_for("mujoco") == "gated"
    options = RunOptions(seed=0, travel_time=20.0)
    result = run_episode(Setup.from_scenario(scenario), options)
    got = score_run(made["parts"].sensors, made["parts"].estimator)
    counts = result.estimator_stats["association"]
    assert got["wrong"] == 0 and got["wanted_made"] == got["wanted"] == counts["made"] > 3000
    assert counts["dropped_not_in_graph"] > 4 * counts["made"]  # every robot a lidar sees is delivered
    assert result.plant_stats["lidar_blobs_mixed"] == 0
    oracle_scenario = revise(scenario, sensor=dataclasses.replace(scenario.sensor, association="oracle"))
    oracle = run_episode(Setup.from_scenario(oracle_scenario), options)
    for field in ("r", "r_hat", "P", "u"):
        assert_array_equal(getattr(result, field), getattr(oracle, field))
