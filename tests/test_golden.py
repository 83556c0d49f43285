"""Pinned outputs: ``cdcl run`` of paper10 (point plant, joint filter) and paper10_mujoco, seed 0, bit for bit.

``tests/golden/<scenario>_seed0/`` holds the ``summary.json`` and ``trajectory.npz`` these commands wrote
when the files were last refreshed; a change to the code that moves any bit of them fails here. A change
that is meant to change the results refreshes them with ``make golden`` and says why in its commit.
Only the timing keys of the summary (``wall_time_s``, ``real_time_factor``) are left out.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim.cli import main
from tests.conftest import ROOT, SCENARIOS

GOLDEN = ROOT / "tests" / "golden"
TIMING_KEYS = ("wall_time_s", "real_time_factor")


def _without_timing(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


@pytest.mark.parametrize("scenario", ["paper10", "paper10_mujoco"])
def test_outputs_are_identical_to_the_pinned_ones(scenario, tmp_path):
    out = tmp_path / scenario
    args = ["run", str(SCENARIOS / f"{scenario}.toml"), "--seed", "0", "--out", str(out), "--no-rrd", "--no-figures"]
    assert main(args) == 0
    pinned = GOLDEN / f"{scenario}_seed0"
    got = json.loads((out / "summary.json").read_text())
    want = json.loads((pinned / "summary.json").read_text())
    assert _without_timing(got) == _without_timing(want)
    with np.load(out / "trajectory.npz") as a, np.load(pinned / "trajectory.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in b.files:
            x, y = a[key], b[key]
            assert x.dtype == y.dtype and x.shape == y.shape, key
            if x.dtype.kind == "f":
                differ = ~((x == y) | (np.isnan(x) & np.isnan(y)))
                worst = float(np.nanmax(np.abs(x - y))) if differ.any() else 0.0
                assert not differ.any(), f"{key}: {int(differ.sum())} values differ, by up to {worst:.3g}"
            else:
                np.testing.assert_array_equal(x, y, err_msg=key)
