"""A run's sensors as the loop sees them: one ``measure`` per control step, odometry after each plant step.

:class:`SensorSuite` composes the leaders' GPS (every step), one relative sensor (the ideal plant's
range/azimuth or the MuJoCo lidar, every ``period_steps``) and, on diffdrive robots, the wheel encoders.
:class:`FullStateSensor` is the sensor of the ``truth`` estimator. Both implement :class:`Sensors`.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from estimator.base import FullState
from estimator.measurements import EncoderReading, Measurements, RangeAzimuth
from sim.sensors.gps import LeaderGps


class RelativeSensor(Protocol):
    """Range/azimuth of neighbours: ``sim.sensors.range_azimuth`` or ``sim.sensors.lidar``.

    Attributes
    ----------
    rays : int
        Rays per scan of a ray-casting sensor, 0 for one that computes from the true positions.
    """

    rays: int

    def relative(self, r: NDArray[np.float64], k: int) -> RangeAzimuth | None:
        """A batch at step ``k`` (true positions ``r`` (N, 2) [m] for sensors that compute from them)."""

    def world_hits(self) -> NDArray[np.float32]:
        """(N, rays, 2) world-frame hit points of the last scan [m] (ray-casting sensors only)."""

    def stats(self) -> dict[str, Any]:
        """Counters for the run's summary."""


class Encoders(Protocol):
    """Wheel encoders (``sim.sensors.encoders``)."""

    def read(self) -> EncoderReading: ...


class Sensors(Protocol):
    """What the episode loop needs of its sensors.

    Attributes
    ----------
    scan_rays : int
        Rays per lidar scan, 0 without a lidar (``world_hits`` is then never called).
    """

    scan_rays: int

    def measure(self, k: int, r: NDArray[np.float64], v: NDArray[np.float64]) -> Measurements | FullState:
        """What the estimator receives at step ``k``; ``r``, ``v`` (N, 2) are the true states."""

    def odometry(self) -> EncoderReading | None:
        """The wheel encoders now (None without encoders)."""

    def world_hits(self) -> NDArray[np.float32]:
        """(N, scan_rays, 2) world-frame lidar hit points of the last scan [m], NaN for a miss."""

    def stats(self) -> dict[str, Any]:
        """What the sensors report for the run's summary (``{}`` for none)."""


class SensorSuite:
    """Leaders' GPS every step, relative measurements every ``period_steps`` (from step 0), encoders.

    Parameters
    ----------
    gps : LeaderGps
    relative : RelativeSensor
        Sharing ``gps``'s random generator; at a measurement step the GPS noise is drawn first.
    period_steps : int
        Relative measurements at steps ``k`` with ``k % period_steps == 0`` (>= 1).
    encoders : Encoders or None
    faults : sim.faults.channels.FaultChannel or None
        What ``[faults]`` does to the measurements on their way to the filter (None: nothing).
    compass : sim.sensors.compass.Compass or None
        The robots' heading sensor (MuJoCo robots): read every step into ``Measurements.heading``.
    """

    def __init__(
        self,
        gps: LeaderGps,
        relative: RelativeSensor,
        period_steps: int,
        encoders: Encoders | None,
        faults: Any = None,
        compass: Any = None,
    ) -> None:
        if period_steps < 1:
            raise ValueError(f"period_steps must be >= 1, got {period_steps}")
        self.gps = gps
        self.relative = relative
        self.period_steps = int(period_steps)
        self.encoders = encoders
        self.faults = faults
        self.compass = compass
        self.scan_rays = int(relative.rays)

    def measure(self, k: int, r: NDArray[np.float64], v: NDArray[np.float64]) -> Measurements:
        gps_r = self.gps.fix(r)
        relative = self.relative.relative(r, k) if k % self.period_steps == 0 else None
        if self.faults is not None:  # late measurements arrive between scans too
            gps_r, relative = self.faults.gps(k, gps_r), self.faults.relative(k, relative, r)
        heading = None if self.compass is None else self.compass.read(k)
        return Measurements(gps_r=gps_r, relative=relative, step=k, heading=heading)

    def odometry(self) -> EncoderReading | None:
        return None if self.encoders is None else self.encoders.read()

    def world_hits(self) -> NDArray[np.float32]:
        return self.relative.world_hits()

    def stats(self) -> dict[str, Any]:
        return dict(self.relative.stats())


class FullStateSensor:
    """Delivers the exact state every step: the sensor of the ``truth`` estimator."""

    scan_rays = 0

    def measure(self, k: int, r: NDArray[np.float64], v: NDArray[np.float64]) -> FullState:
        return FullState(r, v)

    def odometry(self) -> EncoderReading | None:
        return None

    def world_hits(self) -> NDArray[np.float32]:
        raise RuntimeError("the full-state sensor has no lidar")

    def stats(self) -> dict[str, Any]:
        return {}
