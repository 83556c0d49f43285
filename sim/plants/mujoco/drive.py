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

**The heading the drive steers with is the robot's belief, not the physics' yaw** (issue 26). At the start of
every control step the plant hands the drive each robot's belief ``θ̂`` (the estimator's heading, or this
step's compass reading, ``sim/sensors/compass.py``: :meth:`DiffDriveDrive.begin_step`); between the drive's
ticks of that step the belief is propagated with the robot's gyro, by the trapezoidal rule on the readings at
consecutive ticks, ``θ̂ ← θ̂ + (h/2)(ω_gyro,prev + ω_gyro,now)`` (:meth:`DiffDriveDrive.heading_for_tick`, and
the compiled ``drive_kernel.physics_tick``, the same bits). The drive's other inputs are the wheel encoders
(wheel speeds) and its own state (``ṗ_des`` and the wheel servos' setpoints, which it commands); nothing of
the physics' pose or velocity reaches the law.

A belief error ``Δ = θ̂ - θ`` makes the drive resolve ``a`` (and ``ṗ_des``) along ``e1(θ + Δ)``, ``e2(θ + Δ)``
while the wheels act along the true ``e1(θ)``, ``e2(θ)``: the point realises

    p̈ = [e1(θ) e2(θ)] [e1(θ+Δ) e2(θ+Δ)]ᵀ a = R(θ) R(θ+Δ)ᵀ a = R(-Δ) a,

and its velocity settles on ``R(-Δ) ṗ_des``: commands rotated by -Δ (``tests/test_drive_heading.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimator.diffdrive import SIDES, DiffDriveGeometry, body_rates, to_body, wheel_speeds
from estimator.models import wrap_angle
from sim.plants.mujoco import compiled as compiled_kernels
from sim.plants.protocol import check_heading

# where ``drive_kernel.physics_tick`` takes a tick's heading from: the heading sensor's exact yaw; the belief
# as it stands; the belief propagated one tick on with the gyros (DiffDriveDrive.heading_for_tick)
HEADING_EXACT, HEADING_BELIEF, HEADING_PROPAGATE = 0, 1, 2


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
    compiled : bool, optional
        Tick with the compiled kernel (``drive_kernel.py``, the same bits) rather than numpy; by default when
        ``compiled.ENABLED``.

    Attributes
    ----------
    pdot_des : (N, 2) float, [m/s]
        Desired point velocities, the drive's state.
    speed_saturated_ticks, torque_saturated_ticks : (N,) int
        Ticks at which a robot's wheel speed limit, or a wheel's torque limit, cut the desired motion.
    last_torque_limited : (N,) bool
        Which robots the torque limit cut at the last tick; the read-only ``no_cut`` (all False) itself
        when none.
    belief : (N,) float, [rad]
        The heading the drive steers with at the current tick: the step's belief (:meth:`begin_step`)
        propagated with the gyro (module docstring). NaN until the first :meth:`begin_step` with a heading.
    exact_heading : bool
        Whether this step reads the heading sensor's exact yaw at every tick instead (``begin_step(None)``:
        the full-state reference and tests of the plant alone).
    """

    def __init__(
        self,
        geometry: DiffDriveGeometry,
        control_dt: float,
        pdot0: NDArray[np.float64],
        torque_band: float | NDArray[np.float64] = np.inf,
        compiled: bool | None = None,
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
        self.no_cut = np.zeros(n, dtype=bool)
        self.no_cut.flags.writeable = False
        self.last_torque_limited = self.no_cut
        self._x = np.empty((n, 4))
        self._restart = np.empty((n, 2))
        # the constants of wheel_speeds and body_rates, evaluated as they do
        self._rw = geometry.wheel_radius
        self._half_track = 0.5 * geometry.track / geometry.wheel_radius
        self._half_rw = 0.5 * geometry.wheel_radius
        self.compiled = compiled_kernels.ENABLED if compiled is None else bool(compiled)
        self._band = np.ascontiguousarray(np.broadcast_to(np.asarray(torque_band, dtype=np.float64), (n, 2)))
        # the heading belief (module docstring): propagated to tick `_belief_tick` of the step; `_tick_in_step`
        # ticks of the step are done
        self.belief = np.full(n, np.nan)
        self._yaw_prev = np.zeros(n)
        self._half_h = 0.5 * self.control_dt
        self.exact_heading = True
        self._tick_in_step = self._belief_tick = 0
        if self.compiled:  # compile (or load from the cache) now rather than in the loop's first tick
            from sim.plants.mujoco import drive_kernel

            self._kernel, self._physics_kernel = drive_kernel.tick, drive_kernel.physics_tick
            # cosines, sines | setpoints, wheel speeds, accelerations: physics_tick's scratch
            self._scratch = (np.empty(n), np.empty(n), np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)))
            one = np.zeros((1, 2))
            drive_kernel.tick(one.copy(), one, np.ones(1), np.zeros(1), one, one, one, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0,
                              1.0, np.empty((1, 2)), np.empty(1, dtype=bool), np.zeros(1, dtype=np.int64))  # fmt: skip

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
        if self.compiled:  # the same bits as _tick_numpy (sim/plants/mujoco/drive_kernel.py)
            accel, torque = np.empty(self._x.shape[:1] + (2,)), np.empty(self._x.shape[0], dtype=bool)
            g = self.geometry
            cut = self._kernel(
                self.pdot_des, np.asarray(a, dtype=np.float64), np.cos(heading), np.sin(heading),
                np.asarray(setpoints, dtype=np.float64), np.asarray(wheel_speeds_now, dtype=np.float64),
                self._band, self._rw, self._half_track, self._half_rw, g.track, g.lookahead, self.control_dt,
                g.max_wheel_speed, accel, torque, self.torque_saturated_ticks,
            )  # fmt: skip
            if cut >= 0:
                self.last_torque_limited = torque if cut else self.no_cut
                self._tick_in_step += 1
                return accel
        accel = self._tick_numpy(a, heading, setpoints, wheel_speeds_now)
        self._tick_in_step += 1
        return accel

    def begin_step(self, heading: NDArray[np.float64] | None, yaw_rate: NDArray[np.float64] | None = None) -> None:
        """Start a control step with each robot's heading belief (module docstring).

        Parameters
        ----------
        heading : (N,) float or None, [rad]
            The robots' heading belief now (finite), which the following ticks propagate with the gyro; None:
            the ticks of this step read the heading sensor's exact yaw instead (:attr:`exact_heading`).
        yaw_rate : (N,) float, [rad/s]
            The gyros' yaw rates now (needed with a heading): the first reading the propagation averages.
        """
        self._tick_in_step = self._belief_tick = 0
        self.exact_heading = heading is None
        if heading is None:
            return
        self.belief[:] = check_heading(heading, self.belief.shape[0])
        self._yaw_prev[:] = yaw_rate

    def heading_for_tick(self, physics: Any) -> NDArray[np.float64]:
        """(N,) the heading [rad] this tick steers with: the belief propagated to it with ``physics``' gyros
        (``Physics.yaw_rates``, read once per tick), or in an :attr:`exact_heading` step the heading sensor's
        yaw (``Physics.headings``)."""
        if self.exact_heading:
            return physics.headings()
        if self._belief_tick < self._tick_in_step:  # one tick on: the trapezoid over it
            now = physics.yaw_rates()
            self.belief += self._half_h * (self._yaw_prev + now)
            self._yaw_prev[:] = now
            self._belief_tick = self._tick_in_step
        return self.belief

    def tick_physics(self, a: NDArray[np.float64], physics: Any) -> bool:
        """:meth:`tick` on ``physics`` (a diffdrive ``Physics``): the heading (:meth:`heading_for_tick`: the
        belief propagated with the gyros, or the exact yaw), setpoints and wheel speeds read from its arrays and
        the wheel accelerations written to its controls, in one compiled call (``drive_kernel.physics_tick``,
        the same bits as :meth:`heading_for_tick`, reading them, :meth:`tick` and ``set_controls``).

        Returns False when the drive is not compiled or numpy's trigonometry is not the C library's here
        (``compiled.numpy_math_is_libm``), having changed nothing, or when a wheel speed target is beyond the
        limit, having changed nothing but the belief's propagation to this tick (which
        :meth:`heading_for_tick` then returns as it is): the caller then takes the tick the long way.
        """
        if not self.compiled or not compiled_kernels.numpy_math_is_libm():
            return False
        sd, left, right, gyro_col, act, setpoint_col, speed_col, ctrl, ctrl_col = physics.drive_layout()
        n, g = self.pdot_des.shape[0], self.geometry
        torque = np.empty(n, dtype=bool)
        scratch = self._scratch
        if self.exact_heading:
            mode = HEADING_EXACT
        elif self._belief_tick < self._tick_in_step:
            mode = HEADING_PROPAGATE
        else:
            mode = HEADING_BELIEF
        cut = self._physics_kernel(
            sd, left, right, gyro_col, mode, self.belief, self._yaw_prev, self._half_h, act, setpoint_col,
            speed_col, ctrl, ctrl_col, self.pdot_des, np.asarray(a, dtype=np.float64), self._band, self._rw,
            self._half_track, self._half_rw, g.track, g.lookahead, self.control_dt, g.max_wheel_speed, scratch[0],
            scratch[1], scratch[2], scratch[3], scratch[4], torque, self.torque_saturated_ticks,
        )  # fmt: skip
        self._belief_tick = self._tick_in_step
        if cut < 0:
            return False
        self.last_torque_limited = torque if cut else self.no_cut
        self._tick_in_step += 1
        return True

    def prepare(self, physics: Any) -> None:
        """Compile (or load from the cache) :meth:`tick_physics` for ``physics``' array types now, on copies,
        rather than in the loop's first tick."""
        if self.compiled and compiled_kernels.numpy_math_is_libm():
            sd, left, right, gyro_col, *rest = [np.copy(x) for x in physics.drive_layout()]
            n = self.pdot_des.shape[0]
            self._physics_kernel(sd, left, right, gyro_col, HEADING_EXACT, np.zeros(n), np.zeros(n), 1.0,
                                 *rest, self.pdot_des.copy(), np.zeros((n, 2)), self._band, 1.0, 1.0, 1.0, 1.0, 1.0,
                                 1.0, 1.0, *(np.empty_like(x) for x in self._scratch), np.empty(n, dtype=bool),
                                 np.zeros(n, dtype=np.int64))  # fmt: skip

    def _tick_numpy(
        self,
        a: NDArray[np.float64],
        heading: NDArray[np.float64],
        setpoints: NDArray[np.float64],
        wheel_speeds_now: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """:meth:`tick` in numpy: the reference of the compiled path, and the tick at the wheel speed limit."""
        # The arithmetic of to_body, wheel_speeds and body_rates element by element (the same bits), in few
        # numpy calls: a tick runs 50 times per simulated second, and small-array calls cost ~1 us each.
        g, h, b, rw, k = self.geometry, self.control_dt, self.geometry.lookahead, self._rw, self._half_track
        c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
        x = self._x  # (N, 4): desired point velocity | commanded acceleration, world frame
        x[:, :2] = self.pdot_des
        x[:, 2:] = a
        xc, xs = x * c, x * s
        along = xc[:, 0::2] + xs[:, 1::2]  # (N, 2): v | a·e1 (to_body)
        across = xc[:, 1::2] - xs[:, 0::2]  # (N, 2): side = b ω | a·e2
        target = (along[:, 0] / rw)[:, None] + (k * (across[:, 0] / b))[:, None] * SIDES  # wheel_speeds
        vmax = g.max_wheel_speed
        over = None
        # keep the direction of motion, scale its speed; written so that a NaN (which max() spreads to the
        # whole array) falls through to the per-robot test rather than switching the limit off for everyone
        if not (target.max() <= vmax and target.min() >= -vmax):
            peak = np.abs(target).max(axis=1)
            over = peak > vmax
            target = target * np.where(over, vmax / np.maximum(peak, 1e-300), 1.0)[:, None]
            self.speed_saturated_ticks += over
        band = self.torque_band
        reachable = np.minimum(np.maximum(target, wheel_speeds_now - band), wheel_speeds_now + band)
        changed = reachable != target
        torque = self.no_cut
        if np.count_nonzero(changed):
            torque = changed[:, 0] | changed[:, 1]
            self.torque_saturated_ticks += torque
        left, right = reachable[:, 0], reachable[:, 1]
        v, omega = self._half_rw * (left + right), rw * (right - left) / g.track  # body_rates
        if over is not None or torque is not self.no_cut:  # anti-windup: restart from what the wheels can do
            cut = torque if over is None else over | torque
            # lookahead_velocity(heading, v, omega, b), with this tick's cos and sin
            side, cos, sin = b * omega, c[:, 0], s[:, 0]
            restart = self._restart
            np.subtract(v * cos, side * sin, out=restart[:, 0])
            np.add(v * sin, side * cos, out=restart[:, 1])
            self.pdot_des = np.where(cut[:, None], restart, self.pdot_des)
        # the feedback-linearizing rates, as wheel accelerations, plus reaching `reachable` within the tick
        v_dot, omega_dot = along[:, 1] + b * omega * omega, (across[:, 1] - v * omega) / b
        accel = (v_dot / rw)[:, None] + (k * omega_dot)[:, None] * SIDES + (reachable - setpoints) / h
        self.pdot_des = self.pdot_des + h * a
        self.last_torque_limited = torque
        return accel
