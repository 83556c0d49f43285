"""The formation's weights and matrices against the paper's identities, and every assumption's error."""

from __future__ import annotations

import numpy as np
import pytest

from control.formation import Formation, FormationError
from tests.conftest import PAPER10_FINAL, PAPER10_IDS, PAPER10_IN_NEIGHBORS, PAPER10_REFERENCE


def test_minus_A_inverse_B_is_alpha(paper10_formation):
    f = paper10_formation
    np.testing.assert_allclose(-np.linalg.solve(f.A, f.B), f.alpha, atol=1e-12)


def test_weights_sum_to_one_and_reproduce_reference(paper10_formation):
    f = paper10_formation
    for i, w in f.weights.items():
        nbrs = [int(np.flatnonzero(f.ids == j)[0]) for j in f.in_neighbors[i]]
        assert np.all(w > 0)
        assert w.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(w @ f.reference[nbrs], f.reference[f.ids == i][0], atol=1e-12)
    np.testing.assert_allclose(f.W.sum(axis=1), 0.0, atol=1e-12)  # -1 on the own column


def test_W_structure_and_M_matrix(paper10_formation):
    f = paper10_formation
    A, B = f.A, f.B
    np.testing.assert_array_equal(np.diag(A), -1.0)
    assert np.all(B >= 0) and np.all(A - np.diag(np.diag(A)) >= 0)
    # -A is a nonsingular M-matrix: its inverse is entrywise non-negative, eigenvalues in the right half-plane
    assert np.all(np.linalg.inv(-A) >= -1e-12)
    eig = f.eig_A()
    assert np.all(eig.real < 0) and np.all(eig.real >= -2 - 1e-12)


def test_desired_positions_equal_homogeneous_map(paper10_formation):
    # two implementations: the affine combination of the leaders, and the paper's Q r0 + d
    f = paper10_formation
    np.testing.assert_allclose(
        f.desired_positions(PAPER10_FINAL), f.transform.apply(PAPER10_FINAL, f.reference), atol=1e-12
    )
    np.testing.assert_allclose(f.desired_positions(f.reference[:3]), f.reference, atol=1e-12)


def test_containment_of_reference_is_positive(paper10_formation):
    c = paper10_formation.containment(PAPER10_REFERENCE)
    assert c.shape == (7,) and np.all(c > 0)
    moved = PAPER10_REFERENCE.copy()
    moved[3] = [-1.0, 1.0]  # follower 4 pushed out of the leading triangle
    assert paper10_formation.containment(moved)[0] < 0


def formation(reference=None, neighbors=None, leaders=(1, 2, 3)) -> Formation:
    ref = PAPER10_REFERENCE if reference is None else reference
    return Formation(PAPER10_IDS, ref, leaders, PAPER10_IN_NEIGHBORS if neighbors is None else neighbors)


def with_neighbors(i, nbrs):
    return {**PAPER10_IN_NEIGHBORS, i: nbrs}


def moved(i, xy):
    ref = PAPER10_REFERENCE.copy()
    ref[i - 1] = xy
    return ref


@pytest.mark.parametrize(
    ("kwargs", "agent", "field", "message"),
    [
        ({"reference": moved(3, [10.0, 1e-7])}, None, "position", "leaders 1, 2, 3 do not form a triangle"),
        ({"neighbors": with_neighbors(5, (2, 4))}, 5, "in_neighbors", "exactly three distinct in-neighbours"),
        ({"neighbors": with_neighbors(5, (2, 4, 4))}, 5, "in_neighbors", "exactly three distinct"),
        ({"neighbors": with_neighbors(5, (2, 4, 5))}, 5, "in_neighbors", "lists itself"),
        (
            {"neighbors": with_neighbors(5, (2, 4, 42))},
            5,
            "in_neighbors",
            "in-neighbour 42 of follower 5 does not",
        ),
        ({"neighbors": with_neighbors(9, (4, 6, 7))}, 9, "in_neighbors", "not strictly inside the triangle"),
        ({"neighbors": with_neighbors(4, (1, 2, 9))}, 4, "in_neighbors", "not strictly inside the triangle"),
        (
            {"neighbors": {k: v for k, v in PAPER10_IN_NEIGHBORS.items() if k != 7}},
            7,
            "in_neighbors",
            "no in-n",
        ),
        ({"leaders": (1, 2)}, None, "role", "exactly three distinct leaders"),
        ({"leaders": (1, 2, 99)}, 99, "role", "leader 99 is not an agent"),
    ],
)
def test_violated_assumptions(kwargs, agent, field, message):
    with pytest.raises(FormationError, match=message) as info:
        formation(**kwargs)
    assert info.value.agent_id == agent
    assert info.value.field == field


def test_unreachable_followers_are_rejected():
    # followers 11..14 listen only to each other: no path from a leader, so -A is singular. (With strictly
    # positive barycentric weights such a closed group cannot exist geometrically, so the graph check comes
    # first and names the real problem.)
    ids = np.arange(1, 15)
    ref = np.vstack([PAPER10_REFERENCE, [[9.0, 5.0], [11.0, 5.0], [10.0, 7.0], [10.0, 5.7]]])
    nbrs = {**PAPER10_IN_NEIGHBORS, 14: (11, 12, 13), 11: (12, 13, 14), 12: (11, 13, 14), 13: (11, 12, 14)}
    with pytest.raises(FormationError, match=r"followers \[11, 12, 13, 14\] are not reached from any leader"):
        Formation(ids, ref, (1, 2, 3), nbrs)
    with pytest.raises(FormationError, match=r"-A is not a nonsingular M-matrix"):
        Formation(ids, ref, (1, 2, 3), nbrs)


def test_follower_outside_leading_triangle_is_rejected():
    # follower 11 sits below the side 1-2 of the leading triangle
    ids = np.arange(1, 12)
    ref = np.vstack([PAPER10_REFERENCE, [[10.0, -0.5]]])
    nbrs = {**PAPER10_IN_NEIGHBORS, 11: (1, 2, 4)}
    with pytest.raises(FormationError, match="follower 11 is not strictly inside the leading triangle"):
        Formation(ids, ref, (1, 2, 3), nbrs)


def test_consensus_is_W_times_x_on_both_paths_and_the_loop_never_builds_the_dense_W(tmp_path):
    """Below DENSE_BELOW agents the dense product (bit-identical to the golden runs), above it the sparse
    one: both equal a product written out here from the weights, to rounding (measured 4e-16 relative);
    a 2,000-agent formation's loop path allocates no (N-3) x N array."""
    import tracemalloc

    from control import formation as fm
    from sim.compose import build_formation
    from sim.scenario import load_scenario
    from sim.scenario.generate import GenerateOptions, write_generated

    rng = np.random.default_rng(7)
    for followers in (20, 400):
        path = tmp_path / f"g{followers}.toml"
        write_generated(path, GenerateOptions(followers=followers, seed=1))
        f = build_formation(load_scenario(path))
        assert (f.n_agents < fm.DENSE_BELOW) == (followers == 20)
        x = rng.standard_normal((f.n_agents, 2)) * 50.0
        row = {int(i): k for k, i in enumerate(f.ids)}
        expected = np.array([f.weights[int(i)] @ x[[row[j] for j in f.in_neighbors[int(i)]]] - x[k]
                             for k, i in zip(f.follower_index, f.follower_ids, strict=True)])  # fmt: skip
        np.testing.assert_allclose(f.consensus(x), expected, rtol=1e-12, atol=1e-12)
    path = tmp_path / "g2000.toml"
    write_generated(path, GenerateOptions(followers=1997, seed=1))
    scenario = load_scenario(path)
    tracemalloc.start()
    f = build_formation(scenario)
    f.consensus(np.ones((f.n_agents, 2)))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert "W" not in f.__dict__  # the dense W was never built
    assert peak < 0.25 * 8 * (f.n_agents - 3) * f.n_agents, peak  # a dense W alone would be 32 MB
