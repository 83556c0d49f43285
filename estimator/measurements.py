"""Containers for what the sensors deliver (the sensors themselves live in ``sim/sensors/``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class RangeAzimuth:
    """A batch of relative range/azimuth measurements taken at one time.

    Measurement ``m`` is of target ``target[m]`` seen from observer ``observer[m]``:
    ``z[m] = [|p_t - p_o|, atan2(Δy, Δx)]`` plus noise, the azimuth in the world frame for the
    double-integrator model (in the observer's body frame for the unicycle model).

    Attributes
    ----------
    observer : (M,) int
        Row index (id order) of the observing agent.
    target : (M,) int
        Row index of the measured agent.
    z : (M, 2) float, [m, rad]
        Range and azimuth, the azimuth wrapped to [-π, π).
    """

    observer: NDArray[np.int64]
    target: NDArray[np.int64]
    z: NDArray[np.float64]

    def __post_init__(self) -> None:
        m = np.asarray(self.observer).shape
        if np.asarray(self.target).shape != m or np.asarray(self.z).shape != m + (2,) or len(m) != 1:
            raise ValueError(
                f"observer (M,), target (M,), z (M, 2) expected, got {np.shape(self.observer)}, "
                f"{np.shape(self.target)}, {np.shape(self.z)}"
            )

    def __len__(self) -> int:
        return int(np.asarray(self.observer).size)


@dataclass(frozen=True)
class Measurements:
    """Everything the estimator receives at one step.

    Attributes
    ----------
    gps_r : (3, 2) float, [m]
        The leaders' GPS position fixes, in ``leader_ids`` order (GPS gives no velocity: each leader
        estimates its own, ``estimator/leaders.py``).
    relative : RangeAzimuth or None
        The followers' lidar measurements of this step; None between measurement times.
    """

    gps_r: NDArray[np.float64]
    relative: RangeAzimuth | None = None


@dataclass(frozen=True)
class EncoderReading:
    """Wheel encoders of every robot at one time (differential-drive robots).

    Attributes
    ----------
    angles : (N, 2) float, [rad]
        Accumulated wheel angles, columns (left, right).
    rates : (N, 2) float, [rad/s]
        Wheel angular speeds, columns (left, right).
    """

    angles: NDArray[np.float64]
    rates: NDArray[np.float64]
