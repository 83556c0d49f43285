"""Split CI's cycle bookkeeping with shared slots against the exact one, on generated formations, in one run.

:class:`estimator.split_ci_common.Holdings` keeps, per agent, ``slots`` clock stamps (``SLOTS`` = 128 by
default): exact while every agent has its own slot, conservative beyond (agents share a slot, so an observer
may move its independent part into its dependent part when only another agent of its slot came back). This
runs the same episode (``decentralized``, noise on, seed 0, outputs excluded) twice per formation, once with
the default slots and once with a slot per agent (exact), and prints for each: the moves, ANEES, the largest
estimation error and deviation, the filter's wall time and the bookkeeping's memory; then the ratios of the
slotted run to the exact one. Formations: ``cdcl generate`` lattices with ``--sensing-range 4`` (every pair
in range, measured both ways: the cyclic graphs of the review).

    .venv/bin/python bench/bench_holdings.py [--sizes 100 300 1000] [--sensing-range 4]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sim  # noqa: E402
from estimator import split_ci_common  # noqa: E402


def episode(path: Path, slots: int) -> dict:
    split_ci_common.SLOTS = slots  # read when the filter builds its Holdings
    run = sim.run(sim.load(path), seed=0, estimator="decentralized")
    s = run.summary
    return {"moves": s["cycles"]["moves"], "exact": s["cycles"]["exact"], "slots": s["cycles"]["slots"],
            "anees": s["anees"], "max_est": s["max_estimation_error_m"], "max_dev": s["max_deviation_m"],
            "wall": s["wall_time_s"], "memory": 8 * (run.result.r.shape[1] - 2) * s["cycles"]["slots"]}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--sensing-range", type=float, default=4.0)
    args = parser.parse_args()
    default = split_ci_common.SLOTS
    print(f"{'followers':>9} {'slots':>6} {'exact':>5} {'moves':>9} {'ANEES':>6} {'max est [m]':>11} "
          f"{'max dev [m]':>11} {'wall [s]':>8} {'memory':>9}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            path = Path(tmp) / f"f{n}.toml"
            subprocess.run([sys.executable, "-m", "sim.cli", "generate", str(path), "--followers", str(n),
                            "--sensing-range", str(args.sensing_range), "--anchors", "0", "--force"],
                           cwd=ROOT, check=True,
                           stdout=subprocess.DEVNULL)  # fmt: skip
            rows = [episode(path, default), episode(path, n + 3)]
            for row in rows:
                print(f"{n:>9} {row['slots']:>6} {str(row['exact']):>5} {row['moves']:>9} {row['anees']:>6.2f} "
                      f"{row['max_est']:>11.3f} {row['max_dev']:>11.3f} {row['wall']:>8.1f} "
                      f"{row['memory'] / 1e3:>7.0f} kB")  # fmt: skip
            a, b = rows
            print(f"{'':>9} slotted / exact: moves {a['moves'] / max(b['moves'], 1):.3f}, ANEES "
                  f"{a['anees'] / b['anees']:.3f}, max est {a['max_est'] / b['max_est']:.3f}, wall "
                  f"{a['wall'] / b['wall']:.2f}, memory {a['memory'] / b['memory']:.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
