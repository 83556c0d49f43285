"""Point-plant formations of 100 and 1,000 followers (issue 13): real-time factor, cost per agent-step, peak RSS.

Each case is a generated lattice (``cdcl generate``, seed 0, spacing 3 m) run once in its own process, so
that its peak RSS is its own: the episode alone (``run_episode``, outputs excluded) with ``decentralized``
split-CI localization and noise on, and noise-free runs (``--noise off``, the truth estimator). Three
localization graphs: the generator's default (3 nearest, plus the measurements that complete a chain to the
leaders), every agent within 7 m, and the 3 agents within 7 m fewest hops from the leaders
(``--toward-leaders 3``).

Targets (issue 13): 1,000 followers with CL at >= 10x real time; cost per agent-step at 1,000 within 1.5x of
that at 100; peak RSS <= 1 GB with CL, <= 500 MB noise-free. Printed, never asserted.

``--ten-thousand`` (issue 28 part 6) measures instead, in one run, 10,000 followers with the anchors of the
generator's safe-defaults rule (or ``--anchors N``) on the point plant with ``decentralized``: ``cdcl generate``,
``cdcl check`` (sparse spectral radius, probed noise floor), the episode alone (as above) and ``cdcl run`` end to
end with its outputs (``run.rrd``, figures), each in its own process: wall time, CPU time, real-time factor
(simulated time over wall, and over CPU: the loop is one thread, so the CPU figure is what a dedicated core gives
on a shared machine), peak RSS, safety. Targets: each finishes; the run >= 1x real time, <= 4 GB peak RSS, safe.

    .venv/bin/python bench/bench_scale.py [--sizes 100 1000]
    .venv/bin/python bench/bench_scale.py --ten-thousand [--anchors N] [--no-end-to-end]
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
start, cpu = time.perf_counter(), time.process_time()
result = run_episode(setup, RunOptions(seed=0, estimator=estimator, noise=noise))
wall, cpu = time.perf_counter() - start, time.process_time() - cpu
error = ((result.r - result.r_hat) ** 2).sum(axis=-1).max() ** 0.5
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "loop_s": result.wall_time_s, "sim_s": float(result.t[-1]),
                  "steps": int(result.t.size), "max_deviation_m": float(result.safety.max_deviation.max()),
                  "agents": int(result.r.shape[1]), "safe": bool(result.safety.safe), "log": str(result.r.dtype),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "max_estimation_error_m": float(error)}))
"""

CASES = [
    ("CL, 3 nearest", [], "decentralized", "on"),
    ("CL, within 7 m", ["--sensing-range", "7"], "decentralized", "on"),
    ("CL, 3 toward", ["--sensing-range", "7", "--toward-leaders", "3"], "decentralized", "on"),
    ("noise-free", [], "truth", "off"),
]


def run_case(tmp: Path, n: int, graph: list[str], estimator: str, noise: str, path: Path | None = None) -> dict:
    path = path or tmp / f"g{n}_{'_'.join(graph) or 'nearest'}.toml"
    if not path.exists():
        subprocess.run([sys.executable, "-m", "sim.cli", "generate", str(path), "--followers", str(n), *graph],
                       cwd=ROOT, check=True, capture_output=True)  # fmt: skip
    done = subprocess.run([sys.executable, "-c", CHILD, str(path), estimator, noise], cwd=ROOT, check=True,
                          capture_output=True, text=True)  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


# a cdcl command in a child process: its wall and CPU time and peak RSS (its own, not the bench's)
COMMAND = r"""
import contextlib, io, json, resource, sys, time
from sim.cli import main
start, cpu = time.perf_counter(), time.process_time()
out = io.StringIO()
with contextlib.redirect_stdout(out):
    code = main(sys.argv[1:])
print(json.dumps({"code": code, "wall_s": time.perf_counter() - start, "cpu_s": time.process_time() - cpu,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "stdout": out.getvalue()}))
"""


def command(*args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", COMMAND, *args], cwd=ROOT, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"{' '.join(args[:2])}: exit {done.returncode}: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def ten_thousand(anchors: int | None, end_to_end: bool) -> int:
    """The 10,000-follower case (module docstring), printed line by line; ``anchors`` None: the generator's rule."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g10k.toml"
        chosen = [] if anchors is None else ["--anchors", str(anchors)]
        g = command("generate", str(path), "--followers", "10000", *chosen)
        print(f"generate: {g['wall_s']:.1f} s wall, {g['cpu_s']:.1f} s CPU, peak RSS {g['peak_rss_mb']:.0f} MB; "
              f"{g['stdout'].strip().splitlines()[-1] if g['stdout'].strip() else ''}", flush=True)  # fmt: skip
        c = command("check", str(path), "--json")
        report = json.loads(c["stdout"])
        floor = report["predicted_floor"]
        print(f"check: {c['wall_s']:.1f} s wall, {c['cpu_s']:.1f} s CPU, peak RSS {c['peak_rss_mb']:.0f} MB; "
              f"{report['agents']} agents, spectral radius {report['spectral_radius']:.6f} "
              f"({report['spectral_radius_method']}), noise floor {floor['wall_time_s']:.1f} s "
              f"(worst 3σ {report['predicted_worst_3sigma_m']:.3f} m), certificate {report['certificate']}",
              flush=True)  # fmt: skip
        r = run_case(Path(tmp), 10000, chosen, "decentralized", "on", path)
        print(f"episode: {r['wall_s']:.1f} s wall ({r['sim_s'] / r['wall_s']:.2f}x real time), {r['cpu_s']:.1f} s "
              f"CPU ({r['sim_s'] / r['cpu_s']:.2f}x), loop alone {r['loop_s']:.1f} s, {r['sim_s']:.1f} s simulated, "
              f"{r['steps']} steps of {r['agents']} agents ({1e6 * r['cpu_s'] / (r['steps'] * r['agents']):.2f} us CPU "
              f"per agent-step), peak RSS {r['peak_rss_mb']:.0f} MB, logs {r['log']}, max deviation "
              f"{r['max_deviation_m']:.3f} m, max estimation error {r['max_estimation_error_m']:.3g} m, "
              f"{'safe' if r['safe'] else 'unsafe'}", flush=True)  # fmt: skip
        if end_to_end:
            out = Path(tmp) / "run"
            e = command("run", str(path), "--estimator", "decentralized", "--json", "--out", str(out))
            summary = json.loads(e["stdout"])
            files = {p.name: p.stat().st_size for p in out.iterdir()}
            simulated = (summary["steps"] - 1) * summary["dt"]  # [s] the summary's t[-1] - t[0]
            npz, rrd = files.get("trajectory.npz", 0) / 1e6, files.get("run.rrd", 0) / 1e6
            print(f"cdcl run (with run.rrd and figures): {e['wall_s']:.1f} s wall ({simulated / e['wall_s']:.2f}x real "
                  f"time; the loop {summary['wall_time_s']:.1f} s, {summary['real_time_factor']:.2f}x), "
                  f"{e['cpu_s']:.1f} s CPU ({simulated / e['cpu_s']:.2f}x), peak RSS {e['peak_rss_mb']:.0f} MB "
                  f"(target 4,096), safe {summary.get('safe')}; trajectory.npz {npz:.0f} MB, run.rrd {rrd:.0f} MB",
                  flush=True)  # fmt: skip
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--ten-thousand", action="store_true", help="10,000 followers: generate, check and run")
    parser.add_argument("--anchors", type=int, default=None,
                        help="with --ten-thousand (default: the generator's safe-defaults rule)")  # fmt: skip
    parser.add_argument("--no-end-to-end", action="store_true", help="with --ten-thousand: no cdcl run with outputs")
    args = parser.parse_args()
    if args.ten_thousand:
        return ten_thousand(args.anchors, not args.no_end_to_end)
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
