"""T* as the formation grows: the study behind the README's "T* against N" figure (issue 13).

For 10, 30, 100 and 300 followers, ``cdcl generate`` writes a lattice (seed 0, spacing 3 m), ``cdcl check``
gives the follower loop's spectral radius, and ``cdcl tstar`` bisects the minimum safe travel time for three
cases:

- ``noise-free``: ``--noise off --estimator truth`` (the coordination alone);
- ``CL, 1 measured``: ``decentralized`` split-CI localization, noise on, each follower measuring its nearest
  agent (plus the measurement that completes its chain to the leaders, sim/scenario/generate.py);
- ``CL, all in range``: the same, each follower measuring every agent within 1.5 spacings (4.5 m).

CL cases take ``--runs`` seeded runs per candidate, all of which must be safe. Every command is printed as it
runs; results go to ``docs/tstar_scale.json`` and the figure to ``docs/tstar_scale.png``.

    .venv/bin/python docs/tstar_scale.py [--runs 5] [--sizes 10 30 100 300] [--cases CASE ...] [--workers 2]

``--sizes`` and ``--cases`` run part of the study: its rows replace those of the JSON, the rest are kept
(with the same ``--runs``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CDCL = [sys.executable, "-m", "sim.cli"]
CASES = {
    "noise-free": (["--measure-nearest", "1"], ["--noise", "off", "--estimator", "truth"]),
    "CL, 1 measured": (["--measure-nearest", "1"], ["--estimator", "decentralized"]),
    "CL, all in range": (["--sensing-range", "4.5"], ["--estimator", "decentralized"]),
}


def _run(command: list[str]) -> str:
    print("$ cdcl " + " ".join(command[3:]), flush=True)
    done = subprocess.run(command, cwd=HERE.parent, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"failed ({done.returncode}): {done.stderr.strip()}")
    return done.stdout


def study(sizes: list[int], runs: int, workers: int, cases: list[str]) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            for case in cases:
                graph, estimator = CASES[case]
                path = Path(tmp) / f"g{n}_{len(rows)}.toml"
                _run([*CDCL, "generate", str(path), "--followers", str(n), *graph])
                check = json.loads(_run([*CDCL, "check", str(path), "--json"]))
                noisy = "--noise" not in estimator
                started = time.perf_counter()
                result = json.loads(_run([*CDCL, "tstar", str(path), *estimator, "--runs", str(runs if noisy else 1),
                                          "--workers", str(workers), "--json", "--no-progress"]))  # fmt: skip
                # No safe T: the last (longest) candidate's first violation says which condition fails.
                last = result["history"][-1].get("first_violation") if result["tstar"] is None else None
                rows.append({"followers": n, "case": case, "tstar_s": result["tstar"],
                             "runs_per_candidate": result["runs_per_candidate"],
                             "spectral_radius": check["spectral_radius"],
                             "longest_tried_s": result["history"][-1]["travel_time"], "violation": last,
                             "wall_time_s": round(time.perf_counter() - started, 1)})  # fmt: skip
                print(f"  N = {n}, {case}: " + _tstar_text(rows[-1]), flush=True)
    return rows


def _tstar_text(row: dict) -> str:
    if row["tstar_s"] is not None:
        return f"T* = {row['tstar_s']:.2f} s"
    v = row["violation"] or {}
    return (
        f"no safe T up to {row['longest_tried_s']:g} s ({v.get('condition')} {v.get('value', float('nan')):.3f} "
        f"> {v.get('threshold')} at t = {v.get('time_s', float('nan')):.1f} s)"
    )


def draw(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for index, case in enumerate(CASES):
        sel = [r for r in rows if r["case"] == case and r["tstar_s"] is not None]
        (line,) = left.plot([r["followers"] for r in sel], [r["tstar_s"] for r in sel], "o-", label=case)
        none = [r["followers"] for r in rows if r["case"] == case and r["tstar_s"] is None]
        if none:  # no safe travel time found: marked near the top, one row per case
            left.plot(none, [0.95 - 0.06 * index] * len(none), "x", color=line.get_color(), markersize=9,
                      markeredgewidth=2, transform=left.get_xaxis_transform())  # fmt: skip
    left.set(xscale="log", xlabel="followers N", ylabel="T* [s]",
             title="minimum safe travel time (x: no safe T found)")  # fmt: skip
    left.legend()
    left.grid(True, which="both", alpha=0.3)
    sel = [r for r in rows if r["case"] == "noise-free"]
    right.plot([r["followers"] for r in sel], [1.0 - r["spectral_radius"] for r in sel], "o-", color="black")
    right.set(xscale="log", yscale="log", xlabel="followers N", ylabel="1 - spectral radius",
              title="follower loop: distance of its spectral radius from 1")  # fmt: skip
    right.grid(True, which="both", alpha=0.3)
    fig.savefig(out, dpi=110)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="seeded runs per candidate for the CL cases")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 100, 300])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES), metavar="CASE",
                        help=f"cases to run (default all: {', '.join(map(repr, CASES))})")  # fmt: skip
    parser.add_argument("--redraw", action="store_true", help="only redraw the figure from the JSON")
    args = parser.parse_args()
    table = HERE / "tstar_scale.json"
    old = json.loads(table.read_text()) if table.exists() else {"runs": args.runs, "rows": []}
    if args.redraw:
        rows = old["rows"]
    else:
        partial = set(args.sizes) != {r["followers"] for r in old["rows"]} or args.cases != list(CASES)
        if partial and old["rows"] and old["runs"] != args.runs:
            parser.error(f"--runs {args.runs}: {table.name} was made with --runs {old['runs']}; a partial study "
                         f"(--sizes, --cases) must use the same, or run every row")  # fmt: skip
        new = study(args.sizes, args.runs, args.workers, args.cases)
        # a partial study replaces its own rows and keeps the others, in (size, case) order
        fresh = {(r["followers"], r["case"]) for r in new}
        rows = [r for r in old["rows"] if (r["followers"], r["case"]) not in fresh] if partial else []
        rows = sorted(rows + new, key=lambda r: (r["followers"], list(CASES).index(r["case"])))
        table.write_text(json.dumps({"runs": args.runs, "rows": rows}, indent=1) + "\n")
    draw(rows, HERE / "tstar_scale.png")
    for r in rows:
        cells = [r["followers"], r["case"], _tstar_text(r), f"{r['spectral_radius']:.4f}", r["wall_time_s"]]
        print("| " + " | ".join(map(str, cells)) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
