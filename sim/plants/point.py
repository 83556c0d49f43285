"""The ideal plant: the paper's discrete double integrator (eq. states_prop) with process noise η.

``r(k+1) = r(k) + ΔT v(k)``, ``v(k+1) = v(k) + ΔT (u(k) + η(k))`` for every agent, η ~ N(0, σ² I) per
axis. It and the MuJoCo plant implement :class:`sim.plants.protocol.Plant`, so the loop can swap them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.plants.protocol import check_initial_state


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
    heading = None  # point masses have none

    def __init__(
        self,
        r0: NDArray[np.float64],
        v0: NDArray[np.float64],
        dt: float,
        process_accel_std: float,
        rng: np.random.Generator,
    ) -> None:
        self.r, self.v = check_initial_state(r0, v0, dt, process_accel_std)
        self.dt = float(dt)
        self.process_accel_std = float(process_accel_std)
        self._rng = rng
        self._halted = np.zeros(self.r.shape[0], dtype=bool)

    def halt(self, rows: NDArray[np.int64]) -> None:
        """A failure (``[faults] failures``, mode ``"stop"``): the agents of ``rows`` stop where they are and
        stay there, whatever they are commanded (the disturbance no longer moves them either)."""
        self._halted[np.asarray(rows, dtype=np.int64)] = True
        self.v = np.where(self._halted[:, None], 0.0, self.v)

    def step(self, u: NDArray[np.float64], heading: NDArray[np.float64] | None = None) -> None:
        """Advance one sample time with commanded accelerations ``u`` (N, 2) [m/s²]; ``heading`` (the robots'
        heading belief, :class:`sim.plants.protocol.Plant`) is ignored: point masses have none."""
        a = u if self.process_accel_std == 0.0 else u + self._rng.normal(0.0, self.process_accel_std, u.shape)
        if self._halted.any():  # the draw above is made for every agent: the noise stream stays aligned
            a = np.where(self._halted[:, None], 0.0, a)
        # forward Euler in the paper's order: the position uses the velocity before the update
        self.r = self.r + self.dt * self.v
        self.v = self.v + self.dt * a

    def stats(self) -> dict[str, Any]:
        """The ideal plant has nothing to report (no actuator limits, no warnings)."""
        return {}
