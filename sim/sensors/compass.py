"""The heading sensor (compass) of the MuJoCo robots: one noisy reading per robot and control step.

Why its own module: the reading is shared. The lidar turns body-frame bearings into world-frame azimuths with
it (``sim/sensors/lidar.py``), and a robot whose estimator keeps no heading steers with it
(``sim/plants/mujoco/drive.py``); both must see the *same* reading, noise included, as one physical sensor
would give them. A reading is the physics' yaw (the robot's heading sensor, ``Physics.headings``) plus
``N(0, σ²)`` noise, wrapped to [-π, π); it is drawn once per step ``k`` and returned again for the same ``k``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimator.models import wrap_angle


class Compass:
    """Every robot's heading reading, drawn once per control step.

    Parameters
    ----------
    physics : sim.plants.mujoco.physics.Physics
        The plant's physics; its heading sensors (``Physics.headings``, yaw [rad]) are what the compass reads.
    std : float
        Reading noise σ [rad] (``plant.compass_std``; 0: exact).
    rng : numpy.random.Generator
        Used for this sensor's noise only.
    """

    def __init__(self, physics, std: float, rng: np.random.Generator) -> None:
        if not std >= 0:
            raise ValueError(f"compass std must be >= 0, got {std!r}")
        self._physics, self.std, self._rng = physics, float(std), rng
        self._step: int | None = None
        self._reading: NDArray[np.float64] | None = None

    def read(self, k: int) -> NDArray[np.float64]:
        """(N,) readings at step ``k`` [rad]: drawn at the first call for ``k``, the same array after."""
        if self._step != k or self._reading is None:
            yaw = self._physics.headings()
            noise = self._rng.normal(size=yaw.size) if self.std > 0 else 0.0
            self._reading = wrap_angle(yaw + self.std * noise)
            self._reading.setflags(write=False)
            self._step = k
        return self._reading
