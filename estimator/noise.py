"""What a filter assumes of the world: one record of noise levels, initial uncertainty and gating.

Every cooperative-localization filter of this package takes one :class:`NoiseModel` instead of a dozen keyword
arguments, and the scenario's ``[noise]`` and ``[estimator]`` sections become one in one place
(``sim/compose/components.py``). A user's filter (``estimator/registry.py``) gets the same record.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass


@dataclass(frozen=True)
class NoiseModel:
    """The noise a filter models, how its estimate starts and how it gates; SI units.

    Attributes
    ----------
    process_accel_std : float
        Standard deviation of each axis of the white process acceleration, in m/s^2 (>= 0).
    range_std : float
        Standard deviation of a relative range, in m.
    azimuth_std : float
        Standard deviation of a relative azimuth (or body-frame bearing), in radians.
    gps_std : float
        Standard deviation of each axis of a GPS fix, in m (>= 0).
    compass_std : float
        Standard deviation of the heading reading that turns a body-frame bearing into a world-frame azimuth,
        in radians (0: exact; the MuJoCo lidar's world frame).
    initial_position_std, initial_velocity_std : float
        Standard deviations of the initial estimate, in m and m/s (> 0): P0 is diagonal with their squares.
    initial_heading_std : float
        Standard deviation of the initial heading estimate, in radians (> 0; the unicycle model only).
    gate_probability : float or None
        In (0, 1): the probability that a measurement consistent with the model passes the chi-square gate;
        None: no gate.
    """

    process_accel_std: float
    range_std: float
    azimuth_std: float
    gps_std: float
    compass_std: float = 0.0
    initial_position_std: float = 0.1
    initial_velocity_std: float = 0.05
    initial_heading_std: float = 0.05
    gate_probability: float | None = None

    def __post_init__(self) -> None:
        def real(x: object) -> bool:
            return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)

        for name in ("process_accel_std", "range_std", "azimuth_std", "gps_std", "compass_std"):
            value = getattr(self, name)
            if not (real(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("initial_position_std", "initial_velocity_std", "initial_heading_std"):
            value = getattr(self, name)
            if not (real(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        p = self.gate_probability
        if p is not None and not (isinstance(p, numbers.Real) and not isinstance(p, bool) and 0 < p < 1):
            raise ValueError(f"gate_probability must be in (0, 1) or None, got {p!r}")
