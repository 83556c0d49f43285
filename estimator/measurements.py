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
        Row index of the measured agent; -1 for an unlabelled detection (see ``tag``), which only
        ``estimator/association.py`` reads: a filter is always handed labelled measurements.
    z : (M, 2) float, [m, rad]
        Range and azimuth, the azimuth wrapped to [-π, π).
    taken : (M,) int or None
        The control step at which each measurement was taken, when it arrives late (``[faults] latency_s``);
        None: every measurement of the batch was taken at the step it is delivered.
    copy_age : (M,) int or None
        For the decentralized filters under ``[faults] broadcast_*``: how many steps old the newest copy of
        the target's broadcast is that the observer holds when the measurement is fused (0: this step's, as
        without faults; -1: the observer has never received one). None: every copy is current.
    tag : (M,) int or None
        A running number the sensor gives each detection it delivers when it does not say which robot it saw
        (``[sensor] association = "gated"``: ``target`` is then -1 and the estimator associates,
        ``estimator/association.py``); what lines a detection up with the simulator's record of what it
        really was (``sim/sensors/association_score.py``) through drops and delays. None: not numbered
        (labelled returns).
    """

    observer: NDArray[np.int64]
    target: NDArray[np.int64]
    z: NDArray[np.float64]
    taken: NDArray[np.int64] | None = None
    copy_age: NDArray[np.int64] | None = None
    tag: NDArray[np.int64] | None = None

    def __post_init__(self) -> None:
        m = np.asarray(self.observer).shape
        if np.asarray(self.target).shape != m or np.asarray(self.z).shape != m + (2,) or len(m) != 1:
            raise ValueError(
                f"observer (M,), target (M,), z (M, 2) expected, got {np.shape(self.observer)}, "
                f"{np.shape(self.target)}, {np.shape(self.z)}"
            )
        for name in ("taken", "copy_age", "tag"):
            a = getattr(self, name)
            if a is not None and np.shape(a) != m:
                raise ValueError(f"{name}: (M,) = {m} expected, got {np.shape(a)}")

    def __len__(self) -> int:
        return int(np.asarray(self.observer).size)


@dataclass(frozen=True)
class Measurements:
    """Everything the estimator receives at one step.

    Attributes
    ----------
    gps_r : (L, 2) float, [m]
        The GPS position fixes of the leaders and then the anchors (``Formation.gps_index`` order; (3, 2)
        without anchors) (GPS gives no velocity: each leader
        estimates its own, ``estimator/leaders.py``). A row of NaN: that leader has no fix this step (a GPS
        outage, ``[faults] gps_outages``); its filter only predicts, and no relative measurement is anchored
        on it.
    relative : RangeAzimuth or None
        The followers' lidar measurements delivered at this step; None between measurement times.
    step : int or None
        The control step of this delivery (the episode loop sets it; a filter that re-runs late measurements
        from the step they were taken needs it). None outside the loop.
    heading : (N,) float or None, [rad]
        Every robot's heading-sensor (compass) reading at this step, with its noise (``sim/sensors/compass.py``);
        None for point masses. The lidar's world-frame azimuths and the drives use this same reading.
    """

    gps_r: NDArray[np.float64]
    relative: RangeAzimuth | None = None
    step: int | None = None
    heading: NDArray[np.float64] | None = None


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
