"""Speed and memory of point-plant episodes (issue 2 targets), printed as ratios to their targets.

    .venv/bin/python bench/bench_episode.py

- a 25-second noise-free paper10 episode (250 steps of 10 agents): target under 10 ms wall;
- peak memory (max RSS) of ``cdcl run`` on paper10, point plant: target under 200 MB.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.compose import RunOptions, Setup  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.scenario.schema import revise  # noqa: E402

EPISODE_TARGET_S = 0.010
MEMORY_TARGET_MB = 200.0


def episode_speed(repeats: int = 200) -> None:
    scenario = load_scenario(ROOT / "scenarios" / "paper10.toml")
    scenario = revise(scenario, time=scenario.time.__class__(dt=0.1, travel_time=10.0, settle_time=15.0))
    setup = Setup.from_scenario(scenario)
    options = RunOptions(estimator="truth", noise=False)
    run_episode(setup, options)  # warm-up
    loop, total = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        result = run_episode(setup, options)
        total.append(time.perf_counter() - start)
        loop.append(result.wall_time_s)
    best, median = min(total), sorted(total)[len(total) // 2]
    print(f"paper10 noise-free episode, {result.t[-1]:.0f} s simulated, {result.t.size - 1} steps, {repeats} repeats")
    print(f"  whole run_episode: median {1e3 * median:.2f} ms, best {1e3 * best:.2f} ms "
          f"({1 / median:.0f} episodes/s); median/target = {median / EPISODE_TARGET_S:.2f}")  # fmt: skip
    print(f"  control loop only: median {1e3 * sorted(loop)[len(loop) // 2]:.2f} ms, "
          f"real-time factor {result.t[-1] / sorted(loop)[len(loop) // 2]:.0f}x")  # fmt: skip


def run_memory() -> None:
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "sim.cli", "run", str(ROOT / "scenarios" / "paper10.toml"), "--out", out]
        cmd += ["--estimator", "truth", "--noise", "off"]
        subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # Linux: kilobytes
    print(f"cdcl run paper10 (point plant): peak RSS {peak_mb:.0f} MB; peak/target = {peak_mb / MEMORY_TARGET_MB:.2f}")


if __name__ == "__main__":
    episode_speed()
    run_memory()
