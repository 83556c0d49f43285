"""The followers' unicycle filter for differential-drive robots: wheel encoders, body-frame lidar, leaders' GPS.

:class:`UnicycleEstimation` wraps :class:`estimator.unicycle.ekf.UnicycleCL` in the episode loop's
:class:`estimator.base.Estimator` interface (``estimator.motion_model = "unicycle"``, on the MuJoCo
diffdrive plant). It sees only what its sensors deliver: the encoder readings (``EncoderReading``, in
``InitialState`` and in every ``Motion``), the lidar's range/bearing batches and the leaders' GPS fixes.

**State: the control point's pose.** Each follower's state is ``[p, θ]`` with ``p`` its control point (the
site ``b`` ahead of the wheel axle, models/diffdrive/README.md), not the axle centre ``c = p - b e1(θ)``.
The lidar sits on the control point and fits the target's chassis circle, which is centred on the target's
control point, so a measurement is exactly ``h = [|p_t - p_o|, atan2(p_t - p_o) - θ_o]`` (the unicycle
filter's range/bearing model, no offset in it), and the consensus law needs ``p`` itself: the position and
its 2x2 covariance are read off the state with no transformation. The offset enters once, in the motion:
the axle centre moves on an arc, and the control point's increment in the robot's frame at the start of the
step is ``Δp = Δc + b [cos Δθ - 1, sin Δθ]`` (:func:`control_point_increments`).

**Odometry.** Encoders only: ``Δs = R_w (Δφ_L + Δφ_R) / 2`` and ``Δθ = R_w (Δφ_R - Δφ_L) / L`` over each
control step, from the encoder readings the loop passes to ``predict``. The heading sensor is not used: the heading is
estimated from the lidar bearings (which is why the lidar reports body-frame bearings). The commanded
accelerations ``u`` drive only the leaders' own GPS filters.

**Odometry noise** (:data:`ODOMETRY_VAR_RATES`): the encoders are exact, so what the model misses is how the
soft wheel contacts move relative to the rolling-without-slip kinematics: longitudinal creep, sideways
scrub of the sphere wheels and caster while turning, and the 0.2 mm contact penetration that shortens the
rolling radius. Measured on the model itself: in the first 15 s of ``paper10_mujoco`` (T = 30 s), the
per-step (0.1 s) difference between the encoder increment and the true axle increment has rms 0.18 mm
forward, 1.1 mm sideways and 0.9 mrad in heading (99th percentiles 0.7 mm, 3.0 mm, 2.7 mrad). The filter
takes white noise of about twice those rms values per 0.1 s, as variance rates ``σ² / 0.1 s``; the sideways
term is what a unicycle model cannot have, added as noise in the robot's lateral direction.

**Leaders** are not in the state: their GPS fixes are anchors (the filter's landmarks, refreshed every step,
with covariance ``gps_std² I``), as in the double-integrator filters; ``estimate()`` reports them as each
leader's own filter of its fixes and commanded accelerations (:class:`estimator.leaders.LeaderTracker`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimator.base import Estimate, InitialState, Motion
from estimator.diffdrive import DiffDriveGeometry, body_rates, lookahead_velocity
from estimator.leaders import LeaderTracker
from estimator.measurements import EncoderReading, Measurements
from estimator.noise import NoiseModel
from estimator.split_ci_common import KINDS as SPLIT_CI_KINDS
from estimator.unicycle.ekf import UnicycleCL
from estimator.unicycle.split_ci import SplitCIUnicycle

ODOMETRY_CALIBRATION_STEP = 0.1  # [s] the step over which the rms values of the module docstring were measured
# [m²/s, m²/s, rad²/s] forward, lateral, heading: (0.5 mm, 2 mm, 2 mrad)² per 0.1 s (module docstring)
ODOMETRY_VAR_RATES = np.array([0.5e-3, 2.0e-3, 2.0e-3]) ** 2 / ODOMETRY_CALIBRATION_STEP


def control_point_increments(
    wheel_steps: NDArray[np.float64], geometry: DiffDriveGeometry, dt: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Control-point pose increments of diffdrive robots from their encoder increments over one step.

    Parameters
    ----------
    wheel_steps : (N, 2) float, [rad]
        Encoder angle increments (left, right) over the step.
    geometry : DiffDriveGeometry
    dt : float
        Length of the step, in seconds (scales the noise).

    Returns
    -------
    delta : (N, 3) float, [m, m, rad]
        ``[Δx, Δy, Δθ]`` of the control point in the robot's frame at the start of the step (x forward).
    cov : (N, 3, 3) float
        Its covariance: :data:`ODOMETRY_VAR_RATES` ``* dt`` on the axle centre's forward, lateral and heading
        increments, carried to the control point by ``J = ∂Δp/∂Δc``.
    """
    w = np.asarray(wheel_steps, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 2:
        raise ValueError(f"wheel_steps: expected (N, 2), got {w.shape}")
    ds, dth = body_rates(w, geometry)  # the same formula turns angle increments into (Δs, Δθ)
    chord = ds * np.sinc(0.5 * dth / np.pi)  # exact arc at constant (v, ω); np.sinc(x) = sin(πx)/(πx)
    b = geometry.lookahead
    c, s = np.cos(dth), np.sin(dth)
    delta = np.column_stack([chord * np.cos(0.5 * dth) + b * (c - 1.0), chord * np.sin(0.5 * dth) + b * s, dth])
    J = np.broadcast_to(np.eye(3), (w.shape[0], 3, 3)).copy()
    J[:, 0, 2], J[:, 1, 2] = -b * s, b * c
    cov = (J * (ODOMETRY_VAR_RATES * dt)[None, None, :]) @ np.swapaxes(J, 1, 2)
    return delta, cov


class UnicycleEstimation:
    """The followers' control-point poses from wheel encoders and body-frame lidar (module docstring).

    Parameters
    ----------
    kind : {"joint", "decentralized", "ci", "joint_sparse", "naive"}
        The :class:`~estimator.unicycle.ekf.UnicycleCL` kind, or a per-robot one of
        :class:`~estimator.unicycle.split_ci.SplitCIUnicycle` (``decentralized``, ``ci``).
    geometry : DiffDriveGeometry
        Wheel radius, track and look-ahead b of the robots (read from their model by the plant).
    leader_index, follower_index : sequence of int
        Rows of the leaders (in ``Measurements.gps_r`` order) and of the followers.
    noise : NoiseModel
        What the filter assumes (SI units); it reads:

        - ``range_std``, ``azimuth_std``: lidar noise σ_ρ [m] and body-frame bearing noise σ_β [rad].
        - ``gps_std``: σ of the leaders' GPS on each axis [m] (0: exact anchors).
        - ``process_accel_std``: σ of the acceleration disturbance on each axis [m/s²], in the leaders' own
          filters.
        - ``initial_velocity_std``: σ of the leaders' initial velocity estimate [m/s].
        - ``initial_position_std``: σ of each follower's initial control-point position on each axis [m].
        - ``initial_heading_std``: σ of each follower's initial heading [rad].
        - ``gate_probability``: chi-square(2) NIS gate of each measurement, in (0, 1); None disables it.

        ``compass_std`` is unused (the bearings are body-frame; the heading is a state).
    measures : mapping of int to sequence of int, optional
        Localization graph by rows (observer -> targets); for ``joint_sparse``, the follower pairs in it keep
        their cross-covariances.

    Attributes
    ----------
    filter : UnicycleCL
        Over the followers, in ``follower_index`` order; landmarks are the leaders.
    used, gated : int
        Measurements folded in and rejected by the gate.
    """

    def __init__(
        self,
        kind: str,
        geometry: DiffDriveGeometry,
        leader_index: Sequence[int],
        follower_index: Sequence[int],
        *,
        noise: NoiseModel,
        measures: Mapping[int, Sequence[int]] | None = None,
    ) -> None:
        if kind not in ("joint", *SPLIT_CI_KINDS, "joint_sparse", "naive"):
            raise ValueError(f"kind: expected joint, decentralized, ci, joint_sparse or naive, got {kind!r}")
        range_std, azimuth_std, gps_std = noise.range_std, noise.azimuth_std, noise.gps_std
        initial_position_std, initial_heading_std = noise.initial_position_std, noise.initial_heading_std
        gate_probability = noise.gate_probability
        if min(range_std, azimuth_std, gps_std) < 0 or min(initial_position_std, initial_heading_std) <= 0:
            raise ValueError("noise standard deviations must be >= 0 and initial ones > 0")
        self.name = kind
        self.geometry = geometry
        self.leader_index = np.asarray(leader_index, dtype=np.int64)
        self.follower_index = np.asarray(follower_index, dtype=np.int64)
        self.n_agents = self.leader_index.size + self.follower_index.size
        nf = self.follower_index.size
        # subject of each agent row in the filter: followers 0..nf-1, leaders nf.. (landmarks)
        self._subject = np.empty(self.n_agents, dtype=np.int64)
        self._subject[self.follower_index] = np.arange(nf)
        self._subject[self.leader_index] = nf + np.arange(self.leader_index.size)
        neighbors = {}
        for o, targets in (measures or {}).items():
            kept = [int(self._subject[t]) for t in targets if t in set(self.follower_index.tolist())]
            if o in set(self.follower_index.tolist()) and kept:
                neighbors[int(self._subject[o])] = kept
        self.gps_std = float(gps_std)
        self._gps_cov = np.broadcast_to(self.gps_std**2 * np.eye(2), (self.leader_index.size, 2, 2)).copy()
        landmarks = np.zeros((self.leader_index.size, 2))
        if kind in SPLIT_CI_KINDS:
            self.filter: UnicycleCL | SplitCIUnicycle = SplitCIUnicycle(
                kind, n_robots=nf, landmarks=landmarks, landmark_cov=self._gps_cov, gate_probability=gate_probability
            )
        else:
            self.filter = UnicycleCL(
                kind,
                n_robots=nf,
                landmarks=landmarks,
                landmark_cov=self._gps_cov,
                gate_probability=gate_probability,
                neighbors=neighbors if kind == "joint_sparse" else None,
            )
        self.leaders = LeaderTracker(
            self.leader_index.size,
            process_accel_std=noise.process_accel_std,
            gps_std=self.gps_std,
            initial_position_std=initial_position_std,
            initial_velocity_std=noise.initial_velocity_std,
        )
        self.R = np.diag([range_std**2, azimuth_std**2])
        self.P0 = np.diag([initial_position_std**2, initial_position_std**2, initial_heading_std**2])
        self._encoders: EncoderReading | None = None

    @property
    def used(self) -> int:
        return self.filter.used

    @property
    def gated(self) -> int:
        return self.filter.gated

    def reset(self, initial: InitialState, rng: np.random.Generator) -> None:
        """Draw each follower's initial pose from N(surveyed pose, P0).

        ``initial.r`` (N, 2) [m] and ``initial.heading`` (N,) [rad] are the surveyed start; ``initial.v``
        (N, 2) [m/s] starts the leaders' own filters (the followers' velocity is not a state: it comes from
        the encoders); ``initial.encoders`` is the encoders' first reading.
        """
        if initial.heading is None or initial.encoders is None:
            raise ValueError("the unicycle estimator needs initial headings and wheel encoder readings")
        F = self.follower_index
        truth = np.column_stack([np.asarray(initial.r, dtype=np.float64)[F], initial.heading[F]])
        x0 = truth + rng.multivariate_normal(np.zeros(3), self.P0, size=F.size)
        self.filter.reset(x0, self.P0)
        self._encoders = initial.encoders
        L = self.leader_index
        self.leaders.reset(np.asarray(initial.r)[L], np.asarray(initial.v)[L], rng)

    def update(self, measurements: Measurements) -> None:
        """Anchor on the leaders' GPS and fold in the lidar's range/body-frame bearings of this step."""
        if self._encoders is None:
            raise RuntimeError("reset() the estimator before using it")
        gps_r = np.asarray(measurements.gps_r, dtype=np.float64).copy()
        self.leaders.update(gps_r)
        self.filter.landmarks = gps_r  # the anchors move: UnicycleCL reads its landmarks at each update
        rel = measurements.relative
        if rel is None or len(rel) == 0:
            return
        obs = np.asarray(rel.observer, dtype=np.int64)
        # leaders localise by GPS: what their lidars see (plant.all_detections) enters no filter here
        keep = ~np.isin(obs, self.leader_index)
        if not keep.any():
            return
        tgt, z = np.asarray(rel.target, dtype=np.int64)[keep], np.asarray(rel.z)[keep]
        self.filter.update(self._subject[obs[keep]], self._subject[tgt], z, self.R)

    def estimate(self) -> Estimate:
        """Control points, their velocities from the encoder speeds and the estimated headings, 2x2 covariances,
        and the followers' estimated headings (what their drives steer with).

        Followers: ``ṗ = v e1(θ̂) + b ω e2(θ̂)`` with ``(v, ω)`` from the last encoder rates. Leaders: their
        own filters of their GPS fixes (``estimator/leaders.py``).
        """
        if self._encoders is None:
            raise RuntimeError("reset() the estimator before using it")
        N, F = self.n_agents, self.follower_index
        poses = self.filter.poses
        v, omega = body_rates(self._encoders.rates[F], self.geometry)
        r, vel, P = np.empty((N, 2)), np.empty((N, 2)), np.empty((N, 2, 2))
        r[F] = poses[:, :2]
        vel[F] = lookahead_velocity(poses[:, 2], v, omega, self.geometry.lookahead)
        P[F] = self.filter.position_covariances()
        r[self.leader_index], vel[self.leader_index] = self.leaders.r, self.leaders.v
        P[self.leader_index] = self.leaders.position_covariances()
        heading = np.full(N, np.nan)  # the leaders keep none: their drives steer with the compass
        heading[F] = poses[:, 2]
        return Estimate(r, vel, P, heading)

    def pose_covariances(self) -> NDArray[np.float64]:
        """Marginal pose covariance (n_followers, 3, 3) of each follower, in ``follower_index`` order."""
        return self.filter.pose_covariances()

    def predict(self, motion: Motion) -> None:
        """Compound every follower's pose with its encoder increment since the last reading.

        Parameters
        ----------
        motion : Motion
            ``encoders``: the reading at the end of the step (required); ``dt``: the sample time in seconds
            (scales the odometry noise); ``u`` is not used (the encoders say what the wheels did).
        """
        if self._encoders is None:
            raise RuntimeError("reset() the estimator before using it")
        if motion.encoders is None:
            raise ValueError("the unicycle estimator predicts from wheel encoders: Motion.encoders is None")
        steps = motion.encoders.angles - self._encoders.angles
        self._encoders = motion.encoders
        delta, cov = control_point_increments(steps[self.follower_index], self.geometry, motion.dt)
        self.filter.predict_increment(delta, cov)
        self.leaders.predict(np.asarray(motion.u, dtype=np.float64)[self.leader_index], motion.dt)

    def stats(self) -> dict[str, Any]:
        """Measurements used and gated (the observer check of the double-integrator filters is not kept)."""
        return {
            "measurements": {"used": int(self.used), "gated": int(self.gated), "indefinite": 0},
            "sigma_max_obs": {"mean": None, "max": None},
        }
