"""Named, vectorised accessors of a composed scene (dm_control's physics layer): no code indexes ``qpos``."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from estimator.diffdrive import DiffDriveGeometry
from sim.plants.mujoco import compiled
from sim.plants.mujoco.config import ROBOTS
from sim.plants.mujoco.scene import robot_prefix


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
        self._heading_left = self._heading_quat_t[[0, 1, 2, 3]].copy()  # rows w, x, y, z
        self._heading_right = self._heading_quat_t[[3, 2, 2, 3]].copy()  # rows z, y, y, z
        self._heading_kernel = None
        if compiled.ENABLED:
            from sim.plants.mujoco import drive_kernel

            self._heading_kernel = drive_kernel.heading_arguments
        self._gyro = sensor_columns(("gyro",))  # (N, 3) body frame
        self._gyro_z = self._gyro[:, 2].copy()  # (N,) the yaw rates' columns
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
        # atan2(2 (w z + x y), 1 - 2 (y y + z z)); the arguments compiled (the same bits, drive_kernel.py)
        sd = self._sensordata
        if self._heading_kernel is not None:
            y, x = np.empty(self.n_robots), np.empty(self.n_robots)
            self._heading_kernel(sd, self._heading_left, self._heading_right, y, x)
            return np.arctan2(y, x)
        wz_xy_yy_zz = sd[self._heading_left] * sd[self._heading_right]  # (4, N), the products in one call
        twice = 2.0 * (wz_xy_yy_zz[0::2] + wz_xy_yy_zz[1::2])  # (2, N): 2 (w z + x y), 2 (y y + z z)
        return np.arctan2(twice[0], 1.0 - twice[1])

    def poses_of(self, data: mujoco.MjData) -> NDArray[np.float64]:
        """(N, 3) control point (x, y) [m] and heading [rad] in another ``MjData`` of this model (a camera's
        replay), after ``mj_forward`` on it."""
        sensordata = data.sensordata
        w, x, y, z = sensordata[self._heading_quat_t]
        heading = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return np.column_stack([sensordata[self._cp_pos[:, :2]], heading])

    def yaw_rates(self) -> NDArray[np.float64]:
        """Body-frame z angular velocity from each gyro (N,) [rad/s]."""
        return self._sensordata[self._gyro_z]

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

    def drive_layout(self) -> tuple[NDArray[Any], ...]:
        """Where a compiled drive tick reads and writes (``drive_kernel.physics_tick``): sensordata, the
        heading quaternions' (4, N) columns as ``headings`` multiplies them and the gyros' yaw-rate (N,)
        columns (``yaw_rates``), the activations and the wheel setpoints' (N, 2) columns, the wheel speeds'
        sensordata columns, the controls and the wheel actuators' (N, 2) columns; diffdrive only."""
        return (self._sensordata, self._heading_left, self._heading_right, self._gyro_z, self._act,
                self._wheel_setpoint, self._wheel_speed, self._ctrl, self.actuators)  # fmt: skip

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
