"""One episode: plan, plant, sensors, estimator and control laws composed in the loop of DESIGN.md section 2.

``Setup`` holds what does not change between runs of a scenario (the formation and the solved leader
plan, which time scaling reuses for any travel time); ``run_episode`` simulates one run from a seed.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.formation import Formation, FormationError
from control.laws import follower_control, leader_control
from control.planning import LeaderPlan, PlanningError, make_plan
from control.safety import SafetyReport, monitor
from estimator.base import Estimate, Estimator, FullState
from estimator.filters import make_filter
from estimator.truth import TruthEstimator
from sim.plants import PointPlant
from sim.scenario import Scenario, ScenarioError
from sim.sensors import RangeAzimuthSensor

PLANTS = ("point", "mujoco")
ESTIMATORS = ("joint", "decentralized", "naive", "truth")


def build_formation(scenario: Scenario) -> Formation:
    """The scenario's formation; a violated assumption becomes a ScenarioError naming file and key."""
    try:
        return Formation(
            ids=scenario.ids,
            reference=scenario.positions,
            leader_ids=tuple(int(i) for i in scenario.leader_ids),
            in_neighbors={a.id: a.in_neighbors for a in scenario.agents if a.role == "follower"},
        )
    except FormationError as err:
        agent = next((a for a in scenario.agents if a.id == err.agent_id), None)
        key = "agents" if agent is None else f"agents[{agent.index}]"
        if err.field and agent is not None:
            key += f".{err.field}"
        raise ScenarioError(f"{scenario.source}: {key}: {err}") from None


@dataclass(frozen=True)
class Setup:
    """A scenario made ready to run: its formation and leader plan.

    Attributes
    ----------
    scenario : Scenario
    formation : Formation
    plan : LeaderPlan
        The leaders' plan at the scenario's travel time; ``plan_for(T)`` rescales it.
    """

    scenario: Scenario
    formation: Formation
    plan: LeaderPlan

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> Setup:
        formation = build_formation(scenario)
        start = formation.reference[formation.leader_index]
        try:
            plan = make_plan(
                scenario.leaders.trajectory,
                start,
                scenario.leaders.final_positions,
                scenario.time.travel_time,
            )
        except PlanningError as err:
            raise ScenarioError(f"{scenario.source}: leaders: {err}") from None
        return cls(scenario, formation, plan)

    def plan_for(self, travel_time: float | None) -> LeaderPlan:
        """The plan time-scaled to ``travel_time`` [s] (the scenario's when None); no re-solve."""
        if travel_time is None or travel_time == self.plan.travel_time:
            return self.plan
        if not travel_time > 0:
            raise ValueError(f"travel time must be > 0, got {travel_time}")
        return self.plan.with_travel_time(float(travel_time))


@dataclass(frozen=True)
class RunOptions:
    """Choices of one run, overriding the scenario's where given.

    Attributes
    ----------
    seed : int or numpy.random.SeedSequence
        Root of all randomness of the run (plant, sensors and estimator each get a child stream).
    plant, estimator : str or None
        Plant kind and estimator kind; None takes the scenario's.
    noise : bool
        False switches off process and measurement noise (the paper's noise-free case).
    travel_time : float or None
        Travel time T in seconds; None takes the scenario's.
    feedforward : bool
        Add the plan's acceleration to the leaders' law (the paper has none).
    record_lidar : bool
        Keep every lidar scan's world-frame hit points (MuJoCo plant), for the recording.
    duration : float or None
        Stop after this simulated time [s] instead of at ``travel_time + settle_time`` (short episodes).
    """

    seed: int | np.random.SeedSequence = 0
    plant: str | None = None
    estimator: str | None = None
    noise: bool = True
    travel_time: float | None = None
    feedforward: bool = False
    record_lidar: bool = False
    duration: float | None = None

    def resolved(self, scenario: Scenario) -> RunOptions:
        return dataclasses.replace(
            self,
            plant=self.plant or scenario.plant.kind,
            estimator=self.estimator or scenario.estimator.kind,
            travel_time=self.travel_time or scenario.time.travel_time,
        )


@dataclass(frozen=True)
class EpisodeResult:
    """Everything one run produced; arrays are step-major, rows in id order.

    Attributes
    ----------
    t : (K,) float, [s]
    r, v : (K, N, 2) float, [m], [m/s]
        True states.
    r_hat, v_hat : (K, N, 2) float, [m], [m/s]
        Posterior estimates used by the control laws.
    P : (K, N, 2, 2) float, [m^2]
        Position covariance (NaN where not estimated).
    r_ht, v_ht : (K, N, 2) float, [m], [m/s]
        Desired states of the homogeneous transformation.
    u : (K, N, 2) float, [m/s^2]
        Commanded accelerations.
    safety : SafetyReport
    wall_time_s : float
        Wall time of the loop (set-up excluded), in seconds.
    estimator_stats : dict
        Whatever the estimator reports (gated measurements, ...); empty for ``truth``.
    plant_stats : dict
        What the plant and its sensors report (actuator saturation, lidar pairs missed, MuJoCo warnings);
        empty for the ideal plant.
    lidar_hits : (K, N, R, 2) float32 or None, [m]
        World-frame lidar hit points when ``options.record_lidar`` and the sensor scans (NaN where a ray
        hit nothing or no scan was taken at that step).
    """

    options: RunOptions
    t: NDArray[np.float64]
    r: NDArray[np.float64]
    v: NDArray[np.float64]
    r_hat: NDArray[np.float64]
    v_hat: NDArray[np.float64]
    P: NDArray[np.float64]
    r_ht: NDArray[np.float64]
    v_ht: NDArray[np.float64]
    u: NDArray[np.float64]
    safety: SafetyReport
    wall_time_s: float
    estimator_stats: dict[str, Any]
    plant_stats: dict[str, Any] = dataclasses.field(default_factory=dict)
    lidar_hits: NDArray[np.float32] | None = None


class FullStateSensor:
    """Delivers the exact state every step: the sensor of the ``truth`` estimator."""

    def measure(self, k: int, r: NDArray[np.float64], v: NDArray[np.float64]) -> FullState:
        return FullState(r, v)


def localization_pairs(setup: Setup) -> NDArray[np.int64]:
    """(M, 2) int: ``(observer row, target row)`` of every edge of the scenario's localization graph."""
    row = {int(i): k for k, i in enumerate(setup.formation.ids)}
    pairs = [(row[a.id], row[j]) for a in setup.scenario.agents for j in a.measures]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def make_estimation(
    setup: Setup, options: RunOptions, rng: np.random.Generator, plant: Any = None
) -> tuple[Estimator, Any]:
    """The estimator of ``options`` and the sensor suite that feeds it.

    The filters always model the scenario's noise (``[noise]``); ``options.noise`` only decides whether the
    simulated sensors add it, so ``--noise off`` with a filter is a noise-free world seen by a filter that
    does not know it. The initial estimation error is drawn either way.
    """
    scenario, formation = setup.scenario, setup.formation
    if options.estimator == "truth":
        return TruthEstimator(), FullStateSensor()
    if options.estimator not in ESTIMATORS:
        raise ScenarioError(
            f"{scenario.source}: estimator.kind: expected one of {', '.join(ESTIMATORS)}, got '{options.estimator}'"
        )
    noise, est = scenario.noise, scenario.estimator
    pairs = localization_pairs(setup)
    measures = {int(o): [int(t) for t in pairs[pairs[:, 0] == o, 1]] for o in np.unique(pairs[:, 0])}
    unicycle = est.motion_model == "unicycle"
    if unicycle and (getattr(plant, "kind", "point"), getattr(plant, "robot", None)) != ("mujoco", "diffdrive"):
        raise ScenarioError(f'{scenario.source}: estimator.motion_model: "unicycle" needs the MuJoCo diffdrive plant')
    try:
        if unicycle:
            from sim.unicycle_estimation import UnicycleEstimation  # encoders: the MuJoCo diffdrive plant

            estimator = UnicycleEstimation(
                options.estimator, plant, formation.leader_index, formation.follower_index,
                range_std=noise.range_std, azimuth_std=noise.azimuth_std, gps_std=noise.gps_std,
                initial_position_std=est.initial_position_std,
                gate_probability=est.gate_probability if est.gating else None, measures=measures,
            )  # fmt: skip
        else:
            estimator = make_filter(
                options.estimator,
                n_agents=formation.n_agents,
                leader_index=formation.leader_index,
                follower_index=formation.follower_index,
                dt=scenario.time.dt,
                process_accel_std=noise.process_accel_std,
                range_std=noise.range_std,
                azimuth_std=noise.azimuth_std,
                gps_std=noise.gps_std,
                initial_position_std=est.initial_position_std,
                initial_velocity_std=est.initial_velocity_std,
                gate_probability=est.gate_probability if est.gating else None,
                measures=measures,
            )
    except ValueError as err:
        raise ScenarioError(f"{scenario.source}: noise: the {options.estimator} estimator: {err}") from None
    on = options.noise
    if getattr(plant, "kind", "point") == "mujoco":
        from sim.lidar import LidarSensor  # imports mujoco: only when the MuJoCo plant runs

        sensor = LidarSensor.from_config(
            plant.physics, pairs, formation.leader_index, noise, scenario.plant, scenario.time.dt, rng, noise_on=on,
            frame="body" if unicycle else "world",
        )  # fmt: skip
        return estimator, sensor
    sensor = RangeAzimuthSensor(
        pairs,
        formation.leader_index,
        range_std=noise.range_std if on else 0.0,
        azimuth_std=noise.azimuth_std if on else 0.0,
        period_steps=int(round(noise.measurement_period / scenario.time.dt)),
        rng=rng,
        gps_std=noise.gps_std if on else 0.0,
        max_range=scenario.sensor.max_range,
        occlusion_radius=scenario.safety.epsilon if scenario.sensor.occlusion else None,
        outlier_fraction=scenario.sensor.outlier_fraction,
        outlier_range=scenario.sensor.outlier_range_m,
        outlier_start_step=int(np.ceil(scenario.sensor.outlier_start_s / scenario.time.dt - 1e-9)),
    )
    return estimator, sensor


def estimator_stats(estimator: Estimator) -> dict[str, Any]:
    """Counters a filter keeps (measurements used and gated, the paper's observer check)."""
    if not hasattr(estimator, "used"):
        return {}
    history = np.asarray(getattr(estimator, "sigma_max_obs_history", []), dtype=np.float64)
    return {
        "measurements": {
            "used": int(estimator.used),
            "gated": int(estimator.gated),
            "indefinite": int(getattr(estimator, "indefinite", 0)),
        },
        "sigma_max_obs": {
            "mean": float(history.mean()) if history.size else None,
            "max": float(history.max()) if history.size else None,
        },
    }


def make_plant(
    setup: Setup,
    options: RunOptions,
    r0: NDArray[np.float64],
    v0: NDArray[np.float64],
    rng: np.random.Generator,
) -> PointPlant:
    """The plant of ``options`` with agents at ``r0`` (N, 2) [m] moving at ``v0`` (N, 2) [m/s]."""
    scenario = setup.scenario
    sigma = scenario.noise.process_accel_std if options.noise else 0.0
    if options.plant == "mujoco":
        from sim.mujoco_plant import MujocoPlant  # imports mujoco: only when asked for

        try:
            return MujocoPlant.from_config(r0, v0, scenario.time.dt, sigma, rng, scenario.plant, setup.formation.ids)
        except ValueError as err:  # rates that do not divide dt (a --plant mujoco override), overlapping robots
            raise ScenarioError(f"{scenario.source}: plant: {err}") from None
    if options.plant != "point":
        raise ScenarioError(
            f"{scenario.source}: plant.kind: expected one of {', '.join(PLANTS)}, got '{options.plant}'"
        )
    return PointPlant(r0, v0, scenario.time.dt, sigma, rng)


def _seed_sequence(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    # SeedSequence.spawn is stateful (each call yields new children): rebuild a fresh copy so that the same
    # seed gives the same run however often it is used
    if isinstance(seed, np.random.SeedSequence):
        return np.random.SeedSequence(seed.entropy, spawn_key=seed.spawn_key, pool_size=seed.pool_size)
    return np.random.SeedSequence(seed)


def step_times(travel_time: float, settle_time: float, dt: float) -> NDArray[np.float64]:
    """Sample times 0, dt, ..., T + settle [s] (the last one rounded to the grid)."""
    return dt * np.arange(int(round((travel_time + settle_time) / dt)) + 1)


def run_episode(setup: Setup, options: RunOptions = RunOptions()) -> EpisodeResult:
    """Simulate one run.

    Parameters
    ----------
    setup : Setup
    options : RunOptions

    Returns
    -------
    EpisodeResult
    """
    options = options.resolved(setup.scenario)
    scenario, formation = setup.scenario, setup.formation
    plan = setup.plan_for(options.travel_time)
    rng_plant, rng_sensor, rng_estimator = (np.random.default_rng(s) for s in _seed_sequence(options.seed).spawn(3))
    dt, g1, g2 = scenario.time.dt, scenario.gains.g1, scenario.gains.g2
    t = step_times(options.travel_time, scenario.time.settle_time, dt)
    if options.duration is not None:
        t = t[: int(round(options.duration / dt)) + 1]
    rL_ht, vL_ht, aL_ht = plan.state(t)  # (K, 3, 2) each
    r_ht = formation.desired_positions(rL_ht)
    v_ht = formation.desired_positions(vL_ht)
    # agents start on their desired state (for rest-to-rest plans: at rest on the reference positions)
    plant = make_plant(setup, options, r_ht[0], v_ht[0], rng_plant)
    estimator, sensor = make_estimation(setup, options, rng_sensor, plant)
    if not options.feedforward:
        aL_ht = None
    K, N = t.size, formation.n_agents
    L, F = formation.leader_index, formation.follower_index

    r, v, r_hat, v_hat, u = (np.empty((K, N, 2)) for _ in range(5))
    P = np.empty((K, N, 2, 2))
    uk = np.zeros((N, 2))
    hits = None
    if options.record_lidar and hasattr(sensor, "world_hits"):
        hits = np.full((K, N, sensor.lidar.rays, 2), np.nan, dtype=np.float32)

    estimator.reset(plant.r, plant.v, rng_estimator)
    start = time.perf_counter()
    for k in range(K):
        r[k], v[k] = plant.r, plant.v
        measurements = sensor.measure(k, plant.r, plant.v)
        if hits is not None and measurements.relative is not None:
            hits[k] = sensor.world_hits()
        estimator.update(measurements)
        est: Estimate = estimator.estimate()
        r_hat[k], v_hat[k], P[k] = est.r, est.v, est.P
        # leaders track the plan from GPS (their true state on the ideal plant)
        uk[L] = leader_control(plant.r[L], plant.v[L], rL_ht[k], vL_ht[k], g1, g2, None if aL_ht is None else aL_ht[k])
        uk[F] = follower_control(formation, est.r, est.v, g1, g2)
        u[k] = uk
        if k + 1 < K:
            plant.step(uk)
            estimator.predict(uk, dt)
    wall = time.perf_counter() - start

    safety = monitor(formation, r, r_ht, scenario.safety.epsilon, scenario.safety.delta)
    stats = estimator_stats(estimator)
    hardware = {**_stats(plant), **_stats(sensor)}
    return EpisodeResult(options, t, r, v, r_hat, v_hat, P, r_ht, v_ht, u, safety, wall, stats, hardware, hits)


def _stats(component: Any) -> dict[str, Any]:
    return dict(component.stats()) if hasattr(component, "stats") else {}
