"""Point-plant formations of 100 and 1,000 followers (issue 13): real-time factor, cost per agent-step, peak RSS.

Each case is a generated lattice (``cdcl generate``, seed 0, spacing 3 m) run once in its own process, so
that its peak RSS is its own: the episode alone (``run_episode``, outputs excluded) with ``decentralized``
split-CI localization and noise on, and noise-free runs (``--noise off``, the truth estimator). Three
localization graphs: the generator's default (3 nearest, plus the measurements that complete a chain to the
leaders), every agent within 7 m, and the 3 agents within 7 m fewest hops from the leaders
(``--toward-leaders 3``).

Targets (issue 13): 1,000 followers with CL at >= 10x real time; cost per agent-step at 1,000 within 1.5x of
that at 100; peak RSS <= 1 GB with CL, <= 500 MB noise-free. Printed, never asserted.

    .venv/bin/python bench/bench_scale.py [--sizes 100 1000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
from sim.episode import run_episode
from sim.scenario import load_scenario
from sim.compose import RunOptions, Setup

path, estimator, noise = sys.argv[1], sys.argv[2], sys.argv[3]
setup = Setup.from_scenario(load_scenario(path))
start = time.perf_counter()
result = run_episode(setup, RunOptions(seed=0, estimator=estimator, noise=noise))
wall = time.perf_counter() - start
error = ((result.r - result.r_hat) ** 2).sum(axis=-1).max() ** 0.5
print(json.dumps({"wall_s": wall, "sim_s": float(result.t[-1]), "steps": int(result.t.size),
                  "agents": int(result.r.shape[1]), "safe": bool(result.safety.safe),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "max_estimation_error_m": float(error)}))
"""

CASES = [
    ("CL, 3 nearest", [], "decentralized", "on"),
    ("CL, within 7 m", ["--sensing-range", "7"], "decentralized", "on"),
    ("CL, 3 toward", ["--sensing-range", "7", "--toward-leaders", "3"], "decentralized", "on"),
    ("noise-free", [], "truth", "off"),
]


def run_case(tmp: Path, n: int, graph: list[str], estimator: str, noise: str) -> dict:
    path = tmp / f"g{n}_{'_'.join(graph) or 'nearest'}.toml"
    if not path.exists():
        subprocess.run([sys.executable, "-m", "sim.cli", "generate", str(path), "--followers", str(n), *graph],
                       cwd=ROOT, check=True, capture_output=True)  # fmt: skip
    done = subprocess.run([sys.executable, "-c", CHILD, str(path), estimator, noise], cwd=ROOT, check=True,
                          capture_output=True, text=True)  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, graph, estimator, noise in CASES:
            for n in args.sizes:
                r = run_case(Path(tmp), n, graph, estimator, noise)
                r.update(case=name, followers=n, rtf=r["sim_s"] / r["wall_s"],
                         us_per_agent_step=1e6 * r["wall_s"] / (r["steps"] * r["agents"]))  # fmt: skip
                rows.append(r)
                print(f"{name:15s} N={n:5d}: {r['wall_s']:7.2f} s for {r['sim_s']:.1f} s simulated "
                      f"({r['rtf']:6.2f}x real time), {r['us_per_agent_step']:6.2f} us per agent-step, "
                      f"peak RSS {r['peak_rss_mb']:6.0f} MB, max estimation error {r['max_estimation_error_m']:.3g} m, "
                      f"{'safe' if r['safe'] else 'unsafe'}",
                      flush=True)  # fmt: skip
    print("\nratios measured in this run:")
    for name, *_ in CASES:
        sel = {r["followers"]: r for r in rows if r["case"] == name}
        if len(sel) >= 2:
            small, big = min(sel), max(sel)
            ratio = sel[big]["us_per_agent_step"] / sel[small]["us_per_agent_step"]
            print(f"  {name}: cost per agent-step at N={big} / N={small} = {ratio:.2f} (target <= 1.5)")
        if max(sel) >= 1000:
            r = sel[max(sel)]
            goal = 500 if name == "noise-free" else 1000
            print(f"  {name}, N={max(sel)}: {r['rtf']:.2f}x real time (target >= 10 with CL), "
                  f"peak RSS {r['peak_rss_mb']:.0f} MB (target <= {goal})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
