"""Drive laws of the wheeled plants: planar acceleration of a control point -> wheel commands.

Pure numpy (no MuJoCo): the MuJoCo plant calls these at its drive rate, tests check them against closed
forms.

Differential drive, feedback linearization of the look-ahead point. The axle centre ``c`` moves with
forward speed ``v`` along the heading ``θ`` and turns at ``ω``; the point ``p = c + b e1(θ)``, with
``e1 = [cos θ, sin θ]`` and ``e2 = [-sin θ, cos θ]``, has

    ṗ = v e1 + b ω e2,        p̈ = (v̇ - b ω²) e1 + (v ω + b ω̇) e2,

so a desired ``p̈ = a`` is obtained exactly (for b > 0) with

    v̇ = a·e1 + b ω²,          ω̇ = (a·e2 - v ω) / b.

``(v, ω)`` are the states of a dynamic extension. On the MuJoCo robot they are the wheel speed setpoints
``φ̇_L,R = (v ∓ ω L/2) / R_w``, held as the wheel servos' activations and integrated by the physics from
the commanded wheel accelerations ``φ̈_L,R = (v̇ ∓ ω̇ L/2) / R_w`` (the same linear map), so the setpoints
are continuous and the servos are never kicked by a staircase.

:class:`DiffDriveDrive` anchors the extension in the world frame: its state is the desired point velocity
``ṗ_des = ∫ a dt`` (what the double integrator would do), and at every tick the setpoints the robot should
have at its measured heading, ``[v; b ω] = R(θ)ᵀ ṗ_des``, are reached by the end of the tick (the
correction is added to the wheel accelerations). Without that anchor the wheels' lag in turning (the servo
time constant ``τ = J_eff / k_v``, about 7 ms) would leave a heading offset that rotates the realised
velocity for good; with it the point follows ``∫∫ a`` delayed by about τ.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimator.diffdrive import DiffDriveGeometry, body_rates, lookahead_velocity, to_body, wheel_speeds
from estimator.models import wrap_angle


def lookahead_rates(
    a: NDArray[np.float64], heading: NDArray[np.float64], v: NDArray[np.float64], omega: NDArray[np.float64], b: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(v̇, ω̇)`` that give the look-ahead point the acceleration ``a`` (module docstring).

    Parameters
    ----------
    a : (N, 2) float, [m/s^2]
        Desired acceleration of each look-ahead point, world frame.
    heading : (N,) float, [rad]
    v : (N,) float, [m/s]
        Forward speed of the axle centre.
    omega : (N,) float, [rad/s]
        Yaw rate.
    b : float, [m]
        Look-ahead distance.

    Returns
    -------
    v_dot : (N,) float, [m/s^2]
    omega_dot : (N,) float, [rad/s^2]
    """
    along, across = to_body(a, np.cos(heading), np.sin(heading))
    return along + b * omega * omega, (across - v * omega) / b


def wheel_accelerations(
    a: NDArray[np.float64], heading: NDArray[np.float64], setpoints: NDArray[np.float64], geometry: DiffDriveGeometry
) -> NDArray[np.float64]:
    """Wheel angular accelerations (N, 2) [rad/s²] (left, right) that give the look-ahead points ``a``.

    Parameters
    ----------
    a : (N, 2) float, [m/s^2]
        Desired accelerations of the look-ahead points, world frame.
    heading : (N,) float, [rad]
    setpoints : (N, 2) float, [rad/s]
        Current wheel speed setpoints (the dynamic extension's state), (left, right).
    geometry : DiffDriveGeometry
    """
    v, omega = body_rates(setpoints, geometry)
    v_dot, omega_dot = lookahead_rates(a, heading, v, omega, geometry.lookahead)
    return wheel_speeds(v_dot, omega_dot, geometry)  # the map from body rates to wheel rates is linear


class Odometry:
    """Dead reckoning of each axle centre from wheel encoder angles and a heading sensor.

    Distance from the encoders, ``Δs = R_w (Δφ_L + Δφ_R) / 2``, integrated along the mid-interval heading;
    the heading itself is the heading sensor's (a compass/IMU yaw), not integrated from the encoders.

    Parameters
    ----------
    pose0 : (N, 3) float, [m, m, rad]
        Initial axle-centre pose (x, y, θ).
    wheel_angles0 : (N, 2) float, [rad]
        Encoder readings (left, right) at ``pose0``.
    geometry : DiffDriveGeometry

    Attributes
    ----------
    pose : (N, 3) float, [m, m, rad]
        Dead-reckoned axle-centre pose.
    """

    def __init__(
        self, pose0: NDArray[np.float64], wheel_angles0: NDArray[np.float64], geometry: DiffDriveGeometry
    ) -> None:
        self.pose = np.array(pose0, dtype=np.float64)
        self._angles = np.array(wheel_angles0, dtype=np.float64)
        if self.pose.ndim != 2 or self.pose.shape[1] != 3 or self._angles.shape != (self.pose.shape[0], 2):
            raise ValueError(
                f"pose0 (N, 3) and wheel_angles0 (N, 2) expected, got {self.pose.shape}, {self._angles.shape}"
            )
        self.geometry = geometry

    def update(self, wheel_angles: NDArray[np.float64], heading: NDArray[np.float64]) -> None:
        """Advance with the current encoder angles (N, 2) [rad] and heading readings (N,) [rad]."""
        step = wheel_angles - self._angles
        self._angles = np.array(wheel_angles, dtype=np.float64)
        ds = 0.5 * self.geometry.wheel_radius * (step[:, 0] + step[:, 1])
        turn = wrap_angle(heading - self.pose[:, 2])
        mid = self.pose[:, 2] + 0.5 * turn
        self.pose[:, 0] += ds * np.cos(mid)
        self.pose[:, 1] += ds * np.sin(mid)
        self.pose[:, 2] = wrap_angle(heading)

    def control_points(self) -> NDArray[np.float64]:
        """Dead-reckoned look-ahead points ``c + b e1(θ)`` (N, 2) [m]."""
        b, th = self.geometry.lookahead, self.pose[:, 2]
        return self.pose[:, :2] + b * np.stack((np.cos(th), np.sin(th)), axis=1)


class DiffDriveDrive:
    """The diffdrive drive loop: commanded point accelerations -> wheel accelerations (module docstring).

    Parameters
    ----------
    geometry : DiffDriveGeometry
    control_dt : float
        Drive-loop period h, in seconds.
    pdot0 : (N, 2) float, [m/s]
        Initial desired point velocities (the robots' initial velocities).
    torque_band : float or (N, 2) float, [rad/s]
        How far a wheel speed setpoint may lead the wheel before its servo is at the torque limit
        (``torque limit / k_v``); a setpoint beyond is pulled back (anti-windup).

    Attributes
    ----------
    pdot_des : (N, 2) float, [m/s]
        Desired point velocities, the drive's state.
    speed_saturated_ticks, torque_saturated_ticks : (N,) int
        Ticks at which a robot's wheel speed limit, or a wheel's torque limit, cut the desired motion.
    last_torque_limited : (N,) bool
        Which robots the torque limit cut at the last tick.
    """

    def __init__(
        self,
        geometry: DiffDriveGeometry,
        control_dt: float,
        pdot0: NDArray[np.float64],
        torque_band: float | NDArray[np.float64] = np.inf,
    ) -> None:
        if control_dt <= 0:
            raise ValueError(f"control_dt must be > 0, got {control_dt}")
        self.geometry = geometry
        self.control_dt = float(control_dt)
        self.pdot_des = np.array(pdot0, dtype=np.float64)
        n = self.pdot_des.shape[0]
        self.torque_band = torque_band
        self.speed_saturated_ticks = np.zeros(n, dtype=np.int64)
        self.torque_saturated_ticks = np.zeros(n, dtype=np.int64)
        self.last_torque_limited = np.zeros(n, dtype=bool)

    def tick(
        self,
        a: NDArray[np.float64],
        heading: NDArray[np.float64],
        setpoints: NDArray[np.float64],
        wheel_speeds_now: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """One drive tick; returns the wheel accelerations (N, 2) [rad/s²] to hold until the next.

        Parameters
        ----------
        a : (N, 2) float, [m/s^2]
            Commanded point accelerations, world frame.
        heading : (N,) float, [rad]
            From the heading sensors.
        setpoints : (N, 2) float, [rad/s]
            The wheel servos' current speed setpoints.
        wheel_speeds_now : (N, 2) float, [rad/s]
            From the wheel encoders.
        """
        g, h, b = self.geometry, self.control_dt, self.geometry.lookahead
        c, s = np.cos(heading), np.sin(heading)
        v, side = to_body(self.pdot_des, c, s)  # side = b ω
        target = wheel_speeds(v, side / b, g)
        peak = np.abs(target).max(axis=1)
        over = peak > g.max_wheel_speed
        if over.any():  # keep the direction of motion, scale its speed
            target = target * np.where(over, g.max_wheel_speed / np.maximum(peak, 1e-300), 1.0)[:, None]
            self.speed_saturated_ticks += over
        band = self.torque_band
        reachable = np.minimum(np.maximum(target, wheel_speeds_now - band), wheel_speeds_now + band)
        torque = (reachable != target).any(axis=1)
        if torque.any():
            self.torque_saturated_ticks += torque
        cut = over | torque
        v, omega = body_rates(reachable, g)
        if cut.any():  # anti-windup: the desired motion restarts from what the wheels can do
            self.pdot_des = np.where(cut[:, None], lookahead_velocity(heading, v, omega, b), self.pdot_des)
        # the feedback-linearizing rates, as wheel accelerations, plus reaching `reachable` within the tick
        along, across = to_body(a, c, s)
        accel = wheel_speeds(along + b * omega * omega, (across - v * omega) / b, g) + (reachable - setpoints) / h
        self.pdot_des = self.pdot_des + h * a
        self.last_torque_limited = torque
        return accel
