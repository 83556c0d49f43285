"""The MuJoCo plant: N wheeled (or holonomic) robots on a floor, driven by the paper's planar accelerations.

Three layers, as in dm_control: the MJCF files in ``models/`` are the model; :func:`compose_scene` attaches
one robot per agent to an arena with ``mujoco.MjSpec`` (name prefix ``agent<id>/``); :class:`Physics`
gives named, vectorised accessors (no code indexes ``qpos`` by number); :class:`MujocoPlant` offers the
point plant's interface (``r``, ``v``, ``step(u)``) with the drive loop of ``sim/drive.py`` in between.

**The control point.** ``r`` and ``v`` are those of each robot's ``control_point`` site: on the axis of the
chassis cylinder, at the lidar's height. For ``diffdrive`` the chassis is centred a distance ``b`` ahead of
the wheel axle, so that site *is* the feedback-linearized look-ahead point, and it is also the centre of
the circle another robot's lidar fits to its hits (``sim/lidar.py``). What the filters estimate, what the
drive controls and what the lidar measures are therefore one point; no conversion needs the target's
heading. For ``omni`` the control point is the base centre.

**Timing.** ``step(u)`` advances one control sample time ``dt`` (the scenario's ΔT, e.g. 0.1 s): the drive
loop runs ``dt * control_rate_hz`` ticks, each holding its actuator commands for
``physics_rate_hz / control_rate_hz`` physics steps. ``u`` (plus process noise ``η``, as in the point
plant) is held over the whole ``dt``. The stepping is split (``mj_step2`` ... ``mj_step1``) so that
positions, sensors and kinematics read at a tick are those of the current state (after a plain ``mj_step``
they lag one physics step); the result is bitwise that of ``mj_step``.

Only this module and ``sim/lidar.py`` import ``mujoco`` (DESIGN.md section 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from sim.drive import DiffDriveDrive, DiffDriveGeometry, Odometry

MODELS = Path(__file__).resolve().parents[1] / "models"
ROBOTS = ("diffdrive", "omni")
ARENAS = ("floor", "walled")

# Geom groups (models/*/README.md): what the lidar sees and what it must never report.
FLOOR_GROUP = 0
OBSTACLE_GROUP = 1  # walls and pillars: seen, they occlude, they are not robots
BODY_GROUP = 2  # the chassis cylinder of each robot: the only robot geom the lidar sees
WHEEL_GROUP = 3  # wheels and casters: masked out of the lidar

SETTLE_TIME = 0.1  # [s] simulated at construction so the wheels are seated on the floor at t = 0


def robot_prefix(agent_id: int) -> str:
    """Name prefix of agent ``agent_id``'s elements in a composed scene, e.g. ``"agent7/"``."""
    return f"agent{int(agent_id)}/"


def _yaw_quat(yaw: float) -> list[float]:
    return [float(np.cos(0.5 * yaw)), 0.0, 0.0, float(np.sin(0.5 * yaw))]


def compose_scene(
    robot: str,
    positions: NDArray[np.float64],
    headings: NDArray[np.float64] | float = 0.0,
    ids: NDArray[np.int64] | None = None,
    arena: str = "floor",
    physics_rate_hz: float = 500.0,
) -> mujoco.MjSpec:
    """An arena with one ``robot`` per agent, placed at its position and heading.

    Parameters
    ----------
    robot : str
        ``"diffdrive"`` or ``"omni"`` (a folder of ``models/``).
    positions : (N, 2) float, [m]
        Where each robot's control point starts.
    headings : (N,) float or float, [rad]
        Initial headings (x axis of the robot from the world x axis).
    ids : (N,) int, optional
        Agent ids for the name prefixes; 1..N when None.
    arena : str
        ``"floor"`` or ``"walled"`` (a file of ``models/arenas/``).
    physics_rate_hz : float
        Physics rate; the timestep is its inverse, in seconds.

    Returns
    -------
    mujoco.MjSpec
        Not compiled; ``spec.compile()`` gives the model.
    """
    if robot not in ROBOTS:
        raise ValueError(f"robot: expected one of {', '.join(ROBOTS)}, got {robot!r}")
    if arena not in ARENAS:
        raise ValueError(f"arena: expected one of {', '.join(ARENAS)}, got {arena!r}")
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions: expected (N, 2), got {positions.shape}")
    n = positions.shape[0]
    headings = np.broadcast_to(np.asarray(headings, dtype=np.float64), (n,))
    ids = np.arange(1, n + 1) if ids is None else np.asarray(ids, dtype=np.int64)
    if ids.shape != (n,) or np.unique(ids).size != n:
        raise ValueError(f"ids: expected {n} distinct ids, got {ids}")
    if not physics_rate_hz > 0:
        raise ValueError(f"physics_rate_hz must be > 0, got {physics_rate_hz}")

    scene = mujoco.MjSpec.from_file(str(MODELS / "arenas" / f"{arena}.xml"))
    scene.copy_during_attach = True  # the same robot spec is attached once per agent
    scene.modelname = f"{arena} with {n} {robot}"
    scene.option.timestep = 1.0 / physics_rate_hz
    scene.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST  # wheel servos: DESIGN.md section 8
    part = mujoco.MjSpec.from_file(str(MODELS / robot / f"{robot}.xml"))
    part.option.timestep = scene.option.timestep  # else attaching warns of the conflict (the scene's wins)
    part.option.integrator = scene.option.integrator
    for agent_id, (x, y), yaw in zip(ids, positions, headings, strict=True):
        prefix = robot_prefix(agent_id)
        frame = scene.worldbody.add_frame(name=f"{prefix}start", pos=[x, y, 0.0], quat=_yaw_quat(yaw))
        scene.attach(part, prefix=prefix, frame=frame)
    return scene


class Physics:
    """Named, vectorised access to a composed scene: rows are robots in ``ids`` order.

    Every id below is looked up by name once; the accessors index MuJoCo's arrays with the resulting
    index arrays, so they cost one fancy-indexing per call whatever N is.

    Parameters
    ----------
    model : mujoco.MjModel
        Compiled from :func:`compose_scene`.
    ids : (N,) int
        Agent ids, in row order.
    robot : str
        ``"diffdrive"`` or ``"omni"``.

    Attributes
    ----------
    model, data
    n_robots : int
    base_body : (N,) int
        Body id of each robot's base (the lidar's ``bodyexclude``).
    chassis_geom : (N,) int
    control_site, lidar_site : (N,) int
        Site ids.
    geom_robot : (ngeom,) int
        Row of the robot whose chassis a geom is, -1 for every other geom.
    chassis_radius : float
        Radius of the chassis cylinder, in metres (what the lidar fits).
    actuators : (N, k) int
        Actuator ids: (left, right) wheels for diffdrive; (force_x, force_y, yaw) for omni.
    force_limit, ctrl_limit : (N, k) float
        Upper force limit (inf where none) and upper control limit of each actuator.
    footprint_radius : float
        Farthest reach of a robot's colliding geoms from its control point, in metres.
    geometry : DiffDriveGeometry
        diffdrive only: wheel radius, track, look-ahead b and wheel speed limit, read from the model.
    servo_gain : float
        diffdrive only: the wheel servos' kv, in N m s/rad.
    mass : (N,) float
        omni only: mass moved by the planar joints, in kg.
    planar_damping : (N, 2) float
        omni only: damping of the slide joints, in N s/m.
    """

    def __init__(self, model: mujoco.MjModel, ids: NDArray[np.int64], robot: str) -> None:
        self.model, self.data = model, mujoco.MjData(model)
        # MjData's arrays never move: keep the views (each attribute access builds a new wrapper)
        d = self.data
        self._sensordata, self._act, self._ctrl, self._qvel = d.sensordata, d.act, d.ctrl, d.qvel
        self._actuator_force = d.actuator_force
        self.ids = np.asarray(ids, dtype=np.int64)
        self.robot = robot
        self.n_robots = self.ids.size
        prefixes = [robot_prefix(i) for i in self.ids]

        def ids_of(kind: Any, names: tuple[str, ...]) -> NDArray[np.int64]:
            out = np.array([[mujoco.mj_name2id(model, kind, p + name) for name in names] for p in prefixes])
            if np.any(out < 0):
                missing = [f"{prefixes[i]}{names[j]}" for i, j in zip(*np.nonzero(out < 0), strict=True)]
                raise ValueError(f"the {robot} model lacks {missing[:3]}")
            return out

        def sensor_columns(names: tuple[str, ...]) -> NDArray[np.int64]:
            sid = ids_of(mujoco.mjtObj.mjOBJ_SENSOR, names)  # (N, len(names))
            return np.concatenate(
                [model.sensor_adr[sid[:, j], None] + np.arange(model.sensor_dim[sid[0, j]]) for j in range(len(names))],
                axis=1,
            )

        obj = mujoco.mjtObj
        self.base_body = ids_of(obj.mjOBJ_BODY, ("base",))[:, 0]
        self.chassis_geom = ids_of(obj.mjOBJ_GEOM, ("chassis",))[:, 0]
        self.control_site = ids_of(obj.mjOBJ_SITE, ("control_point",))[:, 0]
        self.lidar_site = ids_of(obj.mjOBJ_SITE, ("lidar",))[:, 0]
        self._heading_quat_t = sensor_columns(("heading",)).T.copy()  # (4, N): rows w, x, y, z
        self._gyro = sensor_columns(("gyro",))  # (N, 3) body frame
        self._cp_pos = sensor_columns(("control_point_pos",))  # (N, 3)
        self._cp_vel = sensor_columns(("control_point_vel",))  # (N, 3) world frame
        self.geom_robot = np.full(model.ngeom, -1, dtype=np.int64)
        self.geom_robot[self.chassis_geom] = np.arange(self.n_robots)
        self.footprint_radius = self._footprint_radius()
        radii = model.geom_size[self.chassis_geom, 0]
        if np.ptp(radii) > 0 or np.any(model.geom_type[self.chassis_geom] != mujoco.mjtGeom.mjGEOM_CYLINDER):
            raise ValueError("every chassis must be a cylinder of one radius (the lidar fits that circle)")
        self.chassis_radius = float(radii[0])
        if robot == "diffdrive":
            self.actuators = ids_of(obj.mjOBJ_ACTUATOR, ("left_wheel", "right_wheel"))
            self._wheel_angle = sensor_columns(("left_wheel_angle", "right_wheel_angle"))
            self._wheel_speed = sensor_columns(("left_wheel_speed", "right_wheel_speed"))
            self._wheel_setpoint = model.actuator_actadr[self.actuators]  # (N, 2) activations
            if np.any(self._wheel_setpoint < 0):
                raise ValueError("diffdrive: the wheel actuators must integrate their setpoints (dyntype integrator)")
            self.geometry = self._diffdrive_geometry(prefixes[0])
            self.servo_gain = float(model.actuator_gainprm[self.actuators[0, 0], 0])  # kv [N m s/rad]
        elif robot == "omni":
            self.actuators = ids_of(obj.mjOBJ_ACTUATOR, ("force_x", "force_y", "yaw"))
            joints = ids_of(obj.mjOBJ_JOINT, ("x", "y"))
            self._planar_dof = model.jnt_dofadr[joints]  # (N, 2)
            # The slide axes turn with the attachment frame's yaw: (N, 2, 2) frame -> world rotations.
            w, z = model.body_quat[self.base_body, 0], model.body_quat[self.base_body, 3]
            yaw = 2.0 * np.arctan2(z, w)
            self._frame_cos, self._frame_sin = np.cos(yaw), np.sin(yaw)  # frame -> world rotation per robot
            self.mass = model.body_subtreemass[self.base_body].copy()  # (N,) [kg]
            self.planar_damping = model.dof_damping[self._planar_dof].copy()  # (N, 2) [N s/m]
        else:
            raise ValueError(f"robot: expected one of {', '.join(ROBOTS)}, got {robot!r}")
        limited = model.actuator_forcelimited[self.actuators.ravel()].astype(bool)
        # a clamped force equals the limit up to rounding: count it as at the limit
        self.force_limit = np.where(
            limited, model.actuator_forcerange[self.actuators.ravel(), 1] * (1.0 - 1e-9), np.inf
        ).reshape(self.actuators.shape)
        self.ctrl_limit = model.actuator_ctrlrange[self.actuators.ravel(), 1].reshape(self.actuators.shape)

    def _footprint_radius(self) -> float:
        """Largest horizontal reach [m] of a robot's colliding geoms from its control point (robot 0)."""
        m, d = self.model, mujoco.MjData(self.model)
        mujoco.mj_kinematics(m, d)
        body = self.base_body[0]
        subtree = np.flatnonzero((m.body_rootid == m.body_rootid[body]) & (np.arange(m.nbody) >= body))
        geoms = np.flatnonzero(np.isin(m.geom_bodyid, subtree) & ((m.geom_contype != 0) | (m.geom_conaffinity != 0)))
        reach = np.linalg.norm(d.geom_xpos[geoms, :2] - d.site_xpos[self.control_site[0], :2], axis=1)
        return float(np.max(reach + m.geom_rbound[geoms]))

    def _diffdrive_geometry(self, prefix: str) -> DiffDriveGeometry:
        # Read from the model, so models/diffdrive/diffdrive.xml is the one place these numbers live.
        m = self.model
        left, right = (m.body(prefix + name) for name in ("left_wheel", "right_wheel"))
        if not np.isclose(left.pos[0], right.pos[0]) or left.pos[0] >= 0:
            raise ValueError("diffdrive: both wheels must sit on one axle behind the control point")
        return DiffDriveGeometry(
            wheel_radius=float(m.geom(prefix + "left_wheel").size[0]),
            track=float(left.pos[1] - right.pos[1]),
            lookahead=float(-left.pos[0]),
            max_wheel_speed=float(m.actuator(prefix + "left_wheel").actrange[1]),
        )

    def servo_lags(self) -> tuple[float, float]:
        """Time constants ``(τ_v, τ_ω)`` [s] of the diffdrive wheel servos when rolling and when turning.

        ``τ = J / k_v`` with J the inertia one wheel servo drives: from the kinetic energy ``½ q̇ᵀ M q̇`` of
        robot 0 rolling straight at 1 m/s (``J = m_eff R² / 2``) and turning about its axle centre at
        1 rad/s (``J = 2 I_eff R² / L²``), wheels rolling without slip, M the joint-space inertia.
        """
        m, d, g = self.model, self.data, self.geometry
        free = m.jnt_dofadr[m.body_jntadr[self.base_body[0]]]
        wheels = m.jnt_dofadr[m.actuator_trnid[self.actuators[0], 0]]
        th = self.headings()[0]
        e1, e2 = np.array([np.cos(th), np.sin(th), 0.0]), np.array([-np.sin(th), np.cos(th), 0.0])
        kv = self.servo_gain
        roll, turn = np.zeros(m.nv), np.zeros(m.nv)
        roll[free : free + 3], roll[wheels] = e1, 1.0 / g.wheel_radius
        # turning about the axle: the base origin (b ahead of it) moves sideways at b ω
        turn[free : free + 3], turn[free + 5] = g.lookahead * e2, 1.0
        turn[wheels] = np.array([-1.0, 1.0]) * 0.5 * g.track / g.wheel_radius
        m_roll, m_turn = np.zeros(m.nv), np.zeros(m.nv)
        mujoco.mj_mulM(m, d, m_roll, roll)
        mujoco.mj_mulM(m, d, m_turn, turn)
        m_eff, i_eff = roll @ m_roll, turn @ m_turn
        r, track = g.wheel_radius, g.track
        return 0.5 * m_eff * r * r / kv, 2.0 * i_eff * r * r / (track * track) / kv

    # ---- state ------------------------------------------------------------------------------------------
    # Valid whenever kinematics and sensors are current: after forward() or a tick of MujocoPlant.step.

    def control_points(self) -> NDArray[np.float64]:
        """Control-point positions (N, 2) [m], world frame."""
        return self._sensordata[self._cp_pos[:, :2]]

    def control_point_velocities(self) -> NDArray[np.float64]:
        """Control-point velocities (N, 2) [m/s], world frame."""
        return self._sensordata[self._cp_vel[:, :2]]

    def headings(self) -> NDArray[np.float64]:
        """Yaw of each robot from its heading sensor (N,) [rad], in [-π, π)."""
        w, x, y, z = self._sensordata[self._heading_quat_t]
        return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def yaw_rates(self) -> NDArray[np.float64]:
        """Body-frame z angular velocity from each gyro (N,) [rad/s]."""
        return self._sensordata[self._gyro[:, 2]]

    def robot_pose(self, i: int) -> NDArray[np.float64]:
        """(x, y, θ) [m, m, rad] of robot row ``i``'s control point and heading."""
        return np.array([*self.control_points()[i], self.headings()[i]])

    def poses(self) -> NDArray[np.float64]:
        """(N, 3) [m, m, rad]: every robot's control point and heading."""
        return np.column_stack([self.control_points(), self.headings()])

    def axle_poses(self) -> NDArray[np.float64]:
        """(N, 3) [m, m, rad]: diffdrive axle centres ``p - b e1(θ)`` and headings (the odometry's frame)."""
        p, th = self.control_points(), self.headings()
        b = self.geometry.lookahead
        return np.column_stack([p[:, 0] - b * np.cos(th), p[:, 1] - b * np.sin(th), th])

    def wheel_angles(self) -> NDArray[np.float64]:
        """Wheel encoder angles (N, 2) [rad], (left, right); diffdrive only."""
        return self._sensordata[self._wheel_angle]

    def wheel_speeds(self, i: int | None = None) -> NDArray[np.float64]:
        """Wheel encoder speeds [rad/s], (left, right): (N, 2), or (2,) for row ``i``; diffdrive only."""
        speeds = self._sensordata[self._wheel_speed]
        return speeds if i is None else speeds[i]

    def wheel_setpoints(self) -> NDArray[np.float64]:
        """Wheel speed setpoints (N, 2) [rad/s] held by the wheel servos, (left, right); diffdrive only."""
        return self._act[self._wheel_setpoint]

    def set_wheel_setpoints(self, setpoints: NDArray[np.float64]) -> None:
        """Overwrite the wheel servos' speed setpoints (N, 2) [rad/s]; diffdrive only."""
        self._act[self._wheel_setpoint] = setpoints

    def planar_velocities(self) -> NDArray[np.float64]:
        """Velocities of the omni bases' slide joints (N, 2) [m/s], world frame; omni only."""
        q = self._qvel[self._planar_dof]
        c, s = self._frame_cos, self._frame_sin
        return np.stack((c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1]), axis=1)

    def planar_forces_to_joints(self, force: NDArray[np.float64]) -> NDArray[np.float64]:
        """World-frame planar forces (N, 2) [N] as forces along each omni base's slide joints (N, 2) [N]."""
        c, s = self._frame_cos, self._frame_sin
        return np.stack((c * force[:, 0] + s * force[:, 1], c * force[:, 1] - s * force[:, 0]), axis=1)

    def actuator_forces(self) -> NDArray[np.float64]:
        """Actuator forces (N, k) [N or N m] of the last physics step, columns as ``actuators``."""
        return self._actuator_force[self.actuators]

    # ---- commands and stepping --------------------------------------------------------------------------

    def set_controls(self, ctrl: NDArray[np.float64]) -> None:
        """Write actuator commands (N, k), columns as ``actuators``."""
        self._ctrl[self.actuators] = ctrl

    def forward(self) -> None:
        """Recompute kinematics and sensors for the current state (``mj_forward``)."""
        mujoco.mj_forward(self.model, self.data)

    def advance(self, nstep: int) -> None:
        """``nstep`` physics steps with the current controls, leaving kinematics and sensors current.

        Requires them current on entry (true after :meth:`forward` or a previous ``advance``).
        """
        m, d = self.model, self.data
        mujoco.mj_step2(m, d)
        if nstep > 1:
            mujoco.mj_step(m, d, nstep - 1)
        mujoco.mj_step1(m, d)

    @property
    def time(self) -> float:
        """Simulated time, in seconds."""
        return float(self.data.time)

    def warnings(self) -> dict[str, int]:
        """MuJoCo's warning counters that are non-zero, by name (``{}`` means a clean run)."""
        return {
            mujoco.mjtWarning(k).name: int(self.data.warning[k].number)
            for k in range(int(mujoco.mjtWarning.mjNWARNING))
            if self.data.warning[k].number
        }


@dataclass(frozen=True)
class Rates:
    """Physics, drive and lidar rates and what they mean in steps.

    Attributes
    ----------
    physics_hz, control_hz : float
        Physics and drive-loop rates, in Hz.
    ticks_per_step : int
        Drive ticks per control sample time ``dt``.
    physics_per_tick : int
        Physics steps per drive tick.
    """

    physics_hz: float
    control_hz: float
    ticks_per_step: int
    physics_per_tick: int

    @classmethod
    def of(cls, dt: float, physics_hz: float, control_hz: float) -> Rates:
        ticks, sub = dt * control_hz, physics_hz / control_hz
        for name, x in (("dt * control_rate_hz", ticks), ("physics_rate_hz / control_rate_hz", sub)):
            if round(x) < 1 or abs(x - round(x)) > 1e-9 * max(1.0, x):
                raise ValueError(f"{name} must be a positive integer, got {x:g}")
        return cls(float(physics_hz), float(control_hz), int(round(ticks)), int(round(sub)))


class MujocoPlant:
    """N robots under MuJoCo physics with the point plant's interface (module docstring).

    Parameters
    ----------
    r0, v0 : (N, 2) float, [m], [m/s]
        Initial control-point positions and velocities. A diffdrive robot with a non-zero ``v0`` starts
        heading along it (it cannot move sideways), otherwise at ``initial_heading``.
    dt : float
        Control sample time ΔT of ``step``, in seconds.
    process_accel_std : float
        σ of the acceleration disturbance η added to ``u`` on each axis (as in the point plant), in m/s².
    rng : numpy.random.Generator
        Used for all process noise of this plant.
    robot : str
        ``"diffdrive"`` or ``"omni"``.
    physics_rate_hz, control_rate_hz : float
        Physics and drive-loop rates, in Hz; ``dt * control_rate_hz`` and ``physics_rate_hz /
        control_rate_hz`` must be integers.
    initial_heading : float or (N,) float
        Initial heading, in radians.
    arena : str
        ``"floor"`` or ``"walled"``.
    ids : (N,) int, optional
        Agent ids (name prefixes ``agent<id>/``); 1..N when None.

    Attributes
    ----------
    r, v : (N, 2) float, [m], [m/s]
        True control-point positions and velocities (new arrays after every ``step``).
    physics : Physics
    rates : Rates
    geometry : DiffDriveGeometry or None
        What the diffdrive drive law uses (read from the model).
    drive : DiffDriveDrive or None
        The diffdrive drive loop; its ``speed_saturated_ticks`` and ``torque_saturated_ticks`` count the
        ticks at which a wheel limit cut the commanded motion.
    odometry : Odometry or None
        The diffdrive robots' dead reckoning from encoders and heading sensor, updated once per ``step``.
    force_saturated_ticks : (N,) int
        Drive ticks at which a robot's actuators were at their force limit (omni: the commanded planar
        force was scaled down to a push limit; diffdrive: a wheel speed setpoint was pulled back to what the
        servo's torque limit can reach).
    """

    kind = "mujoco"

    def __init__(
        self,
        r0: NDArray[np.float64],
        v0: NDArray[np.float64],
        dt: float,
        process_accel_std: float,
        rng: np.random.Generator,
        *,
        robot: str = "diffdrive",
        physics_rate_hz: float = 500.0,
        control_rate_hz: float = 50.0,
        initial_heading: float | NDArray[np.float64] = 0.0,
        arena: str = "floor",
        ids: NDArray[np.int64] | None = None,
    ) -> None:
        r0 = np.array(r0, dtype=np.float64)
        v0 = np.array(v0, dtype=np.float64)
        if r0.ndim != 2 or r0.shape[1] != 2 or v0.shape != r0.shape:
            raise ValueError(f"r0 and v0: expected (N, 2), got {r0.shape} and {v0.shape}")
        if dt <= 0 or process_accel_std < 0:
            raise ValueError(f"dt must be > 0 and process_accel_std >= 0, got {dt} and {process_accel_std}")
        n = r0.shape[0]
        self.dt = float(dt)
        self.rates = Rates.of(dt, physics_rate_hz, control_rate_hz)
        self.process_accel_std = float(process_accel_std)
        self._rng = rng
        ids = np.arange(1, n + 1) if ids is None else np.asarray(ids, dtype=np.int64)
        speed = np.hypot(v0[:, 0], v0[:, 1])
        heading = np.broadcast_to(np.asarray(initial_heading, dtype=np.float64), (n,)).copy()
        if robot == "diffdrive":
            moving = speed > 0
            heading[moving] = np.arctan2(v0[moving, 1], v0[moving, 0])

        spec = compose_scene(robot, r0, heading, ids, arena, physics_rate_hz)
        self.physics = Physics(spec.compile(), ids, robot)
        if n > 1:
            gap = np.linalg.norm(r0[:, None, :] - r0[None, :, :], axis=2) + np.diag(np.full(n, np.inf))
            i, j = np.unravel_index(np.argmin(gap), gap.shape)
            if gap[i, j] < 2.0 * self.physics.footprint_radius:
                raise ValueError(
                    f"robots {ids[i]} and {ids[j]} start {gap[i, j]:.3f} m apart: their bodies (reach "
                    f"{self.physics.footprint_radius:.3f} m from the control point) would overlap"
                )
        self.robot = robot
        self._start(v0, speed, heading)
        self.r = self.physics.control_points().copy()
        self.v = self.physics.control_point_velocities().copy()
        self.force_saturated_ticks = np.zeros(n, dtype=np.int64)
        self._ticks = 0

    @classmethod
    def from_config(
        cls,
        r0: NDArray[np.float64],
        v0: NDArray[np.float64],
        dt: float,
        process_accel_std: float,
        rng: np.random.Generator,
        config: Any,
        ids: NDArray[np.int64] | None = None,
    ) -> MujocoPlant:
        """The plant a scenario's ``[plant]`` section (``sim.scenario.PlantConfig``) describes."""
        return cls(
            r0,
            v0,
            dt,
            process_accel_std,
            rng,
            robot=config.robot,
            physics_rate_hz=config.physics_rate_hz,
            control_rate_hz=config.control_rate_hz,
            initial_heading=config.initial_heading,
            arena=config.arena,
            ids=ids,
        )

    def _start(self, v0: NDArray[np.float64], speed: NDArray[np.float64], heading: NDArray[np.float64]) -> None:
        p, m, d = self.physics, self.physics.model, self.physics.data
        n = p.n_robots
        if self.robot == "diffdrive":
            g = self.geometry = p.geometry
            free_dof = m.jnt_dofadr[m.body_jntadr[p.base_body]]  # (N,) first dof of each free joint
            d.qvel[free_dof[:, None] + np.arange(2)] = v0
            wheel_dof = m.jnt_dofadr[m.actuator_trnid[p.actuators, 0]]  # (N, 2)
            d.qvel[wheel_dof] = speed[:, None] / g.wheel_radius
            p.set_wheel_setpoints(np.repeat(speed[:, None] / g.wheel_radius, 2, axis=1))
            p.set_controls(np.zeros((n, 2)))
            self.drive: DiffDriveDrive | None = DiffDriveDrive(
                g, 1.0 / self.rates.control_hz, v0, torque_band=p.force_limit / p.servo_gain
            )
        else:
            self.geometry = None
            self.drive = None
            d.qvel[p._planar_dof] = p.planar_forces_to_joints(v0)  # the same rotation takes velocities
            self._omni_ctrl = np.zeros((n, 3))  # force_x, force_y [N]; yaw 0: the attachment heading
            p.set_controls(self._omni_ctrl)
        p.forward()
        if not np.any(speed > 0):
            # seat the wheels (free bodies start touching the floor, not pressed into it)
            p.advance(max(1, int(round(SETTLE_TIME * self.rates.physics_hz))))
            d.time = 0.0
        self.odometry = None
        if self.robot == "diffdrive":
            self.odometry = Odometry(p.axle_poses(), p.wheel_angles(), p.geometry)

    @property
    def n_robots(self) -> int:
        return self.physics.n_robots

    def step(self, u: NDArray[np.float64]) -> None:
        """Advance one sample time ``dt`` with commanded control-point accelerations ``u`` (N, 2) [m/s²]."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != self.r.shape:
            raise ValueError(f"u: expected {self.r.shape}, got {u.shape}")
        if self.process_accel_std > 0:
            u = u + self._rng.normal(0.0, self.process_accel_std, u.shape)
        p, sub = self.physics, self.rates.physics_per_tick
        for _ in range(self.rates.ticks_per_step):
            if self.drive is not None:
                p.set_controls(self.drive.tick(u, p.headings(), p.wheel_setpoints(), p.wheel_speeds()))
                # the drive pulls a setpoint back exactly when its servo would be at the torque limit
                self.force_saturated_ticks += self.drive.last_torque_limited
            else:
                # omni: F = m u plus what the planar joints' damping takes away, along the slide axes
                force = p.planar_forces_to_joints(p.mass[:, None] * u + p.planar_damping * p.planar_velocities())
                # beyond the push limits, scale the force (its direction is the command's)
                over = np.max(np.abs(force) / p.ctrl_limit[:, :2], axis=1)
                self.force_saturated_ticks += over > 1.0
                self._omni_ctrl[:, :2] = force / np.maximum(over, 1.0)[:, None]
                p.set_controls(self._omni_ctrl)
            p.advance(sub)
        self._ticks += self.rates.ticks_per_step
        if self.odometry is not None:
            # once per dt: the mid-heading chord errs by (Δθ)²/24 of the distance, 4e-4 at 1 rad/s
            self.odometry.update(p.wheel_angles(), p.headings())
        self.r = p.control_points().copy()
        self.v = p.control_point_velocities().copy()

    def stats(self) -> dict[str, Any]:
        """Saturation per robot and MuJoCo warnings, for the run's summary.

        Fractions are of drive ticks, lists in id order: ``force_saturation_fraction`` (a force or torque
        limit cut the commanded motion) and, for diffdrive, ``speed_saturation_fraction`` (the wheel speed
        limit did). ``mujoco_warnings``: non-zero warning counters by name.
        """
        ticks = max(self._ticks, 1)
        out: dict[str, Any] = {
            "robot": self.robot,
            "drive_ticks": self._ticks,
            "force_saturation_fraction": (self.force_saturated_ticks / ticks).tolist(),
            "mujoco_warnings": self.physics.warnings(),
        }
        if self.drive is not None:
            out["speed_saturation_fraction"] = (self.drive.speed_saturated_ticks / ticks).tolist()
        return out
