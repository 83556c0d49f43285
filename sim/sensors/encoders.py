"""Wheel encoders of the MuJoCo diffdrive robots: what the unicycle filters' odometry reads."""

from __future__ import annotations

from estimator.measurements import EncoderReading
from sim.plants.mujoco.physics import Physics


class WheelEncoders:
    """Every robot's two wheel encoders (angle and rate, left and right), read from the physics' sensors.

    The encoders are exact (no quantisation): what the odometry model misses is how the soft wheel contacts
    move relative to rolling without slip (``estimator/unicycle/followers.py``).

    Parameters
    ----------
    physics : Physics
        The plant's physics (``MujocoPlant.physics``) of diffdrive robots.
    """

    def __init__(self, physics: Physics) -> None:
        if physics.robot != "diffdrive":
            raise ValueError(f"wheel encoders are on diffdrive robots, not on {physics.robot!r} ones")
        self.physics = physics

    def read(self) -> EncoderReading:
        """The encoders now: angles and rates (N, 2), columns (left, right)."""
        return EncoderReading(self.physics.wheel_angles().copy(), self.physics.wheel_speeds().copy())
