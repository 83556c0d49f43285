"""Differential-drive kinematics: wheel speeds, body rates and the look-ahead (control) point's velocity.

The axle centre ``c`` moves with forward speed ``v`` along the heading ``θ`` and turns at ``ω``; the
control point ``p = c + b e1(θ)``, with ``e1 = [cos θ, sin θ]`` and ``e2 = [-sin θ, cos θ]``, moves at
``ṗ = v e1 + b ω e2``. Wheel speeds are ``φ̇_L,R = (v ∓ ω L/2) / R_w``.

Pure numpy: the motion model of the unicycle filters (``estimator/unicycle/followers.py``) and of the MuJoCo
drive law (``sim/plants/mujoco/drive.py``), which both import it from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class DiffDriveGeometry:
    """What the drive law and the odometry need to know of a differential-drive robot.

    Attributes
    ----------
    wheel_radius : float
        Rolling radius of the driven wheels, in metres.
    track : float
        Distance between the two wheels' contact points, in metres.
    lookahead : float
        Distance b from the axle centre forward to the control point, in metres (> 0).
    max_wheel_speed : float
        Wheel speed limit, in rad/s.
    """

    wheel_radius: float
    track: float
    lookahead: float
    max_wheel_speed: float

    def __post_init__(self) -> None:
        if min(self.wheel_radius, self.track, self.lookahead, self.max_wheel_speed) <= 0:
            raise ValueError(f"every DiffDriveGeometry field must be > 0, got {self}")


SIDES = np.array([-1.0, 1.0])  # wheel columns (left, right): v ∓ ω L/2


def to_body(x: NDArray[np.float64], c: NDArray[np.float64], s: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """World-frame planar vectors (N, 2) as (along e1, along e2) components for headings (cos, sin)."""
    x0, x1 = x[:, 0], x[:, 1]
    return x0 * c + x1 * s, x1 * c - x0 * s


def lookahead_velocity(
    heading: NDArray[np.float64], v: NDArray[np.float64], omega: NDArray[np.float64], b: float
) -> NDArray[np.float64]:
    """``ṗ = v e1 + b ω e2`` (N, 2) [m/s] of the look-ahead point."""
    c, s = np.cos(heading), np.sin(heading)
    side = b * omega
    return np.stack((v * c - side * s, v * s + side * c), axis=1)


def wheel_speeds(
    v: NDArray[np.float64], omega: NDArray[np.float64], geometry: DiffDriveGeometry
) -> NDArray[np.float64]:
    """Wheel speeds (N, 2) [rad/s], columns (left, right), for body rates ``v`` [m/s] and ``ω`` [rad/s]."""
    half = (0.5 * geometry.track / geometry.wheel_radius) * omega
    return (v / geometry.wheel_radius)[:, None] + half[:, None] * SIDES


def body_rates(
    wheels: NDArray[np.float64], geometry: DiffDriveGeometry
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse of :func:`wheel_speeds`: ``(v, ω)`` from wheel speeds (N, 2) [rad/s] (left, right)."""
    rw = geometry.wheel_radius
    return 0.5 * rw * (wheels[:, 0] + wheels[:, 1]), rw * (wheels[:, 1] - wheels[:, 0]) / geometry.track


def point_velocity_to_wheels(
    pdot: NDArray[np.float64], heading: NDArray[np.float64], geometry: DiffDriveGeometry
) -> NDArray[np.float64]:
    """Wheel speeds (N, 2) [rad/s] that move the look-ahead points at ``pdot`` (N, 2) [m/s], world frame."""
    v, side = to_body(pdot, np.cos(heading), np.sin(heading))
    return wheel_speeds(v, side / geometry.lookahead, geometry)


def wheels_to_point_velocity(
    wheels: NDArray[np.float64], heading: NDArray[np.float64], geometry: DiffDriveGeometry
) -> NDArray[np.float64]:
    """Inverse of :func:`point_velocity_to_wheels`: look-ahead point velocities (N, 2) [m/s]."""
    v, omega = body_rates(wheels, geometry)
    return lookahead_velocity(heading, v, omega, geometry.lookahead)
