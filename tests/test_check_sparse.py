"""``cdcl check`` without the dense eigenvalues of A (issue 28 part 6): the spectral radius from ARPACK.

``control.laws.spectral_radius_sparse`` (the largest-magnitude eigenvalues of the sparse loop matrix) against
the dense radius (``spectral_radius`` from ``eig_A``, itself tested against the dense loop matrix in
``tests/test_bounds.py``) on paper10 and a generated 100-follower formation with anchors, at the scenario's
gains and at gains where a fast mode (λ near -2) sets the radius instead of the slow ones near 0. Measured
agreement: within 1e-14 relative on every case here (3.7e-14 on a 1,000-follower formation); the tolerance is
1e-12. A mutation to ``which="LR"`` (largest real part) fails the fast-mode cases, ``"SM"`` all of them.
"""

from __future__ import annotations

import numpy as np
import pytest

from control.laws import spectral_radius, spectral_radius_sparse
from sim.compose import Setup
from sim.scenario import load_scenario
from sim.studies import check
from tests.conftest import PAPER10

# (g1, g2, dt): the scenarios', a complex pair far from the real axis, a fast mode near -2 (unstable: the radius is
# still defined)
GAINS = [(6.0, 9.0, 0.1), (2.0, 30.0, 0.3), (9.0, 4.0, 0.2)]


@pytest.fixture(scope="module")
def generated100(tmp_path_factory) -> Setup:
    from sim.cli import main

    path = tmp_path_factory.mktemp("sparse") / "g100.toml"
    assert main(["generate", "--followers", "100", "--anchors", "10", "--seed", "1", str(path)]) == 0
    return Setup.from_scenario(load_scenario(path))


@pytest.mark.parametrize("gains", GAINS)
@pytest.mark.parametrize("which", ["paper10", "generated100"])
def test_the_sparse_radius_is_the_dense_one(which, gains, paper10_setup, generated100) -> None:
    f = {"paper10": paper10_setup, "generated100": generated100}[which].formation
    dense = spectral_radius(f, *gains)
    assert spectral_radius_sparse(f, *gains) == pytest.approx(dense, rel=1e-12, abs=0)


def test_a_fast_mode_sets_the_radius_at_the_third_gains(generated100) -> None:
    # the case that tells "largest magnitude" from "largest real part": the dominant eigenvalue is negative
    f = generated100.formation
    lam = np.linalg.eigvals(check_loop_dense(f, *GAINS[2]))
    top = lam[np.argmax(np.abs(lam))]
    assert top.real < 0 and np.abs(top) > np.max(lam.real)


def check_loop_dense(f, g1, g2, dt):
    from control.laws import follower_loop_matrix

    return follower_loop_matrix(f, g1, g2, dt)


def test_check_names_its_method_and_skips_eig_a_above_the_dense_size(generated100, monkeypatch) -> None:
    dense = check.check_report(generated100)
    assert dense["spectral_radius_method"] == "dense eigenvalues of A" and "eig_A_skipped" not in dense
    monkeypatch.setattr(check, "DENSE_EIG_MAX_AGENTS", 50)
    report = check.check_report(generated100)
    assert "eig_A" not in report
    n = report["agents"]
    assert report["eig_A_skipped"] == f"the eigenvalues of A were not computed: {n} agents, over 50 (O(N^3) time)"
    assert report["spectral_radius_method"].startswith("ARPACK")
    assert report["spectral_radius"] == pytest.approx(dense["spectral_radius"], rel=1e-12)
    assert "ARPACK" in check.describe_check(report)


def test_paper10_goes_through_arpack() -> None:
    from control.laws import SPARSE_FROM_STATES

    f = Setup.from_scenario(load_scenario(PAPER10)).formation
    assert 2 * f.follower_index.size >= SPARSE_FROM_STATES  # not the dense fallback of tiny loops
