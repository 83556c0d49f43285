"""T* as the formation grows: the study behind the README's "T* against N" figure (issues 13 and 28).

For 10, 30, 100, 300 and 1,000 followers, ``cdcl generate`` writes a lattice (seed 0, spacing 3 m, δ = 0.5 m),
``cdcl check`` gives the follower loop's spectral radius, and ``cdcl tstar`` bisects the minimum safe travel
time for these cases:

- ``noise-free``: ``--noise off --estimator truth`` (the coordination alone), no anchors;
- ``CL, 1 measured``: ``decentralized`` split-CI localization, noise on, each follower measuring its nearest
  agent (plus the measurement that completes its chain to the leaders, sim/scenario/generate.py);
- ``CL, all in range``: the same, each follower measuring every agent within 1.5 spacings (4.5 m);
- ``joint, all in range``: the centralized ``joint`` filter on that graph, up to ``JOINT_MAX`` followers
  (beyond, its dense covariance of all agents makes a search too slow).

A localization case tries the anchor counts K of ``LADDER`` (fractions of N, rounded up: ``cdcl generate
--anchors K``) in turn and keeps the first for which ``cdcl tstar`` finds a safe T up to ``CEILING`` times the
generated travel time T0 (the search starts at T0, so a K without a safe T costs about 7 T0 of runs). Each
candidate takes ``--runs`` seeded runs, all of which must be safe; the bisection tolerance is ``TOL`` T0. Every
command is printed as it runs; results go to ``docs/tstar_scale.json`` (with every K tried) and the figure to
``docs/tstar_scale.png``.

    .venv/bin/python docs/tstar_scale.py [--runs 3] [--sizes 10 30 100 300 1000] [--cases CASE ...] [--workers 1]

``--sizes`` and ``--cases`` run part of the study: its rows replace those of the JSON, the rest are kept (each
row records its runs per candidate).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
CDCL = [sys.executable, "-m", "sim.cli"]
CASES = {
    "noise-free": (["--measure-nearest", "1"], ["--noise", "off", "--estimator", "truth"]),
    "CL, 1 measured": (["--measure-nearest", "1"], ["--estimator", "decentralized"]),
    "CL, all in range": (["--sensing-range", "4.5"], ["--estimator", "decentralized"]),
    "joint, all in range": (["--sensing-range", "4.5"], ["--estimator", "joint"]),
}
SIZES = [10, 30, 100, 300, 1000]
LADDER = (0.0, 0.02, 0.05, 0.10, 0.15, 0.20)  # anchors as a fraction of the followers, rounded up
CEILING = 4.0  # a localization search gives up beyond CEILING T0 (T0: the generated travel time)
TOL = 0.005  # bisection tolerance, a fraction of T0
JOINT_MAX = 30  # the joint filter's largest formation


def _run(command: list[str]) -> str:
    print("$ cdcl " + " ".join(command[3:]), flush=True)
    done = subprocess.run(command, cwd=HERE.parent, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"failed ({done.returncode}): {done.stderr.strip()}")
    return done.stdout


def ladder(n: int) -> list[int]:
    """The anchor counts tried at ``n`` followers, in order."""
    return sorted({math.ceil(f * n - 1e-9) for f in LADDER})


def attempt(path: Path, n: int, anchors: int, case: str, runs: int, workers: int) -> dict:
    """Generate ``n`` followers with ``anchors`` anchors and search T*: one rung of the ladder."""
    from sim.scenario.generate import GenerateOptions, default_travel_time, graph_depths

    graph, estimator = CASES[case]
    # the search starts at paper10's travel time scaled with the size (given, so that generate's safe-defaults
    # rule, which would choose one, does not; --force writes it even where the rule predicts it unsafe)
    t_start = default_travel_time(GenerateOptions(followers=n))
    _run([*CDCL, "generate", str(path), "--followers", str(n), *graph, "--anchors", str(anchors),
          "--travel-time", f"{t_start:g}", "--force"])  # fmt: skip
    data = tomllib.loads(path.read_text())
    depths = graph_depths(data)
    t0 = float(data["time"]["travel_time"])
    check = json.loads(_run([*CDCL, "check", str(path), "--json"]))
    noisy = "--noise" not in estimator
    search = ["--runs", str(runs), "--max-travel-time", f"{CEILING * t0:g}"] if noisy else []
    started = time.perf_counter()
    result = json.loads(_run([*CDCL, "tstar", str(path), *estimator, *search, "--tol", f"{TOL * t0:.3g}",
                              "--workers", str(workers), "--json", "--no-progress"]))  # fmt: skip
    # No safe T: the last (longest) candidate's first violation says which condition fails.
    last = result["history"][-1].get("first_violation") if result["tstar"] is None else None
    return {"anchors": anchors, "tstar_s": result["tstar"], "spectral_radius": check["spectral_radius"],
            "depth_in_neighbor": depths["in_neighbor"], "depth_localization": depths["localization"],
            "travel_time_s": t0, "candidates": len(result["history"]),
            "runs_executed": sum(h.get("runs_executed", h["runs"]) for h in result["history"]),
            "longest_tried_s": result["history"][-1]["travel_time"], "violation": last,
            "wall_time_s": round(time.perf_counter() - started, 1)}  # fmt: skip


def study(sizes: list[int], runs: int, workers: int, cases: list[str]) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            for case in cases:
                if case.startswith("joint") and n > JOINT_MAX:
                    print(f"  N = {n}, {case}: skipped (the joint filter runs up to {JOINT_MAX} followers)")
                    continue
                noisy = "--noise" not in CASES[case][1]
                tried = []
                for anchors in ladder(n) if noisy else [0]:
                    tried.append(attempt(Path(tmp) / f"g{n}_{len(rows)}_{anchors}.toml", n, anchors, case, runs,
                                         workers))  # fmt: skip
                    print(f"  N = {n}, {case}, K = {anchors}: " + _tstar_text(tried[-1]), flush=True)
                    if tried[-1]["tstar_s"] is not None:
                        break
                rows.append({"followers": n, "case": case, **tried[-1], "runs_per_candidate": runs if noisy else 1,
                             "wall_time_s": round(sum(t["wall_time_s"] for t in tried), 1),
                             "tried": [{k: t[k] for k in ("anchors", "tstar_s", "longest_tried_s", "violation",
                                                          "wall_time_s")} for t in tried]})  # fmt: skip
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
    import matplotlib.ticker

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    for index, case in enumerate(CASES):
        mine = [r for r in rows if r["case"] == case]
        if not mine:
            continue
        sel = [r for r in mine if r["tstar_s"] is not None]
        (line,) = left.plot([r["followers"] for r in sel], [r["tstar_s"] for r in sel], "o-", label=case)
        for r in sel if case != "noise-free" else []:  # the anchors each point needed, stacked by T* at its N
            at = sorted(q["tstar_s"] for q in rows if q["followers"] == r["followers"] and q["tstar_s"] is not None
                        and q["case"] != "noise-free")  # fmt: skip
            rank = at.index(r["tstar_s"]) - (len(at) - 1) / 2
            first = r["followers"] == min(q["followers"] for q in rows)  # left of the leftmost points
            left.annotate(f"K={r['anchors']}", (r["followers"], r["tstar_s"]), textcoords="offset points",
                          xytext=(-7 if first else 7, 10 * rank - 3), ha="right" if first else "left", fontsize=8,
                          color=line.get_color())  # fmt: skip
        none = [r["followers"] for r in mine if r["tstar_s"] is None]
        if none:  # no safe travel time found: marked near the top, one row per case
            left.plot(none, [0.95 - 0.06 * index] * len(none), "x", color=line.get_color(), markersize=9,
                      markeredgewidth=2, transform=left.get_xaxis_transform())  # fmt: skip
        right.plot([r["followers"] for r in mine], [1.0 - r["spectral_radius"] for r in mine], "o-",
                   color=line.get_color(), label=case if case == "noise-free" else f"{case} (its anchors)")  # fmt: skip
    sizes = [r["followers"] for r in rows]
    left.set(xscale="log", yscale="log", xlim=(0.6 * min(sizes), 1.6 * max(sizes)), xlabel="followers N",
             ylabel="T* [s]", title="minimum safe travel time (K: anchors; x: no safe T found)")  # fmt: skip
    left.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    left.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    left.set_yticks([10, 20, 50, 100, 200, 500])
    left.legend(fontsize=8)
    left.grid(True, which="both", alpha=0.3)
    right.set(xscale="log", yscale="log", xlabel="followers N", ylabel="1 - spectral radius",
              title="follower loop: distance of its spectral radius from 1")  # fmt: skip
    right.legend(fontsize=8)
    right.grid(True, which="both", alpha=0.3)
    fig.savefig(out, dpi=110)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="seeded runs per candidate for the localization cases")
    parser.add_argument("--sizes", type=int, nargs="+", default=SIZES)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES), metavar="CASE",
                        help=f"cases to run (default all: {', '.join(map(repr, CASES))})")  # fmt: skip
    parser.add_argument("--redraw", action="store_true", help="only redraw the figure from the JSON")
    args = parser.parse_args()
    table = HERE / "tstar_scale.json"
    old = json.loads(table.read_text()) if table.exists() else {"rows": []}
    if args.redraw:
        rows = old["rows"]
    else:
        partial = set(args.sizes) != set(SIZES) or args.cases != list(CASES)
        new = study(args.sizes, args.runs, args.workers, args.cases)
        # a partial study replaces its own rows and keeps the others, in (size, case) order
        fresh = {(r["followers"], r["case"]) for r in new}
        rows = [r for r in old["rows"] if (r["followers"], r["case"]) not in fresh] if partial else []
        rows = sorted(rows + new, key=lambda r: (r["followers"], list(CASES).index(r["case"])))
        table.write_text(json.dumps({"ladder": LADDER, "ceiling": CEILING, "tol": TOL, "rows": rows}, indent=1) + "\n")
    draw(rows, HERE / "tstar_scale.png")
    for r in rows:
        cells = [r["followers"], r["case"], r.get("anchors", 0), _tstar_text(r), r.get("runs_per_candidate"),
                 f"{r['spectral_radius']:.4f}", f"{r.get('depth_in_neighbor')} / {r.get('depth_localization')}",
                 r["wall_time_s"]]  # fmt: skip
        print("| " + " | ".join(map(str, cells)) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
