"""``cdcl generate --followers N --seed S`` then ``cdcl run``, nothing else set (issue 28, "defaults that are safe").

For each N and seed: what the safe-defaults rule chose (``sim/studies/defaults.py``: anchors, travel time, the
predicted noise margin and lag), how long ``generate`` took, and the run's verdict with its worst deviation and
closest pair (default estimator, noise on). Target: safe in at least 4 of 5 seeds at N = 100 and 1,000. Printed,
never asserted; every command runs in its own process, as a user types it.

    .venv/bin/python bench/bench_safe_defaults.py [--sizes 100 1000] [--seeds 0 1 2 3 4] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CDCL = [sys.executable, "-m", "sim.cli"]


def _cdcl(*args: str) -> str:
    done = subprocess.run([*CDCL, *args], cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"cdcl {' '.join(args)}: exit {done.returncode}: {done.stderr.strip()}")
    return done.stdout


def case(n: int, seed: int, folder: Path) -> dict:
    path = folder / f"g{n}_s{seed}.toml"
    start = time.perf_counter()
    _cdcl("generate", str(path), "--followers", str(n), "--seed", str(seed))
    generate_s = time.perf_counter() - start
    data = path.read_text(encoding="utf-8")
    chosen = next(line for line in data.splitlines() if line.startswith("# safe defaults"))
    start = time.perf_counter()
    summary = json.loads(_cdcl("run", str(path), "--json", "--no-rrd", "--no-figures", "--out", str(folder / "run"),
                               "--force"))  # fmt: skip
    run_s = time.perf_counter() - start
    keep = ("travel_time", "max_tracking_error_m", "min_separation_m", "min_containment", "max_estimation_error_m")
    return {"followers": n, "seed": seed, "chosen": chosen[2:], "generate_s": round(generate_s, 1),
            "run_s": round(run_s, 1), "safe": summary["safe"], **{k: summary[k] for k in keep}}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            for seed in args.seeds:
                row = case(n, seed, Path(tmp))
                rows.append(row)
                print(f"N = {n}, seed {seed}: {'SAFE' if row['safe']['all'] else 'UNSAFE ' + str(row['safe'])}, "
                      f"max deviation {row['max_tracking_error_m']:.3f} m, closest pair "
                      f"{row['min_separation_m']:.2f} m; generate {row['generate_s']} s, run {row['run_s']} s\n"
                      f"    {row['chosen']}", flush=True)  # fmt: skip
            safe = sum(r["safe"]["all"] for r in rows if r["followers"] == n)
            print(f"N = {n}: safe in {safe} of {len(args.seeds)} seeds (target: at least 4 of 5)", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
