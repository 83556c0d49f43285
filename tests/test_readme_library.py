"""The README's "As a library" example runs as written, and does what its comments say."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.conftest import ROOT


def readme_library_code() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## As a library", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the section holds one Python example"
    return blocks[0]


def test_the_example_is_the_documented_one():
    code = readme_library_code()
    for call in ("sim.load(", "sim.run(", "run.save(", "sim.tstar(", "sim.montecarlo(", "sim.revise("):
        assert call in code, call


@pytest.mark.slow
def test_the_readme_library_example_runs_as_written(tmp_path):
    """Run in a fresh interpreter from a scratch folder that sees the repository's scenarios, then check what
    the comments promise: a run folder like ``cdcl run``'s, a T*, 50 Monte Carlo runs, a validated variant."""
    (tmp_path / "scenarios").symlink_to(ROOT / "scenarios")
    check = (
        "\nassert isinstance(run.safe, bool) and run.summary['estimator'] == 'ci' and run.result.r.shape[1] == 10"
        "\nassert t.t_star is None or t.t_star > 0; assert t.summary['runs_per_candidate'] == 20"
        "\nassert len(mc.runs) == 50 and mc.summary['runs'] == 50"
        "\nassert variant.time.travel_time == 30.0 and scenario.time.travel_time == 12.0"
        "\nprint('ok')"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", readme_library_code() + check], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)  # fmt: skip
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-3000:]
    out = tmp_path / "runs" / "x"
    assert {"summary.json", "trajectory.npz", "run.rrd"} <= {p.name for p in out.iterdir()}
    assert len(list((out / "figures").glob("*.png"))) >= 3
