"""Pinned outputs: ``cdcl run`` of paper10 (point plant, joint filter) and paper10_mujoco, seed 0, bit for bit.

``tests/golden/<scenario>_seed0/`` holds the ``summary.json`` and ``trajectory.npz`` these commands wrote
when the files were last refreshed; a change to the code that moves any bit of them fails here. A change
that is meant to change the results refreshes them with ``make golden`` and says why in its commit.
Only the timing keys of the summary (``wall_time_s``, ``real_time_factor``) are left out.

Bit for bit holds for the numerical libraries the files were written with (``versions.json``, written by
``make golden``). Another release of numpy, scipy, mujoco or numba may round differently: a fresh install on
2026-12-17 (numpy 2.4.6, scipy 1.17.1) moved paper10's arrays by at most 8.4e-13 of each array's largest
magnitude, both plants. With other versions, every number must then agree to ``CROSS_VERSION_RTOL`` of its
array's (or the summary value's) magnitude, a thousand times that and far below what any change to the code
moves (the smallest real change pinned so far moved the tracking error by 1.5e-3 relative).
"""

from __future__ import annotations

import json
from importlib.metadata import version

import numpy as np
import pytest

from sim.cli import main
from tests.conftest import ROOT, SCENARIOS

GOLDEN = ROOT / "tests" / "golden"
TIMING_KEYS = ("wall_time_s", "real_time_factor")
LIBRARIES = ("numpy", "scipy", "mujoco", "numba")  # numba: the MuJoCo loop's kernels (compiled.py)
CROSS_VERSION_RTOL = 1e-9


def library_versions() -> dict[str, str]:
    return {name: version(name) for name in LIBRARIES}


def _close(got, want, rtol: float):
    """``got`` equals ``want`` with every float within ``rtol`` of its own magnitude (nested dicts/lists)."""
    if isinstance(want, dict):
        return isinstance(got, dict) and got.keys() == want.keys() and all(_close(got[k], want[k], rtol) for k in want)
    if isinstance(want, list):
        same_length = isinstance(got, list) and len(got) == len(want)
        return same_length and all(_close(g, w, rtol) for g, w in zip(got, want, strict=True))
    if isinstance(want, float) and isinstance(got, float):
        return got == want or abs(got - want) <= rtol * max(abs(want), abs(got))
    return got == want


def _without_timing(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


@pytest.mark.parametrize("scenario", ["paper10", "paper10_mujoco"])
def test_outputs_are_identical_to_the_pinned_ones(scenario, tmp_path):
    out = tmp_path / scenario
    args = ["run", str(SCENARIOS / f"{scenario}.toml"), "--seed", "0", "--out", str(out), "--no-rrd", "--no-figures"]
    assert main(args) == 0
    pinned = GOLDEN / f"{scenario}_seed0"
    exact = json.loads((GOLDEN / "versions.json").read_text()) == library_versions()
    got = json.loads((out / "summary.json").read_text())
    want = json.loads((pinned / "summary.json").read_text())
    if exact:
        assert _without_timing(got) == _without_timing(want)
    else:
        assert _close(_without_timing(got), _without_timing(want), CROSS_VERSION_RTOL)
    with np.load(out / "trajectory.npz") as a, np.load(pinned / "trajectory.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in b.files:
            x, y = a[key], b[key]
            assert x.dtype == y.dtype and x.shape == y.shape, key
            if x.dtype.kind == "f":
                slack = 0.0 if exact else CROSS_VERSION_RTOL * float(np.nanmax(np.abs(y), initial=0.0))
                with np.errstate(invalid="ignore"):  # inf - inf: equal infinities are caught by x == y
                    differ = ~((x == y) | (np.abs(x - y) <= slack) | (np.isnan(x) & np.isnan(y)))
                worst = float(np.nanmax(np.abs(x - y))) if differ.any() else 0.0
                assert not differ.any(), f"{key}: {int(differ.sum())} values differ, by up to {worst:.3g}"
            else:
                np.testing.assert_array_equal(x, y, err_msg=key)


def test_the_cross_version_comparison_still_catches_a_real_change():
    want = {"a": 0.4061, "b": [1.0, 2.0], "c": "joint", "d": 3}
    assert _close({"a": 0.4061 * (1 + 1e-12), "b": [1.0, 2.0 * (1 - 1e-12)], "c": "joint", "d": 3}, want, 1e-9)
    assert not _close({**want, "a": 0.4061 * (1 + 1e-6)}, want, 1e-9)  # far smaller than any real change so far
    assert not _close({**want, "b": [1.0, 2.0, 3.0]}, want, 1e-9)
    assert not _close({**want, "c": "ci"}, want, 1e-9)
