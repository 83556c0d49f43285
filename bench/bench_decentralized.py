"""Cost of the per-agent (split) CI filters against the joint filter as the team grows, measured in one run.

    .venv/bin/python bench/bench_decentralized.py [--steps 50] [--repeats 3]

A synthetic team: 3 leaders and N - 3 followers on a jittered grid, each follower measuring its two nearest
agents (range/azimuth with the paper's noise), moving as double integrators. Printed, for N = 10, 100 and
1000: the time of one update + predict per follower and step for ``decentralized`` (split CI) and ``ci``,
their ratio to the N = 10 figure (target: flat within 1.5x), and ``joint`` at N = 10 and 100 with the ratio
joint / decentralized at N = 100 (target >= 20x).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import sim  # noqa: E402,F401  (single-threaded BLAS before numpy)
from estimator import models  # noqa: E402
from estimator.base import InitialState, Motion  # noqa: E402
from estimator.double_integrator.ekf import CooperativeEKF  # noqa: E402
from estimator.double_integrator.split_ci import SplitCIFollowers  # noqa: E402
from estimator.measurements import Measurements, RangeAzimuth  # noqa: E402
from estimator.noise import NoiseModel  # noqa: E402

DT, SIGMA_A, RANGE_STD, AZIMUTH_STD = 0.1, 0.5, 0.03, 0.01
FLAT_TARGET, SPEEDUP_TARGET = 1.5, 20.0


def team(n: int, seed: int = 0):
    """Positions (n, 2), leader rows, and the (observer, target) pairs: each follower's two nearest."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * 3.0
    r = grid + rng.uniform(-0.5, 0.5, grid.shape)
    leaders = np.array([0, side - 1, n - 1])
    _, near = cKDTree(r).query(r, k=3)
    followers = np.setdiff1d(np.arange(n), leaders)
    pairs = np.array([(i, j) for i in followers for j in near[i, 1:]])
    return r, leaders, followers, pairs


def make(kind: str, n: int, leaders, followers, pairs):
    common = dict(
        n_agents=n, leader_index=leaders, follower_index=followers, dt=DT,
        noise=NoiseModel(
            process_accel_std=SIGMA_A, range_std=RANGE_STD, azimuth_std=AZIMUTH_STD, gps_std=0.0, compass_std=0.0,
            initial_position_std=0.1, initial_velocity_std=0.05, gate_probability=0.9999,
        ),
    )  # fmt: skip
    if kind in ("decentralized", "ci"):
        return SplitCIFollowers(kind, **common)
    measures = {int(o): [int(t) for t in pairs[pairs[:, 0] == o, 1]] for o in np.unique(pairs[:, 0])}
    return CooperativeEKF(kind, measures=measures, **common)


def episode(kind: str, n: int, steps: int):
    """A pass over ``steps`` pre-drawn steps of the synthetic team, as a function returning seconds per step."""
    r, leaders, followers, pairs = team(n)
    rng = np.random.default_rng(1)
    v = np.zeros_like(r)
    r0, v0 = r.copy(), v.copy()
    f = make(kind, n, leaders, followers, pairs)
    data = []
    for _ in range(steps):
        z = models.range_azimuth(r[pairs[:, 0]], r[pairs[:, 1]]) + rng.standard_normal((len(pairs), 2)) * [0.03, 0.01]
        z[:, 1] = models.wrap_angle(z[:, 1])
        u = 0.2 * rng.standard_normal(r.shape)
        data.append((Measurements(r[leaders].copy(), RangeAzimuth(pairs[:, 0], pairs[:, 1], z)), u))
        r, v = r + DT * v, v + DT * (u + SIGMA_A * rng.standard_normal(r.shape))

    def one_pass() -> float:
        f.reset(InitialState(r0, v0), np.random.default_rng(2))
        start = time.perf_counter()
        for m, u in data:
            f.update(m)
            f.predict(Motion(u, DT))
        return (time.perf_counter() - start) / steps

    return one_pass


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3, help="passes per figure; the fastest is kept")
    args = parser.parse_args()
    print(f"per-follower cost of one update + predict ({args.steps} steps, fastest of {args.repeats} interleaved "
          "passes; two measurements per follower)")  # fmt: skip
    configs = [(kind, n) for kind in ("decentralized", "ci") for n in (10, 100, 1000)] + [("joint", 10), ("joint", 100)]
    passes = {(k, n): episode(k, n, max(10, args.steps // 2) if k == "joint" else args.steps) for k, n in configs}
    seconds = dict.fromkeys(configs, np.inf)
    for _ in range(args.repeats):  # round-robin, so that a burst of other load on this shared machine hits one
        for c in configs:  # pass of each figure at most, and the fastest pass of each is kept
            seconds[c] = min(seconds[c], passes[c]())
    per_agent = {(k, n): seconds[k, n] / (n - 3) for k, n in configs}
    for kind, n in configs:
        line = f"  {kind:14s} N = {n:5d}: {1e3 * seconds[kind, n]:8.2f} ms/step, "
        line += f"{1e6 * per_agent[kind, n]:7.1f} us per follower"
        if kind != "joint":
            line += f", {per_agent[kind, n] / per_agent[kind, 10]:.2f}x the N = 10 figure (target <= {FLAT_TARGET})"
        print(line)
    for kind in ("decentralized", "ci"):
        print(f"  {kind}: N = 1000 / N = 100 per follower {per_agent[kind, 1000] / per_agent[kind, 100]:.2f}x")
    speedup = per_agent["joint", 100] / per_agent["decentralized", 100]
    print(f"  joint / decentralized at N = 100: {speedup:.1f}x (target >= {SPEEDUP_TARGET})")


if __name__ == "__main__":
    main()
