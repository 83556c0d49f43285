"""MuJoCo at scale (issue 13): the lidar's cost per robot as N grows, and the closed loop on generated lattices.

    .venv/bin/python bench/bench_mujoco_scale.py [--quick] [--skip-episodes | --skip-lidar] [--moonshot] [--anchored]

Printed:

- lidar per scan, per robot, on jittered 3-m lattices of N = 10, 100 and 1,000 ``omni`` robots (360 rays,
  20 m): the culled scan against nearby scenes (``sim/sensors/lidar_rays.py``), the culled scan of the graph's
  pairs only (each robot measuring everything within 4.5 m, what ``LidarSensor`` casts) and, up to 100
  robots, the full ring in the composed scene; each the best of a few repeats;
- ``cdcl run`` of generated lattices (``cdcl generate --followers F --plant mujoco --sensing-range 4.5``,
  diffdrive, ``decentralized`` split-CI, paper noise) of 30 and 100 followers at the template's 500 Hz
  physics and at 250 Hz (``tests/test_mujoco_timestep.py`` bounds what that changes): the real-time factor
  from wall time and from the process's CPU time (the machine is shared: CPU time is what the code costs),
  the loop's wall time over its own time in ``mj_step`` (``bench_mujoco_episode.timed_physics``; the
  issue asks that this not grow past paper10's) and whether the run was safe;
- with ``--moonshot``: 1,000 ``omni`` followers at 250 Hz, the same lidar and filter, the first 20 s of the
  generated plan (211 s of travel; a short travel time would drive the robots past their force limits);
- with ``--anchored`` (issue 28): 100 MuJoCo robots, 97 generated followers (``cdcl generate --followers 97
  --plant mujoco --anchors K [--travel-time T]``, each follower measuring its 3 nearest agents, diffdrive,
  500 Hz, ``decentralized``, paper noise) of which ``--anchors`` K are anchors, over seeds 0-4: per seed the
  largest tracking and estimation errors, the smallest separation and containment (barycentric), the
  verdict and the wall time, as ``cdcl run FILE --seed S`` gives them. ``--skip-lidar --skip-episodes
  --anchored`` runs only that.

Targets (issue 13): 100 robots >= 1x real time and safe, 30 robots >= 5x; (issue 28) 100 robots safe in 5 of 5
seeds. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sim  # noqa: E402,F401  (single-threaded BLAS before numpy)
from bench.bench_mujoco_episode import timed_physics  # noqa: E402
from sim.compose import RunOptions, Setup, make_components, resolve  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.plants.mujoco.plant import MujocoPlant  # noqa: E402
from sim.runs.episode import summarize  # noqa: E402
from sim.scenario import PlantConfig, load_scenario  # noqa: E402
from sim.scenario.generate import GenerateOptions, write_generated  # noqa: E402
from sim.sensors.lidar_rays import Lidar  # noqa: E402

RAYS, MAX_RANGE = PlantConfig().lidar_rays, PlantConfig().lidar_max_range
SENSING_RANGE = 4.5  # [m] 1.5 lattice spacings: every first-ring neighbour
MOONSHOT_SECONDS = 20.0  # [s] simulated
ANCHORED_FOLLOWERS = 97  # with the three leaders, 100 robots
ANCHORED_SEEDS = range(5)
# the figures' case (bench/README.md, "MuJoCo at scale"); 4 anchors are safe in 5 of 5 there too, and at the
# generator's 69.7 s. At 60 s the fastest robot needs about 1.84 of the diffdrive's 2 m/s
ANCHORS = 5
TRAVEL_TIME = 60.0  # [s]


def lattice(n: int, spacing: float = 3.0, seed: int = 0) -> np.ndarray:
    """(n, 2) jittered square-lattice positions [m]."""
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * spacing
    return grid + np.random.default_rng(seed).uniform(-0.15 * spacing, 0.15 * spacing, grid.shape)


def best(f, repeats: int) -> float:
    f()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def lidar_scaling(sizes: tuple[int, ...]) -> None:
    print("lidar per scan, omni robots on a jittered 3-m lattice, 360 rays, 20 m (best of repeats), per robot:")
    print(f"  {'N':>5}  {'culled, every ray':>18}  {'culled, graph pairs':>20}  {'full ring, composed scene':>26}")
    for n in sizes:
        r0 = lattice(n)
        plant = MujocoPlant(r0, np.zeros_like(r0), 0.1, 0.0, np.random.default_rng(0),
                            PlantConfig(kind="mujoco", robot="omni"))  # fmt: skip
        d = np.linalg.norm(r0[:, None] - r0[None], axis=-1)
        pairs = np.argwhere((d > 0) & (d <= SENSING_RANGE))
        culled = Lidar(plant.physics, RAYS, MAX_RANGE)
        repeats = 5 if n <= 100 else 2
        every = best(culled.scan, repeats) / n
        graph = best(partial(culled.scan, pairs), repeats) / n
        full = best(Lidar(plant.physics, RAYS, MAX_RANGE, cull=False).scan, 2) / n if n <= 100 else float("nan")
        print(f"  {n:5d}  {1e6 * every:15.0f} us  {1e6 * graph:17.0f} us  {1e6 * full:23.0f} us")


def episode(followers: int, physics_rate_hz: float, robot: str = "diffdrive", duration: float | None = None,
            tmp: Path = Path(".")) -> None:  # fmt: skip
    path = tmp / f"g{followers}_{robot}_{physics_rate_hz:g}.toml"
    write_generated(path, GenerateOptions(followers=followers, plant="mujoco", sensing_range=SENSING_RANGE))
    text = path.read_text().replace("physics_rate_hz = 500.0", f"physics_rate_hz = {physics_rate_hz:.1f}")
    path.write_text(text.replace('robot = "diffdrive"', f'robot = "{robot}"'))
    setup = Setup.from_scenario(load_scenario(path))
    options = RunOptions(seed=0, duration=duration)
    c0 = time.process_time()  # the CPU time of the set-up, measured alone, is taken off the run's
    r0 = setup.formation.reference
    make_components(resolve(setup, options), r0, 0 * r0, np.random.default_rng(0), np.random.default_rng(1))
    setup_cpu = time.process_time() - c0
    c0 = time.process_time()
    with timed_physics() as physics_s:
        result = run_episode(setup, options)
    cpu = time.process_time() - c0 - setup_cpu
    summary = summarize(setup, result)
    simulated = float(result.t[-1])
    n = setup.formation.n_agents
    track, est = summary["max_tracking_error_m"], summary["max_estimation_error_m"]
    print(f"  {n:5d} {robot:9s} {physics_rate_hz:5.0f} Hz  {simulated:6.1f} s simulated: real-time factor "
          f"{summary['real_time_factor']:5.2f}x wall, {simulated / cpu:5.2f}x CPU, "
          f"{result.wall_time_s / physics_s[0]:4.2f}x its own physics; safe {summary['safe']['all']} "
          f"(max tracking {track:.3f} m, estimation {est:.3f} m)")  # fmt: skip


def anchored(anchors: int, travel_time: float | None, tmp: Path) -> None:
    """The issue-28 case: 97 followers, ``anchors`` of them anchors, ``cdcl run`` over seeds 0-4."""
    path = tmp / f"a{ANCHORED_FOLLOWERS}_{anchors}.toml"
    write_generated(path, GenerateOptions(followers=ANCHORED_FOLLOWERS, plant="mujoco", anchors=anchors,
                                          travel_time=travel_time))  # fmt: skip
    setup = Setup.from_scenario(load_scenario(path))
    print(f"\n{setup.formation.n_agents} MuJoCo robots ({ANCHORED_FOLLOWERS} followers, {anchors} of them anchors), "
          f"T = {setup.scenario.time.travel_time:g} s, decentralized, paper noise, each follower measuring its 3 "
          "nearest:")  # fmt: skip
    print(f"  {'seed':>4}  {'tracking':>8}  {'estimation':>10}  {'separation':>10}  {'containment':>11}  "
          f"{'safe':>5}  {'wall':>6}  {'real time':>9}")  # fmt: skip
    safe = 0
    for seed in ANCHORED_SEEDS:
        summary = summarize(setup, run_episode(setup, RunOptions(seed=seed)))
        safe += summary["safe"]["all"]
        print(f"  {seed:4d}  {summary['max_tracking_error_m']:6.3f} m  {summary['max_estimation_error_m']:8.3f} m  "
              f"{summary['min_separation_m']:8.3f} m  {summary['min_containment']:11.3f}  "
              f"{summary['safe']['all']!s:>5}  {summary['wall_time_s']:4.0f} s  "
              f"{summary['real_time_factor']:8.2f}x", flush=True)  # fmt: skip
    print(f"  safe in {safe} of {len(ANCHORED_SEEDS)} seeds")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="lidar scaling up to 100 robots only")
    parser.add_argument("--skip-episodes", action="store_true")
    parser.add_argument("--skip-lidar", action="store_true", help="the episodes only")
    parser.add_argument("--moonshot", action="store_true", help="also 1,000 omni followers, the first 20 s")
    parser.add_argument("--anchored", action="store_true", help="also 100 robots with anchors, seeds 0-4")
    parser.add_argument("--anchors", type=int, default=ANCHORS, help=f"with --anchored (default {ANCHORS})")
    parser.add_argument("--travel-time", type=float, default=TRAVEL_TIME,
                        help=f"with --anchored, [s] (default {TRAVEL_TIME:g})")  # fmt: skip
    args = parser.parse_args()
    if not args.skip_lidar:
        lidar_scaling((10, 100) if args.quick else (10, 100, 1000))
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_episodes:
            print("\ncdcl run of generated lattices (sensing range 4.5 m, decentralized, paper noise, seed 0):")
            for followers in (30, 100):
                for hz in (500.0, 250.0):
                    episode(followers, hz, tmp=Path(tmp))
            if args.moonshot:
                episode(1000, 250.0, robot="omni", duration=MOONSHOT_SECONDS, tmp=Path(tmp))
        if args.anchored:
            anchored(args.anchors, args.travel_time, Path(tmp))


if __name__ == "__main__":
    main()
