"""The one seam from a scenario to the components of a run: formation, plan, plant, sensors, estimator.

Nothing else reads a :class:`~sim.scenario.config.Scenario` to build a component: the plant, the sensors
and the estimators take explicit arguments (or, for the MuJoCo plant, its typed ``PlantConfig``), and this
module is where the scenario's values, with the run's overrides applied, become those arguments. The pure
packages' errors (``FormationError``, ``PlanningError``) become :class:`ScenarioError` here, naming the
file and key.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.formation import Formation, FormationError
from control.planning import LeaderPlan, PlanningError, make_plan
from estimator.base import Estimator
from estimator.double_integrator import CooperativeEKF
from estimator.split_ci import KINDS as SPLIT_CI_KINDS
from estimator.split_ci import SplitCIFollowers
from estimator.truth import TruthEstimator
from sim.plants.point import PointPlant
from sim.plants.protocol import Plant
from sim.scenario.config import BROADCAST_KINDS, PERIOD_RTOL, RENDER_RATE_HZ, RENDER_SIZE, Scenario, ScenarioError
from sim.sensors.gps import LeaderGps
from sim.sensors.range_azimuth import RangeAzimuthSensor
from sim.sensors.suite import FullStateSensor, Sensors, SensorSuite


def make_plant(
    scenario: Scenario,
    formation: Formation,
    noise_on: bool,
    r0: NDArray[np.float64],
    v0: NDArray[np.float64],
    rng: np.random.Generator,
) -> Plant:
    """The scenario's plant with agents at ``r0`` (N, 2) [m] moving at ``v0`` (N, 2) [m/s]."""
    sigma = scenario.noise.process_accel_std if noise_on else 0.0
    if scenario.plant.kind == "mujoco":
        try:
            from sim.plants.mujoco.plant import MujocoPlant  # imports mujoco: only when asked for
        except RuntimeError as err:  # mujoco refuses an unknown MUJOCO_GL when it is imported
            if "MUJOCO_GL" not in str(err):
                raise
            raise ScenarioError(
                f"environment variable MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: MuJoCo refuses it; "
                "expected egl, osmesa, glfw or disable (or unset it: cdcl then uses egl)"
            ) from None
        from sim.core.colors import role_rgba

        leader = np.isin(np.arange(formation.n_agents), formation.leader_index)
        try:
            return MujocoPlant(
                r0, v0, scenario.time.dt, sigma, rng, scenario.plant, formation.ids, rgba=role_rgba(leader)
            )
        except ValueError as err:  # overlapping robots
            raise ScenarioError(f"{scenario.source}: plant: {err}") from None
    return PointPlant(r0, v0, scenario.time.dt, sigma, rng)


def make_sensors(setup: Setup, scenario: Scenario, noise_on: bool, plant: Plant, rng: np.random.Generator) -> Sensors:
    """The sensor suite of the scenario's plant and estimator: full state, range/azimuth or lidar.

    ``noise_on`` False makes every simulated sensor exact (the filters keep the scenario's noise model).
    """
    if scenario.estimator.kind == "truth":
        return FullStateSensor()
    noise, formation = scenario.noise, setup.formation
    on = noise_on
    pairs = localization_pairs(setup)
    gps = LeaderGps(formation.leader_index, gps_std=noise.gps_std if on else 0.0, rng=rng)
    if scenario.plant.kind == "mujoco":
        from sim.plants.mujoco.plant import MujocoPlant
        from sim.sensors.encoders import WheelEncoders
        from sim.sensors.lidar import LidarSensor  # imports mujoco: only when the MuJoCo plant runs

        if not isinstance(plant, MujocoPlant):
            raise TypeError(f"the lidar casts rays in a MuJoCo plant, got {type(plant).__name__}")
        p = scenario.plant
        unicycle = scenario.estimator.motion_model == "unicycle"
        lidar = LidarSensor(
            plant.physics, pairs,
            range_std=noise.range_std if on else 0.0, azimuth_std=noise.azimuth_std if on else 0.0, rng=rng,
            rays=p.lidar_rays, max_range=p.lidar_max_range, min_hits=p.lidar_min_hits,
            all_detections=p.all_detections, compass_std=p.compass_std if on else 0.0,
            frame="body" if unicycle else "world",
        )  # fmt: skip
        period = int(round(1.0 / (p.lidar_rate_hz * scenario.time.dt)))
        encoders = WheelEncoders(plant.physics) if unicycle else None
        return SensorSuite(gps, lidar, period, encoders)
    sensor = scenario.sensor
    relative = RangeAzimuthSensor(
        pairs,
        range_std=noise.range_std if on else 0.0,
        azimuth_std=noise.azimuth_std if on else 0.0,
        rng=rng,
        max_range=sensor.max_range,
        occlusion_radius=scenario.safety.epsilon if sensor.occlusion else None,
        outlier_fraction=sensor.outlier_fraction,
        outlier_range=sensor.outlier_range_m,
        outlier_start_step=int(np.ceil(sensor.outlier_start_s / scenario.time.dt - 1e-9)),
    )
    return SensorSuite(gps, relative, int(round(noise.measurement_period / scenario.time.dt)), None)


def make_estimator(setup: Setup, scenario: Scenario, plant: Plant) -> Estimator:
    """The scenario's estimator. The filters always model the scenario's noise (``[noise]``).

    ``--noise off`` with a filter is therefore a noise-free world seen by a filter that does not know it; the
    initial estimation error is drawn either way.
    """
    est, noise, formation = scenario.estimator, scenario.noise, setup.formation
    if est.kind == "truth":
        return TruthEstimator()
    pairs = localization_pairs(setup)
    measures = {int(o): [int(t) for t in pairs[pairs[:, 0] == o, 1]] for o in np.unique(pairs[:, 0])}
    gate = est.gate_probability if est.gating else None
    if est.motion_model == "unicycle":  # the schema allows it only on the MuJoCo diffdrive plant
        from estimator.unicycle_followers import UnicycleEstimation
        from sim.plants.mujoco.plant import MujocoPlant

        if not isinstance(plant, MujocoPlant) or plant.robot != "diffdrive":
            raise TypeError("the unicycle model needs the geometry of MuJoCo diffdrive robots")

        return UnicycleEstimation(
            est.kind, plant.physics.geometry, formation.leader_index, formation.follower_index,
            range_std=noise.range_std, azimuth_std=noise.azimuth_std, gps_std=noise.gps_std,
            process_accel_std=noise.process_accel_std, initial_position_std=est.initial_position_std,
            initial_velocity_std=est.initial_velocity_std, initial_heading_std=est.initial_heading_std,
            gate_probability=gate, measures=measures,
        )  # fmt: skip
    compass = scenario.plant.compass_std if scenario.plant.kind == "mujoco" else 0.0
    if est.kind in SPLIT_CI_KINDS:  # one filter per follower, fused with its neighbours' broadcasts
        return SplitCIFollowers(
            est.kind, n_agents=formation.n_agents, leader_index=formation.leader_index,
            follower_index=formation.follower_index, dt=scenario.time.dt, process_accel_std=noise.process_accel_std,
            range_std=noise.range_std, azimuth_std=noise.azimuth_std, gps_std=noise.gps_std, compass_std=compass,
            initial_position_std=est.initial_position_std, initial_velocity_std=est.initial_velocity_std,
            gate_probability=gate, **broadcast_options(scenario),
        )  # fmt: skip
    return CooperativeEKF(
        est.kind,
        n_agents=formation.n_agents,
        leader_index=formation.leader_index,
        follower_index=formation.follower_index,
        dt=scenario.time.dt,
        process_accel_std=noise.process_accel_std,
        range_std=noise.range_std,
        azimuth_std=noise.azimuth_std,
        gps_std=noise.gps_std,
        # the world-frame azimuth of the MuJoCo lidar carries its observer's compass error (sim/sensors/lidar.py)
        compass_std=compass,
        initial_position_std=est.initial_position_std,
        initial_velocity_std=est.initial_velocity_std,
        gate_probability=gate,
        measures=measures,
    )


# A copy of a broadcast older than this many steps beyond the delay is discarded (counted, ``broadcast.expired``)
# only after that many losses in a row, which happens with probability below this:
BROADCAST_EXPIRY_PROBABILITY = 1e-6


def broadcast_options(scenario: Scenario) -> dict[str, Any]:
    """``SplitCIFollowers``' arguments for ``[faults] broadcast_*``: how many past broadcasts to keep (the
    delay, plus the losses in a row that are more likely than :data:`BROADCAST_EXPIRY_PROBABILITY`) and the
    bound on command changes; ``{}`` without broadcast faults (today's filter, bit for bit)."""
    f, dt = scenario.faults, scenario.time.dt
    if not (f.broadcast_loss_probability or f.broadcast_delay_s or f.communication_range_m):
        return {}
    from sim.faults.channels import steps_of

    p = f.broadcast_loss_probability
    losses = int(np.ceil(np.log(BROADCAST_EXPIRY_PROBABILITY) / np.log(p))) if p > 0 else 0
    run_steps = int(round((scenario.time.travel_time + scenario.time.settle_time) / dt)) + 1
    return {  # no copy can be older than the run
        "broadcast_horizon_steps": min(steps_of(f.broadcast_delay_s, dt) + losses + 1, run_steps),
        "broadcast_input_change_std": f.broadcast_input_change_std,
    }


@dataclass(frozen=True)
class Components:
    """What one run is made of.

    Attributes
    ----------
    scenario : Scenario
        The scenario with the run's overrides applied (:func:`run_scenario`).
    plant : Plant
    estimator : Estimator
    sensors : Sensors
    """

    scenario: Scenario
    plant: Plant
    estimator: Estimator
    sensors: Sensors
    film: Any = None  # sim.plants.mujoco.camera.Film when the run renders
    failures: Any = None  # sim.faults.schedule.FailureSchedule when [faults] fails an agent


def make_film(setup: Setup, scenario: Scenario, options: RunOptions, plant: Plant) -> Any:
    """The cameras of a ``--render`` run (a GL context is made here, before the loop), or None."""
    render = options.render
    if render is None:
        return None
    if scenario.plant.kind != "mujoco":
        raise ScenarioError(
            f"{scenario.source}: --render needs the MuJoCo plant (--plant mujoco), not {scenario.plant.kind!r}"
        )
    formation, dt = setup.formation, scenario.time.dt
    if not 0 < render.rate_hz <= 1.0 / dt * (1 + PERIOD_RTOL):
        raise ScenarioError(
            f"--render-rate: expected a rate in (0, {1.0 / dt:g}] Hz (at most a frame per step), got {render.rate_hz:g}"
        )
    ids = [int(i) for i in formation.ids]
    first_follower = int(formation.ids[formation.follower_index[0]])
    follow = first_follower if render.follow_id is None else int(render.follow_id)
    if follow not in ids:
        listed = ", ".join(map(str, ids))
        raise ScenarioError(f"--render-follow: expected an agent id of the scenario ({listed}), got {follow}")
    from sim.plants.mujoco.camera import Film  # imports mujoco's renderer: only when asked for

    stride = max(1, int(round(1.0 / (render.rate_hz * dt))))
    return Film(
        plant.physics, render.width, render.height, stride, formation.leader_index, ids.index(follow), follow,
        render.cameras, render.encoding, render.shadows,
    )  # fmt: skip


def make_components(
    setup: Setup,
    options: RunOptions,
    r0: NDArray[np.float64],
    v0: NDArray[np.float64],
    rng_plant: np.random.Generator,
    rng_sensors: np.random.Generator,
) -> Components:
    """Plant (agents at ``r0``, ``v0`` (N, 2)), estimator and sensors of one run of ``setup`` with ``options``.

    Raises
    ------
    ScenarioError
        When an override of ``options`` breaks a rule of the schema, or the robots would overlap.
    """
    scenario = run_scenario(setup.scenario, options)
    plant = make_plant(scenario, setup.formation, options.noise, r0, v0, rng_plant)
    estimator = make_estimator(setup, scenario, plant)
    sensors = make_sensors(setup, scenario, options.noise, plant, rng_sensors)
    failures = None
    if scenario.faults.active:  # nothing below runs without [faults]: such runs keep their bits
        estimator, failures = add_faults(setup, scenario, plant, estimator, sensors, rng_sensors, options.noise)
    film = make_film(setup, scenario, options, plant)
    return Components(scenario, plant, estimator, sensors, film, failures)


def add_faults(
    setup: Setup,
    scenario: Scenario,
    plant: Plant,
    estimator: Estimator,
    sensors: Sensors,
    rng: np.random.Generator,
    noise_on: bool,
) -> tuple[Estimator, Any]:
    """Put the ``[faults]`` channel between sensors and estimator, wrap the estimator to re-run late
    measurements, and make the failure schedule (None without failures); ``noise_on``: whether the sensors
    are noisy (a frozen sensor is named by its repeated readings only then)."""
    from sim.faults.channels import FaultChannel
    from sim.faults.schedule import FailureSchedule

    faults, formation, dt = scenario.faults, setup.formation, scenario.time.dt
    if isinstance(sensors, SensorSuite):
        sensors.faults = FaultChannel(
            faults, n_agents=formation.n_agents, leader_index=formation.leader_index, ids=formation.ids,
            pairs=localization_pairs(setup), dt=dt, rng=rng.spawn(1)[0],
            broadcasts=scenario.estimator.kind in BROADCAST_KINDS,
        )  # fmt: skip
        if faults.latency_s[1] > 0:
            from estimator.replay import LateMeasurementBuffer, horizon_for_latency

            estimator = LateMeasurementBuffer(estimator, horizon_for_latency(faults.latency_s[1], dt))
    if not faults.failures:
        return estimator, None
    detector = None
    if hasattr(estimator, "innovations"):  # the double-integrator filters; truth and the unicycle ones have none
        from estimator.fault_detection import NisDetector

        detector = NisDetector(formation.n_agents, exempt=formation.leader_index)  # leaders: GPS anchors
    repeats = None
    if noise_on and isinstance(sensors, SensorSuite):
        from estimator.fault_detection import RepeatDetector

        repeats = RepeatDetector(formation.n_agents)
    schedule = FailureSchedule(
        faults, agents=scenario.agents, formation=formation, kind=scenario.estimator.kind, dt=dt, plant=plant,
        sensors=sensors, detector=detector, repeats=repeats, source=scenario.source,
    )  # fmt: skip
    return estimator, schedule
