"""The full closed loop on the MuJoCo plant (issue 4 targets), measured in one run.

    .venv/bin/python bench/bench_mujoco_episode.py [--numpy]

``--numpy`` runs the hot paths in numpy rather than the compiled kernels (``sim/plants/mujoco/compiled.py``:
the same bits, without numba's memory).

A full paper10 episode (10 diffdrive robots, 360-ray lidar at 10 Hz, joint filter, no logging) at
T = 30 s: real-time factor (target >= 20x on one core), where the loop's time goes, its overhead over bare
``mj_step`` of the same model for the same simulated time (target <= 1.5x; also over the loop's own time in
``mj_step``, which a shared machine's load disturbs far less), the peak memory (target
< 400 MB), and the cost of recording it (target: at most 10% more wall time, under 50 MB).
"""

from __future__ import annotations

import contextlib
import cProfile
import pstats
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sim  # noqa: E402,F401  (single-threaded BLAS before numpy)
from sim.compose import RunOptions, Setup  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.runs.episode import summarize  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402

OPTIONS = RunOptions(seed=0, estimator="joint", travel_time=30.0)


def bare_mj_step(seconds: float) -> float:
    """Wall time of bare mj_step on the same composed 10-robot model for ``seconds`` of simulated time."""
    import mujoco

    from sim.plants.mujoco.plant import MujocoPlant

    setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10_mujoco.toml"))
    r0 = setup.formation.reference
    plant = MujocoPlant(r0, 0 * r0, 0.1, 0.0, None, setup.scenario.plant, setup.formation.ids)
    m, d = plant.physics.model, plant.physics.data
    steps = int(round(seconds / m.opt.timestep))
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return time.perf_counter() - start


@contextlib.contextmanager
def timed_physics():
    """Within the block, ``Physics.advance`` (every mj_step of the loop) is timed; yields a one-element list
    holding the total, in seconds. The robots move, so their physics costs more than bare mj_step's of
    robots at rest (solver iterations, contacts): about 10% on 2026-12-17. The total includes the plant's
    0.1-s settle at construction, which the loop's wall time does not (0.2% of a 45-s run: the ratio of the
    two is that much low)."""
    from sim.plants.mujoco.physics import Physics

    total, advance = [0.0], Physics.advance

    def timed(self, nstep):
        start = time.perf_counter()
        advance(self, nstep)
        total[0] += time.perf_counter() - start

    Physics.advance = timed
    try:
        yield total
    finally:
        Physics.advance = advance


def main() -> None:
    if "--numpy" in sys.argv[1:]:
        from sim.plants.mujoco import compiled

        compiled.ENABLED = False
    setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10_mujoco.toml"))
    run_episode(setup, RunOptions(seed=9, estimator="joint", travel_time=30.0, duration=1.0))  # warm-up
    # The machine is shared: loop and bare physics are timed in interleaved pairs, and the ratio of each
    # pair (taken back to back) is what is reported, with the fastest loop.
    walls, bares, own = [], [], []
    for seed in range(5):
        with timed_physics() as physics_s:
            result = run_episode(setup, RunOptions(seed=seed, estimator="joint", travel_time=30.0))
        walls.append(result.wall_time_s)
        own.append(result.wall_time_s / physics_s[0])
        bares.append(bare_mj_step(float(result.t[-1])))
    simulated = float(result.t[-1])
    ratios = sorted(w / b for w, b in zip(walls, bares, strict=True))
    loop, bare = min(walls), min(bares)
    print(f"paper10 on MuJoCo, T = 30 s, {simulated:g} s simulated, joint filter, 360-ray lidar at 10 Hz, no logging")
    print(f"  closed loop: fastest {loop:.2f} s of 5 (median {sorted(walls)[2]:.2f} s) -> real-time factor "
          f"{simulated / loop:.1f}x (target >= 20x)")  # fmt: skip
    print(f"  bare mj_step, same model and simulated time: fastest {bare:.2f} s -> overhead ratio "
          f"{loop / bare:.2f}x; per back-to-back pair median {ratios[2]:.2f}x [{ratios[0]:.2f}, {ratios[-1]:.2f}] "
          "(target <= 1.5x)")  # fmt: skip
    own.sort()
    print(f"  over the loop's own physics (its time in mj_step, interleaved with the rest at every tick, so the "
          f"machine's load is shared): median {own[2]:.2f}x [{own[0]:.2f}, {own[-1]:.2f}]")  # fmt: skip

    profile = cProfile.Profile()
    profile.enable()
    run_episode(setup, OPTIONS)
    profile.disable()
    stats = pstats.Stats(profile)
    total = sum(v[3] for k, v in stats.stats.items() if k[2] == "run_episode")

    def spent(match) -> float:
        return sum(v[3] for k, v in stats.stats.items() if match(k[0], k[2]))

    parts = {
        "physics (mj_step, mj_step1, mj_step2)": spent(lambda f, n: "mj_step" in n and f == "~"),
        "lidar (scan + circle fits)": spent(lambda f, n: n == "relative" and f.endswith("lidar.py")),
        "estimator (predict + update)": spent(
            lambda f, n: n in ("predict", "update") and f.endswith(str(Path("double_integrator", "ekf.py")))
        ),
        "control laws": spent(lambda f, n: n in ("leader_control", "follower_control")),
    }
    parts["drive loop, bookkeeping"] = total - sum(parts.values())
    print(f"  where the loop's time goes (cProfile, cumulative; profiling inflates Python-heavy parts), {total:.2f} s:")
    for name, seconds in parts.items():
        print(f"    {name:38s} {seconds:6.2f} s  ({seconds / total:.0%})")

    summary = summarize(setup, result)
    print(f"  safe: {summary['safe']['all']}; max tracking error {summary['max_tracking_error_m']:.3f} m, "
          f"max estimation error {summary['max_estimation_error_m']:.3f} m, ANEES {summary['anees']:.2f}")  # fmt: skip

    from sim.viz.recording import record_episode

    with tempfile.TemporaryDirectory() as tmp:
        lidar_options = RunOptions(seed=0, estimator="joint", travel_time=30.0, record_lidar=True)
        result = run_episode(setup, lidar_options)
        lidar = {int(i): result.lidar_hits[:, k] for k, i in enumerate(setup.formation.ids)}
        start = time.perf_counter()
        path = record_episode(Path(tmp) / "run.rrd", setup, result, summarize(setup, result), lidar=lidar)
        recording = time.perf_counter() - start
        size_mb = path.stat().st_size / 1e6
    print(f"  recording with lidar hits: {recording:.2f} s = {recording / result.wall_time_s:.1%} of the loop "
          f"(target <= 10%), run.rrd {size_mb:.1f} MB (target < 50 MB)")  # fmt: skip
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak memory of this process: {peak:.0f} MB (target < 400 MB)")


if __name__ == "__main__":
    main()
