"""Shared fixtures: the paper's reference configuration (DESIGN.md section 4)."""

from __future__ import annotations

import os

# as the command line does (sim/__init__.py), before numpy is first imported: tiny matrices, no BLAS threads
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from control.formation import Formation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
PAPER10 = SCENARIOS / "paper10.toml"

PAPER10_IDS = np.arange(1, 11)
PAPER10_REFERENCE = np.array(
    [[0, 0], [20, 0], [10, 17.3205], [4.5, 2.6], [15.5, 2.6], [10.0, 12.6], [7.0, 5.8], [13.0, 8.2],
     [12.9, 4.6], [9.8, 8.6]], dtype=float,
)  # fmt: skip
PAPER10_IN_NEIGHBORS = {4: (1, 5, 6), 5: (2, 4, 6), 6: (3, 4, 5), 7: (1, 5, 6), 8: (3, 5, 10), 9: (2, 4, 6),
                        10: (3, 4, 5)}  # fmt: skip
PAPER10_FINAL = np.array([[20.684, 9.924], [42.335, 22.424], [24.581, 28.174]])


@pytest.fixture(scope="session")
def paper10_formation() -> Formation:
    return Formation(PAPER10_IDS, PAPER10_REFERENCE, (1, 2, 3), PAPER10_IN_NEIGHBORS)


@pytest.fixture(scope="session")
def paper10_setup():
    from sim.episode import Setup
    from sim.scenario import load_scenario

    return Setup.from_scenario(load_scenario(PAPER10))
