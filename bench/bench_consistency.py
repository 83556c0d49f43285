"""Consistency of every filter kind in the closed loop on paper10 (point plant, noise on), as a table.

    .venv/bin/python bench/bench_consistency.py [--runs 50] [--travel-time 25]

The Monte Carlo of ``tests/test_localization.py`` (root ``SeedSequence(2027)``, one seed per run, the same
seeds for every kind): for each kind, the position RMSE of the followers over runs and steps, its ratio to
the joint filter's, the ANEES (the run-averaged NEES divided by its dimension 2), the fraction of update
times (and followers) at which the run-averaged NEES lies below, inside and above its two-sided 95%
chi-square interval, the number of safe runs and the wall time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from estimator.consistency import average_bounds  # noqa: E402
from sim.compose import RunOptions, Setup  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.runs.episode import position_nees  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402

KINDS = ("joint", "decentralized", "ci", "joint_sparse", "naive")


def monte_carlo(setup: Setup, kind: str, runs: int, travel_time: float) -> dict[str, float]:
    F = setup.formation.follower_index
    nees, safe, squared = [], 0, []
    start = time.perf_counter()
    for seed in np.random.SeedSequence(2027).spawn(runs):
        result = run_episode(setup, RunOptions(seed=seed, estimator=kind, travel_time=travel_time))
        nees.append(position_nees(result, F))
        safe += bool(result.safety.safe)
        squared.append(np.sum((result.r_hat[:, F] - result.r[:, F]) ** 2, axis=-1))
    averaged = np.mean(nees, axis=0)  # (K, followers): the run-averaged NEES
    low, high = average_bounds(runs, dof=2)
    return {
        "rmse_cm": 100.0 * float(np.sqrt(np.mean(squared))),
        "anees": float(np.mean(averaged)) / 2.0,
        "below": float(np.mean(averaged < low)),
        "inside": float(np.mean((averaged >= low) & (averaged <= high))),
        "above": float(np.mean(averaged > high)),
        "safe": safe,
        "seconds": time.perf_counter() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--travel-time", type=float, default=25.0)
    args = parser.parse_args()
    setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10.toml"))
    low, high = average_bounds(args.runs, dof=2)
    print(f"paper10, point plant, T = {args.travel_time} s, {args.runs} runs; 95% interval of the run-averaged "
          f"NEES [{low:.2f}, {high:.2f}]")  # fmt: skip
    print(f"{'kind':<14} {'RMSE cm':>8} {'x joint':>8} {'ANEES':>6} {'below':>6} {'inside':>7} {'above':>6} "
          f"{'safe':>6} {'wall s':>7}")  # fmt: skip
    joint = None
    for kind in KINDS:
        s = monte_carlo(setup, kind, args.runs, args.travel_time)
        joint = joint or s["rmse_cm"]
        fractions = f"{s['below']:>6.1%} {s['inside']:>7.1%} {s['above']:>6.1%}"
        print(f"{kind:<14} {s['rmse_cm']:>8.2f} {s['rmse_cm'] / joint:>8.2f} {s['anees']:>6.2f} {fractions} "
              f"{s['safe']:>3d}/{args.runs:<2d} {s['seconds']:>7.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
