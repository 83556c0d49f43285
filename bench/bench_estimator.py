"""Time one predict + update of the cooperative-localization filters on the paper's 10-agent scene.

Nine range/azimuth measurements per step (DESIGN.md section 4's localization graph), a 28-dimensional
stacked follower state. Prints microseconds per step for each kind and update method, and the ratio of
filterpy's sequential update to the stacked batch update. The scene is simulated here with numpy (a
double-integrator team with the paper's noise), so the benchmark needs nothing from ``sim``.

Run: ``.venv/bin/python bench/bench_estimator.py``
"""

from __future__ import annotations

import time

import numpy as np

from estimator import models
from estimator.filters import KINDS, make_filter
from estimator.measurements import Measurements, RangeAzimuth

DT = 0.1  # [s]
STEPS = 1000
REPEATS = 5
POSITIONS = np.array(  # [m], the reference configuration of DESIGN.md section 4, rows in id order
    [[0, 0], [20, 0], [10, 17.3205], [4.5, 2.6], [15.5, 2.6], [10.0, 12.6], [7.0, 5.8], [13.0, 8.2],
     [12.9, 4.6], [9.8, 8.6]]
)
LEADERS, FOLLOWERS = [0, 1, 2], list(range(3, 10))
MEASURES = {3: [0], 4: [1], 5: [2], 6: [3], 7: [8], 8: [4], 9: [5, 6, 7]}  # rows (id - 1)
SIGMA_ACCEL, RANGE_STD, AZIMUTH_STD = 0.5, 0.03, 0.01  # [m/s^2], [m], [rad]


def scene(rng: np.random.Generator) -> tuple[list[np.ndarray], list[Measurements]]:
    """Inputs and measurements of STEPS steps of a noisy team wandering around its reference shape."""
    observer = np.array([o for o, ts in MEASURES.items() for _ in ts])
    target = np.array([t for ts in MEASURES.values() for t in ts])
    r, v = POSITIONS.astype(float), np.zeros((10, 2))
    inputs, measurements = [], []
    for k in range(STEPS):
        u = 0.3 * np.column_stack([np.sin(0.1 * k + np.arange(10)), np.cos(0.07 * k + np.arange(10))])
        eta = rng.normal(0.0, SIGMA_ACCEL, (10, 2))
        r, v = r + DT * v, v + DT * (u + eta)
        z = models.range_azimuth(r[observer], r[target]) + rng.normal(size=(9, 2)) * [RANGE_STD, AZIMUTH_STD]
        z[:, 1] = models.wrap_angle(z[:, 1])
        inputs.append(u)
        measurements.append(Measurements(r[LEADERS], v[LEADERS], RangeAzimuth(observer, target, z)))
    return inputs, measurements


def time_filter(kind: str, method: str, inputs: list, measurements: list) -> float:
    """Best-of-REPEATS mean wall time of predict + update, in microseconds."""
    best = np.inf
    for _ in range(REPEATS):
        f = make_filter(
            kind, n_agents=10, leader_index=LEADERS, follower_index=FOLLOWERS, dt=DT,
            process_accel_std=SIGMA_ACCEL, range_std=RANGE_STD, azimuth_std=AZIMUTH_STD,
            measures=MEASURES, update_method=method,
        )
        f.reset(POSITIONS, np.zeros((10, 2)), np.random.default_rng(1))
        t0 = time.perf_counter()
        for u, m in zip(inputs, measurements, strict=True):
            f.predict(u, DT)
            f.update(m)
        best = min(best, (time.perf_counter() - t0) / len(inputs))
    return best * 1e6


def main() -> None:
    inputs, measurements = scene(np.random.default_rng(0))
    print(f"10 agents, 7 followers (28 states), 9 range/azimuth measurements per step, {STEPS} steps")
    print(f"{'kind':<14} {'batch [us]':>11} {'sequential [us]':>16} {'ratio':>6}")
    for kind in KINDS:
        batch = time_filter(kind, "batch", inputs, measurements)
        sequential = time_filter(kind, "sequential", inputs, measurements)
        print(f"{kind:<14} {batch:>11.0f} {sequential:>16.0f} {sequential / batch:>6.1f}")


if __name__ == "__main__":
    main()
