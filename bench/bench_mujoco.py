"""Speed and memory of the MuJoCo plant and lidar (issue 4), printed as ratios measured in this one run.

    .venv/bin/python bench/bench_mujoco.py

A 27-second open-loop drive of the ten paper10 robots (diffdrive): every robot is commanded its desired
acceleration of the paper10 plan at a 20 s travel time (plus 7 s of rest), lidar (360 rays) at 10 Hz.
Printed:

- bare ``mj_step`` cost of the ten-robot scene at 500 Hz: the same model, the same 27 s and the same wheel
  commands replayed from the drive (physics only);
- the plant's overhead ratio: ``plant.step`` (and ``plant.step`` + lidar) against that bare replay (target
  at most 1.5x including the lidar), and where the time goes (physics, drive loop, lidar);
- lidar cost per scan of ten robots (culled and full ring);
- the real-time factor of the drive with lidar;
- peak memory (max RSS) of this process.

Each time is the best of ``REPEATS`` repeats and each ratio the median over repeats of a bare replay and a
plant run measured back to back, so a busy machine inflates them less.
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.compose import Setup  # noqa: E402
from sim.plants.mujoco.plant import MujocoPlant  # noqa: E402
from sim.scenario import PlantConfig, load_scenario  # noqa: E402
from sim.sensors.compass import Compass  # noqa: E402
from sim.sensors.lidar import LidarSensor  # noqa: E402
from sim.sensors.lidar_detection import detect_robots  # noqa: E402
from sim.sensors.lidar_rays import Lidar  # noqa: E402

DT = 0.1  # [s]
DURATION = 27.0  # [s] paper10's 12 s travel + 15 s settle
TRAVEL_TIME = 20.0  # [s] within the diffdrive's 2 m/s (3.96 m/s at 12 s)
REPEATS = 5
OVERHEAD_TARGET = 1.5
PAIRS = np.array([[3, 0], [4, 1], [5, 2], [6, 3], [7, 8], [8, 4], [9, 5], [9, 6], [9, 7]])  # paper10, rows
LIDAR = PlantConfig(kind="mujoco")  # the scenario's [plant] defaults: 360 rays, 20 m, 2 hits
RAYS, MAX_RANGE = LIDAR.lidar_rays, LIDAR.lidar_max_range


def lidar_sensor(plant: MujocoPlant) -> LidarSensor:
    """paper10's localization pairs with the paper's noise (0.03 m, 0.01 rad), every other key the default's."""
    return LidarSensor(
        plant.physics, PAIRS, range_std=0.03, azimuth_std=0.01, rng=np.random.default_rng(1), rays=RAYS,
        max_range=MAX_RANGE, min_hits=LIDAR.lidar_min_hits, all_detections=LIDAR.all_detections,
        compass=Compass(plant.physics, LIDAR.compass_std, np.random.default_rng(2)), frame="world",
        association="gated",  # the MuJoCo default: unlabelled returns, as the estimator gets them
    )  # fmt: skip


def commanded_accelerations() -> tuple[np.ndarray, np.ndarray]:
    """(K, N, 2) desired accelerations of the paper10 formation and (N, 2) start positions."""
    setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10.toml"))
    t = DT * np.arange(int(round(DURATION / DT)))
    _, _, a_leaders = setup.plan_for(TRAVEL_TIME).state(t)
    return setup.formation.desired_positions(a_leaders), setup.formation.reference


def drive(u: np.ndarray, r0: np.ndarray, control_rate_hz: float, lidar: bool, record: bool = False):
    """One open-loop drive; returns wall times (total, physics, lidar) and what a replay needs."""
    config = PlantConfig(kind="mujoco", control_rate_hz=control_rate_hz)
    plant = MujocoPlant(r0, np.zeros_like(r0), DT, 0.0, np.random.default_rng(0), config)
    sensor = lidar_sensor(plant)
    physics = plant.physics
    start_state = (physics.data.qpos.copy(), physics.data.qvel.copy(), physics.data.act.copy())
    controls: list[np.ndarray] = []
    spent = {"physics": 0.0}
    advance = physics.advance

    def timed_advance(nstep: int) -> None:
        if record:
            controls.append(physics.data.ctrl.copy())
        t0 = time.perf_counter()
        advance(nstep)
        spent["physics"] += time.perf_counter() - t0

    physics.advance = timed_advance  # type: ignore[method-assign]
    lidar_time = 0.0
    start = time.perf_counter()
    for k in range(u.shape[0]):
        if lidar:
            t0 = time.perf_counter()
            sensor.relative()
            lidar_time += time.perf_counter() - t0
        plant.step(u[k])
    total = time.perf_counter() - start
    return total, spent["physics"], lidar_time, plant, start_state, controls


def replay(plant: MujocoPlant, start_state, controls: list[np.ndarray]) -> float:
    """Bare physics: the same model from the same state with the recorded controls, mj_step only."""
    m = plant.physics.model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.act[:] = start_state
    sub = plant.rates.physics_per_tick
    mujoco.mj_forward(m, d)
    start = time.perf_counter()
    for ctrl in controls:
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d, sub)
    return time.perf_counter() - start


def lidar_per_scan(plant: MujocoPlant, repeats: int = 200) -> dict[str, float]:
    culled, full = Lidar(plant.physics, RAYS, MAX_RANGE), Lidar(plant.physics, RAYS, MAX_RANGE, cull=False)
    sensor = lidar_sensor(plant)
    scan = culled.scan()
    out = {}
    for name, f in (
        ("scan, culled", culled.scan),
        ("scan, full ring", full.scan),
        ("detect (circle fits)", lambda: detect_robots(scan, plant.physics.geom_robot, 0.3)),
        ("sensor.relative (all)", sensor.relative),
    ):
        best = np.inf
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            for _ in range(repeats):
                f()
            best = min(best, (time.perf_counter() - t0) / repeats)
        out[name] = best
    return out


def main() -> None:
    u, r0 = commanded_accelerations()
    print(f"paper10 open-loop drive: 10 diffdrive robots, {DURATION:g} s simulated, plan at T = {TRAVEL_TIME:g} s, "
          f"physics 500 Hz, lidar 360 rays at 10 Hz")  # fmt: skip
    for rate in (50.0, 100.0):
        rows = []  # one (bare, plant, plant+lidar, physics, lidar) per repeat, measured back to back
        for _ in range(REPEATS):
            total, _, _, plant, state, controls = drive(u, r0, rate, lidar=False, record=True)
            bare = replay(plant, state, controls)
            total_l, physics_l, lidar_l, *_ = drive(u, r0, rate, lidar=True)
            rows.append((bare, total, total_l, physics_l, lidar_l))
        a = np.array(rows)
        bare, plant_only, full, physics, lidar = np.min(a, axis=0)
        ratio_plant, ratio_full = np.median(a[:, 1] / a[:, 0]), np.median(a[:, 2] / a[:, 0])
        spread = f"{np.min(a[:, 2] / a[:, 0]):.2f}-{np.max(a[:, 2] / a[:, 0]):.2f}"
        steps = int(round(DURATION * 500))
        drive_py = full - physics - lidar
        print(f"\n  drive loop {rate:g} Hz (times: best of {REPEATS}; ratios: median of {REPEATS} back-to-back pairs)")
        print(f"    bare mj_step (replay, same model and commands): {bare:.3f} s = {1e6 * bare / steps:.1f} us/step, "
              f"real-time factor {DURATION / bare:.0f}x")  # fmt: skip
        print(f"    plant.step: {plant_only:.3f} s, overhead ratio {ratio_plant:.2f}x")
        print(f"    plant.step + lidar: {full:.3f} s, overhead ratio {ratio_full:.2f}x (range {spread}; target <= "
              f"{OVERHEAD_TARGET}); ratio/target = {ratio_full / OVERHEAD_TARGET:.2f}")  # fmt: skip
        print(f"      where it goes: physics {physics:.3f} s ({physics / full:.0%}), lidar {lidar:.3f} s "
              f"({lidar / full:.0%}), drive loop and bookkeeping {drive_py:.3f} s ({drive_py / full:.0%})")  # fmt: skip
        print(f"    real-time factor with lidar: {DURATION / full:.0f}x")
    print("\n  lidar per scan of 10 robots (360 rays each):")
    plant = MujocoPlant(r0, np.zeros_like(r0), DT, 0.0, np.random.default_rng(0), PlantConfig(kind="mujoco"))
    for name, seconds in lidar_per_scan(plant).items():
        print(f"    {name:24s} {1e3 * seconds:.3f} ms")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kilobytes
    print(f"\n  peak memory (max RSS of this process): {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
