"""The ideal plant: the paper's discrete double integrator (eq. states_prop) with process noise η.

``r(k+1) = r(k) + ΔT v(k)``, ``v(k+1) = v(k) + ΔT (u(k) + η(k))`` for every agent, η ~ N(0, σ² I) per
axis. The MuJoCo plant (issue 4) offers the same ``r``, ``v`` and ``step`` so the loop can swap them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


class PointPlant:
    """Point-mass agents moving in the plane.

    Parameters
    ----------
    r0, v0 : (N, 2) float, [m], [m/s]
        Initial positions and velocities.
    dt : float
        Sample time ΔT, in seconds.
    process_accel_std : float
        Standard deviation σ of the process noise η on each axis, in m/s². Zero switches it off.
    rng : numpy.random.Generator
        Used for all process noise of this plant.
    """

    kind = "point"

    def __init__(
        self,
        r0: NDArray[np.float64],
        v0: NDArray[np.float64],
        dt: float,
        process_accel_std: float,
        rng: np.random.Generator,
    ) -> None:
        r0 = np.array(r0, dtype=np.float64)
        v0 = np.array(v0, dtype=np.float64)
        if r0.ndim != 2 or r0.shape[1] != 2 or v0.shape != r0.shape:
            raise ValueError(f"r0 and v0: expected (N, 2), got {r0.shape} and {v0.shape}")
        if dt <= 0 or process_accel_std < 0:
            raise ValueError(f"dt must be > 0 and process_accel_std >= 0, got {dt} and {process_accel_std}")
        self.r, self.v = r0, v0
        self.dt = float(dt)
        self.process_accel_std = float(process_accel_std)
        self._rng = rng

    def step(self, u: NDArray[np.float64]) -> None:
        """Advance one sample time with commanded accelerations ``u`` (N, 2) [m/s²]."""
        a = u if self.process_accel_std == 0.0 else u + self._rng.normal(0.0, self.process_accel_std, u.shape)
        # forward Euler in the paper's order: the position uses the velocity before the update
        self.r = self.r + self.dt * self.v
        self.v = self.v + self.dt * a
