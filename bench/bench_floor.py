"""The predicted noise floor of ``cdcl check`` (``sim/studies/floor.py``) against a Monte Carlo of the real loop.

For paper10 and generated lattices of 100 and 1,000 followers (``cdcl generate --followers N --seed 0``): the
predicted per-axis spread of each follower's deviation from ``r_HT`` under process noise, and the spread
measured in the real episode loop (``run_episode``, the truth estimator, noise on, a long travel time): the
noise part of the deviation is the noise-on run minus the noise-off run of the same plan (the loop is linear,
so the lag cancels exactly), pooled over the steps after a burn-in (until ρ^(2k) < 1e-3, ρ the loop's spectral
radius at dt), both axes and the seeds. Printed per case: the prediction's wall time, the pooled ratio
measured / predicted (all followers: sqrt(Σ measured var / Σ predicted var)), the ratio at the predicted worst
follower and of the worst 3σ, the 5-50-95% quantiles of the per-follower ratios, and the standard error of a
per-follower spread from the seed-to-seed scatter. Target (issue 28): within 25%. Printed, never asserted.

Then the prediction's time at 1,000 and 10,000 followers with 15% anchors (``--anchors``; issue 28 part 6):
the exact sum and probing at 1,000 (with probing's largest and median relative error of a follower's std,
and of the worst 3σ), probing at 10,000 (the default there: ``sim.studies.floor.PROBE_FROM``). ``--timing``
runs that part alone.

    .venv/bin/python bench/bench_floor.py [--sizes 100 1000] [--seeds 4] [--timing]
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from control.laws import spectral_radius  # noqa: E402
from sim.compose import RunOptions, Setup  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.studies.floor import predicted_floor  # noqa: E402

# travel time of the Monte Carlo runs [s] (the plan is slow; the noise part does not depend on it)
TRAVEL = {10: 150.0, 100: 250.0, 1000: 400.0}


def measure(setup: Setup, seeds: int, travel_time: float) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Per seed and follower, the mean squared noise part after the burn-in: (S, F); and the burn-in steps,
    samples per run and axis, and the Monte Carlo's wall time."""
    s, f = setup.scenario, setup.formation
    rho = spectral_radius(f, s.gains.g1, s.gains.g2, s.time.dt)
    k0 = int(math.ceil(math.log(1e-3) / (2.0 * math.log(rho))))
    F = f.follower_index
    start = time.perf_counter()
    off = run_episode(setup, RunOptions(estimator="truth", noise=False, travel_time=travel_time)).r[k0:, F]
    ms = []
    for seed in range(seeds):
        on = run_episode(setup, RunOptions(seed=seed, estimator="truth", noise=True, travel_time=travel_time))
        d = on.r[k0:, F] - off
        del on
        ms.append(np.mean(d**2, axis=(0, 2)))
    return np.array(ms), k0, off.shape[0], time.perf_counter() - start


def case(name: str, path: Path, seeds: int) -> None:
    setup = Setup.from_scenario(load_scenario(path))
    f = setup.formation
    n_f = f.follower_index.size
    floor = predicted_floor(setup)
    ids = f.ids[f.follower_index]
    pred = np.array([floor["tracking_std_m"][int(i)] for i in ids])
    ms, k0, n, wall_mc = measure(setup, seeds, TRAVEL.get(n_f, 300.0))
    meas = np.sqrt(ms.mean(axis=0))
    ratio = meas / pred
    pooled = math.sqrt(float(ms.mean(axis=0).sum() / (pred**2).sum()))
    worst = int(np.argmax(pred))
    se = 0.5 * ms.std(axis=0, ddof=1) / math.sqrt(seeds) / ms.mean(axis=0)  # relative SE of a spread
    q5, q50, q95 = np.quantile(ratio, [0.05, 0.5, 0.95])
    print(
        f"{name:<14} {n_f:>5} followers  prediction {floor['wall_time_s']:7.2f} s ({floor['steps']} steps)  "
        f"worst 3σ predicted {floor['worst_3sigma_m']:.3f} m, measured {3 * meas.max():.3f} m "
        f"(ratio {3 * meas.max() / floor['worst_3sigma_m']:.3f})"
    )
    print(
        f"{'':<14} pooled ratio {pooled:.3f}; at the predicted worst follower {int(ids[worst])}: {ratio[worst]:.3f}; "
        f"per follower 5/50/95%: {q5:.3f} / {q50:.3f} / {q95:.3f} (median SE {np.median(se):.1%}); "
        f"within 25%: {int(np.sum(np.abs(ratio - 1) < 0.25))} of {n_f}; over δ predicted {len(floor['over_delta'])}"
    )
    print(f"{'':<14} Monte Carlo: {seeds} seeds x {n} steps after a burn-in of {k0} steps, {wall_mc:.1f} s")


def timing(tmp: Path) -> None:
    """The prediction's wall and CPU time at 1,000 and 10,000 followers with anchors (module docstring)."""
    for n in (1000, 10000):
        path = tmp / f"g{n}a.toml"
        subprocess.run([sys.executable, "-m", "sim.cli", "generate", "--followers", str(n), "--anchors",
                        str(n * 15 // 100), "--seed", "0", str(path)],
                       cwd=ROOT, check=True, capture_output=True)  # fmt: skip
        setup = Setup.from_scenario(load_scenario(path))
        runs = {"probing": True} if n > 1000 else {"exact": False, "probing": True}
        got = {}
        for name, probing in runs.items():
            cpu = time.process_time()
            floor = predicted_floor(setup, probing=probing)
            cpu = time.process_time() - cpu
            got[name] = floor
            print(f"floor {n:>6} followers, {setup.formation.n_agents} agents, {name:<7}: "
                  f"{floor['wall_time_s']:6.2f} s wall, {cpu:6.2f} s CPU, {floor['steps']} steps, "
                  f"worst 3σ {floor['worst_3sigma_m']:.4f} m")  # fmt: skip
        if "exact" in got:
            exact = np.array(list(got["exact"]["tracking_std_m"].values()))
            probe = np.array(list(got["probing"]["tracking_std_m"].values()))
            error = np.abs(probe / exact - 1.0)
            worst = got["probing"]["worst_3sigma_m"] / got["exact"]["worst_3sigma_m"] - 1.0
            print(f"{'':<14} probing against exact: largest relative error {error.max():.2e}, median "
                  f"{np.median(error):.2e}, worst 3σ {worst:+.2e}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[100, 1000])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--timing", action="store_true", help="only the prediction's time at 1,000 and 10,000")
    args = parser.parse_args()
    if args.timing:
        with tempfile.TemporaryDirectory() as tmp:
            timing(Path(tmp))
        return
    case("paper10", ROOT / "scenarios" / "paper10.toml", max(args.seeds, 6))
    with tempfile.TemporaryDirectory() as tmp:
        timing(Path(tmp))
        for n in args.sizes:
            path = Path(tmp) / f"g{n}.toml"
            subprocess.run([sys.executable, "-m", "sim.cli", "generate", "--followers", str(n), "--seed", "0",
                            "--anchors", "0", "--force",
                            str(path)], cwd=ROOT, check=True, capture_output=True)  # fmt: skip
            case(f"generated {n}", path, args.seeds)


if __name__ == "__main__":
    main()
