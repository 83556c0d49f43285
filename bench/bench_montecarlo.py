"""Monte Carlo throughput, parallel efficiency and memory (issue 6 targets), measured in one run.

    .venv/bin/python bench/bench_montecarlo.py [--runs 40] [--big 1000]

- runs per second of point-plant paper10 episodes with the joint filter on 1 and 2 workers; parallel
  efficiency (target >= 0.8 on 2 workers);
- peak memory per worker and of the parent in a large Monte Carlo (memory stays flat in the number of runs:
  per-run summaries and per-step sums are kept, not trajectories).
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sim  # noqa: E402,F401  (single-threaded BLAS before numpy)
from sim.compose import RunOptions, Setup  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.studies.montecarlo import LocalExecutor, monte_carlo  # noqa: E402

OPTIONS = RunOptions(seed=1, estimator="joint", noise=True, travel_time=20.0)


def throughput(setup: Setup, runs: int, workers: int) -> float:
    executor = LocalExecutor(workers)
    try:
        monte_carlo(setup, OPTIONS, 2 * workers, executor)  # warm-up: start the pool, solve the plan per worker
        start = time.perf_counter()
        monte_carlo(setup, dataclasses.replace(OPTIONS, seed=2), runs, executor)
        return runs / (time.perf_counter() - start)
    finally:
        executor.close()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--big", type=int, default=1000)
    args = parser.parse_args()
    setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10.toml"))
    one = throughput(setup, args.runs, 1)
    two = throughput(setup, args.runs, 2)
    print(f"paper10, joint filter, T = 20 s ({args.runs} runs): {one:.1f} runs/s on 1 worker, {two:.1f} on 2")
    print(f"  parallel efficiency on 2 workers: {two / (2 * one):.2f} (target >= 0.8)")

    executor = LocalExecutor(2)
    try:
        start = time.perf_counter()
        summary, _ = monte_carlo(setup, dataclasses.replace(OPTIONS, seed=3), args.big, executor)
        wall = time.perf_counter() - start
    finally:
        executor.close()
    parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    workers = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(
        f"{args.big}-run Monte Carlo on 2 workers: {wall:.1f} s, violation probability "
        f"{summary['violation_probability']:.3f}; peak RSS parent {parent:.0f} MB, largest worker {workers:.0f} MB"
    )


if __name__ == "__main__":
    main()
