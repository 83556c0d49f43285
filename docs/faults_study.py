"""Faults on paper10: the study behind the README's "Faults" figure and numbers (issue 16).

Four experiments, each on ``scenarios/paper10.toml`` with one ``[faults]`` entry added, point plant:

1. **Consistency under lost and late measurements**: 50 seeded runs at T = 25 s of the joint filter with 30%
   dropouts, and with latency uniform on [0, 0.3] s (out of order); of ``decentralized`` and ``ci`` with 30% of
   broadcasts lost and the rest 0.2 s late. Each follower's NEES averaged over the runs against the 95%
   interval of a 50-run average: the fraction of steps inside (worst follower), above, and the runs safe.
2. **A 10-s GPS outage of leader 2** (t = 4-14 s): the leader's own position standard deviation.
3. **A follower failing mid-course** (``FAIL_AGENT`` stops at t = 6 s): the first violation without
   reconfiguration; with it, the detection delay and the smallest safe travel time on a grid of T.

Results go to ``docs/faults.json`` and the figure to ``docs/faults.png``.

    .venv/bin/python docs/faults_study.py [--runs 50] [--parts consistency gps_outage failure]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from estimator.consistency import average_bounds  # noqa: E402
from sim.compose import RunOptions, Setup  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.runs.episode import position_nees, summarize  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.scenario.schema import parse_scenario  # noqa: E402

FAIL_AGENT, FAIL_TIME = 5, 6.0
TRAVEL_TIMES = (12.0, 16.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0)
CONSISTENCY = {
    "joint, 30% dropouts": ("joint", {"dropout_probability": 0.3}),
    "joint, latency 0-0.3 s": ("joint", {"latency_s": [0.0, 0.3]}),
    "decentralized, 30% broadcasts lost, 0.2 s late": (
        "decentralized", {"broadcast_loss_probability": 0.3, "broadcast_delay_s": 0.2}),
    "ci, 30% broadcasts lost, 0.2 s late": ("ci", {"broadcast_loss_probability": 0.3, "broadcast_delay_s": 0.2}),
    "joint, no faults": ("joint", {}),
}  # fmt: skip


def paper10(kind: str, faults: dict) -> Setup:
    data = load_scenario(HERE.parent / "scenarios" / "paper10.toml").to_dict()
    data["estimator"]["kind"] = kind
    data["faults"] = faults
    return Setup.from_scenario(parse_scenario(data, "paper10.toml"))


def consistency(runs: int) -> dict:
    low, high = average_bounds(runs, dof=2)
    out = {}
    for name, (kind, faults) in CONSISTENCY.items():
        setup = paper10(kind, faults)
        F = setup.formation.follower_index
        nees, safe = [], 0
        start = time.perf_counter()
        for s in np.random.SeedSequence(2026).spawn(runs):
            result = run_episode(setup, RunOptions(seed=s, travel_time=25.0))
            nees.append(position_nees(result, F))
            safe += result.safety.safe
        avg = np.mean(nees, axis=0)
        out[name] = {
            "inside_worst_follower": float(np.mean((avg >= low) & (avg <= high), axis=0).min()),
            "above_worst_follower": float(np.mean(avg > high, axis=0).max()),
            "anees": float(avg.mean() / 2),
            "safe_runs": int(safe),
            "runs": runs,
            "mean_nees_per_step": avg.mean(axis=1).tolist(),
            "seconds": time.perf_counter() - start,
        }
        print(f"{name}: inside {out[name]['inside_worst_follower']:.3f} (worst follower), above "
              f"{out[name]['above_worst_follower']:.3f}, ANEES {out[name]['anees']:.2f}, safe {safe}/{runs}",
              flush=True)  # fmt: skip
    out["bounds"] = [low, high]
    return out


def gps_outage() -> dict:
    setup = paper10("joint", {"gps_outages": [{"agent": 2, "start_s": 4.0, "end_s": 14.0}]})
    result = run_episode(setup, RunOptions(seed=3))
    summary = summarize(setup, result)
    record = summary["faults"]["gps_outages"][0]
    print(f"GPS outage: leader 2 sigma {record['position_std_m']}", flush=True)
    return {
        "t": result.t.tolist(),
        "sigma_m": np.sqrt(result.P[:, 1, 0, 0]).tolist(),
        "record": record,
        "unanchored": summary["measurements"].get("unanchored", 0),
        "safe": summary["safe"],
        "first_violation": summary["first_violation"],
    }


def failure() -> dict:
    out = {"agent": FAIL_AGENT, "time_s": FAIL_TIME, "without": {}, "with": {}}
    fault = {"failures": [{"agent": FAIL_AGENT, "time_s": FAIL_TIME, "mode": "stop"}]}
    for T in TRAVEL_TIMES:
        for label, reconfigure in (("without", False), ("with", True)):
            setup = paper10("joint", {**fault, "reconfigure": reconfigure})
            result = run_episode(setup, RunOptions(seed=1, travel_time=T))
            s = summarize(setup, result)
            events = s["faults"]["events"]
            detection = next((e for e in events if e["kind"] == "detection"), None)
            out[label][str(T)] = {
                "safe": s["safe"]["all"],
                "first_violation": s["first_violation"],
                "min_separation_m": s["min_separation_m"],
                "detection_delay_s": None if detection is None else detection.get("delay_s"),
                "events": events,
                "min_separation_per_step": result.safety.min_separation.tolist(),
                # the healthy agents' largest deviation: what the failure does to the others
                "max_healthy_deviation_per_step": np.delete(
                    np.linalg.norm(result.r - result.r_ht, axis=-1), FAIL_AGENT - 1, axis=1
                ).max(axis=1).tolist(),
                "t": result.t.tolist(),
            }
            print(f"failure of {FAIL_AGENT} at {FAIL_TIME} s, T = {T:g} s, {label} reconfiguration: "
                  f"safe {s['safe']['all']}, first violation {s['first_violation']}, detection "
                  f"{out[label][str(T)]['detection_delay_s']}", flush=True)  # fmt: skip
    safe_T = [T for T in TRAVEL_TIMES if out["with"][str(T)]["safe"]]
    out["smallest_safe_T_with_reconfiguration"] = min(safe_T) if safe_T else None
    safe_T = [T for T in TRAVEL_TIMES if out["without"][str(T)]["safe"]]
    out["smallest_safe_T_without_reconfiguration"] = min(safe_T) if safe_T else None
    return out


def figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    low, high = results["consistency"]["bounds"]
    t = np.arange(len(results["consistency"]["joint, no faults"]["mean_nees_per_step"])) * 0.1
    for name, record in results["consistency"].items():
        if name == "bounds":
            continue
        ax.plot(t, record["mean_nees_per_step"], lw=1, label=name)
    ax.axhline(low, color="k", lw=0.8, ls="--")
    ax.axhline(high, color="k", lw=0.8, ls="--", label="95% interval of a 50-run average")
    ax.set(xlabel="t [s]", ylabel="run-averaged position NEES (mean of followers)", ylim=(0, 4),
           title="consistency under lost and late data (T = 25 s)")  # fmt: skip
    ax.legend(fontsize=7)
    ax = axes[1]
    g = results["gps_outage"]
    ax.plot(g["t"], g["sigma_m"], color="tab:red")
    ax.axvspan(4.0, 14.0, color="tab:red", alpha=0.1, label="GPS outage of leader 2")
    ax.set(xlabel="t [s]", ylabel="leader 2 position σ [m]", title="a 10-s GPS outage: growth and recovery")
    ax.legend(fontsize=8)
    ax = axes[2]
    f = results["failure"]
    T = f["smallest_safe_T_with_reconfiguration"] or TRAVEL_TIMES[-1]
    for label, color in (("without", "tab:gray"), ("with", "tab:green")):
        rec = f[label][str(T)]
        ax.plot(rec["t"], rec["max_healthy_deviation_per_step"], color=color, label=f"{label} reconfiguration")
    ax.axhline(0.5, color="k", lw=0.8, ls="--", label="δ")
    ax.axvline(f["time_s"], color="tab:red", lw=0.8, label=f"agent {f['agent']} stops")
    ax.set(xlabel="t [s]", ylabel="largest deviation of the other agents [m]",
           title=f"follower {f['agent']} stops mid-course (T = {T:g} s)")  # fmt: skip
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _rounded(x):
    """Floats to 5 significant digits (the per-step series), for a small file."""
    if isinstance(x, float):
        return float(f"{x:.5g}")
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return x


PARTS = {"consistency": consistency, "gps_outage": gps_outage, "failure": failure}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS),
                        help="parts to run again; the others are read from docs/faults.json")  # fmt: skip
    args = parser.parse_args()
    old = HERE / "faults.json"
    results = json.loads(old.read_text(encoding="utf-8")) if old.exists() else {}
    for part in args.parts:
        results[part] = consistency(args.runs) if part == "consistency" else PARTS[part]()
    missing = [p for p in PARTS if p not in results]
    if missing:
        parser.error(f"--parts: docs/faults.json has no {', '.join(missing)}; run them too")
    (HERE / "faults.json").write_text(json.dumps(_rounded(results)) + "\n", encoding="utf-8")
    figure(results, HERE / "faults.png")
    print(f"wrote {HERE / 'faults.json'} and {HERE / 'faults.png'}")


if __name__ == "__main__":
    main()
