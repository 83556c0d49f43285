"""What a resolved run is: its formation and plan (:class:`Setup`), its choices (:class:`RunOptions`), and the
bounds checked before it starts.

``sim/compose/components.py`` turns these into the plant, sensors and estimator. The pure packages' errors
(``FormationError``, ``PlanningError``) become :class:`ScenarioError` here, naming the file and key.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from control.formation import Formation, FormationError
from control.planning import LeaderPlan, PlanningError, make_plan
from sim.scenario.config import RENDER_RATE_HZ, RENDER_SIZE, Scenario, ScenarioError
from sim.scenario.schema import revise


def build_formation(scenario: Scenario) -> Formation:
    """The scenario's formation; a violated assumption becomes a ScenarioError naming file and key."""
    try:
        return Formation(
            ids=scenario.ids,
            reference=scenario.positions,
            leader_ids=tuple(int(i) for i in scenario.leader_ids),
            in_neighbors={a.id: a.in_neighbors for a in scenario.agents if a.role == "follower"},
            anchor_ids=tuple(int(i) for i in scenario.anchor_ids),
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
class RenderOptions:
    """Camera views of a MuJoCo run: ``rate_hz`` frames per simulated second per camera, ``width`` x
    ``height`` pixels, the chase camera behind agent ``follow_id`` (None: the first follower); which
    ``cameras``, their ``encoding`` (JPEG or PNG) and whether to draw ``shadows`` (``sim/plants/mujoco/camera.py``)."""

    rate_hz: float = RENDER_RATE_HZ
    width: int = RENDER_SIZE[0]
    height: int = RENDER_SIZE[1]
    follow_id: int | None = None
    cameras: tuple[str, ...] = ("top", "chase")
    encoding: str = "JPEG"
    shadows: bool = False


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
    render : RenderOptions or None
        Record camera views of the MuJoCo scene (``sim/plants/mujoco/camera.py``); None: no rendering.
    progress : bool
        A progress bar on stderr (a terminal only) when the episode turns out to take over 2 s.
    """

    seed: int | np.random.SeedSequence = 0
    plant: str | None = None
    estimator: str | None = None
    noise: bool = True
    travel_time: float | None = None
    feedforward: bool = False
    record_lidar: bool = False
    duration: float | None = None
    render: RenderOptions | None = None
    progress: bool = False

    def resolved(self, scenario: Scenario) -> RunOptions:
        return dataclasses.replace(
            self,
            plant=self.plant or scenario.plant.kind,
            estimator=self.estimator or scenario.estimator.kind,
            travel_time=self.travel_time or scenario.time.travel_time,
        )


# Bounds on one run's size, checked before it starts (cdcl run, tstar, montecarlo, check); each can be raised
# with its environment variable. The agents' bound is above issue 28's 10,000 followers with 1,500 anchors
# (10,003 agents: bench/README.md, "10,000 followers"); the memory bound is the one that matters at that size.
RUN_LIMITS = {"steps": ("CDCL_MAX_STEPS", 10_000_000), "agents": ("CDCL_MAX_AGENTS", 20_000),
              "memory_gb": ("CDCL_MAX_MEMORY_GB", 8.0)}  # fmt: skip
# Seeded runs of one `tstar` candidate or one `montecarlo` job (--runs, runs=). Their futures are submitted a
# bounded window at a time (sim/studies/montecarlo.py), so what grows with the runs is one small record each
# (verdict, largest errors, ANEES: a few KB, an estimate), a few hundred MB at this bound: 28 hours of 1-s runs
# on 1 core, far beyond the few hundred runs a violation probability of a few percent needs.
MAX_RUNS = 100_000
BYTES_PER_AGENT_STEP = 8 * (7 * 2 + 4)  # r, v, r_hat, v_hat, r_ht, v_ht, u (2 floats each) and P (4)
# [bytes] float64 logs above this size are kept in float32 instead (half the memory: 10,003 agents over 2,617 steps
# are 3.8 GB of float64); 24 bits of mantissa are 0.06 mm at 1 km, far below any error a run reports
LOG_FLOAT32_ABOVE = 1e9
LIDAR_BYTES_PER_RAY = 4 * 2  # float32 (x, y) hit points, when a recording keeps the scans


def run_limit(name: str) -> float:
    """The limit ``name`` of :data:`RUN_LIMITS`, from its environment variable when set."""
    var, default = RUN_LIMITS[name]
    text = os.environ.get(var)
    if text is None:
        return default
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0:
        raise ScenarioError(f"environment variable {var}={text!r}: expected a positive number")
    return value


def step_count(span: float, dt: float) -> int:
    """Samples of a run lasting ``span`` [s] at step ``dt`` [s]: times 0, dt, ..., round(span / dt) dt.

    The one definition of a run's length in steps (the loop, the size check, the broadcast horizon and
    ``cdcl render`` all use it). A span beyond 1e18 steps counts as 1e18 + 1, over every limit."""
    ratio = span / dt
    if not ratio < 1e18:  # also inf and NaN: the size check refuses them
        return 10**18 + 1
    return int(round(ratio)) + 1


def run_span(scenario: Scenario, options: RunOptions) -> float:
    """Simulated time [s] of a run: travel plus settle time, or ``options.duration`` when shorter."""
    travel = float(options.travel_time or scenario.time.travel_time)
    span = travel + scenario.time.settle_time
    return span if options.duration is None else min(options.duration, span)


def log_dtype(steps: int, n_agents: int) -> type[np.floating]:
    """The dtype of a run's logged arrays (``sim.episode.EpisodeResult``): float64, or float32 when float64 logs
    would exceed :data:`LOG_FLOAT32_ABOVE` bytes."""
    return np.float32 if float(steps) * n_agents * BYTES_PER_AGENT_STEP > LOG_FLOAT32_ABOVE else np.float64


def run_size(setup: Setup, options: RunOptions) -> tuple[int, int, float]:
    """Steps, agents and the predicted memory [bytes] of the arrays one run keeps."""
    scenario = setup.scenario
    steps = step_count(run_span(scenario, options), scenario.time.dt)
    n = setup.formation.n_agents
    per_step = n * BYTES_PER_AGENT_STEP * np.dtype(log_dtype(steps, n)).itemsize // 8
    if options.record_lidar and (options.plant or scenario.plant.kind) == "mujoco":
        per_step += n * scenario.plant.lidar_rays * LIDAR_BYTES_PER_RAY
    return steps, n, float(steps) * per_step


def check_run_size(setup: Setup, options: RunOptions, source: str | None = None) -> None:
    """Refuse (ScenarioError, one line) a run whose steps, agents or memory exceed :data:`RUN_LIMITS`, or that
    the environment's ``CDCL_COMPILED`` switch cannot run (``sim.plants.mujoco.compiled``).

    ``source`` names where the travel time came from for the message (a flag such as ``--travel-time``);
    by default the scenario file's ``time.travel_time``.
    """
    from sim.plants.mujoco import compiled  # the switch alone: it imports neither mujoco nor numba

    if (message := compiled.check_environment()) is not None:
        raise ScenarioError(message)
    scenario = setup.scenario
    steps, n, size = run_size(setup, options)
    where = source or f"{scenario.source}: time.travel_time"
    travel = float(options.travel_time or scenario.time.travel_time)
    what = f"{where}: a run of {travel:g} s (plus {scenario.time.settle_time:g} s settle) at dt {scenario.time.dt:g} s"
    if steps > run_limit("steps"):
        var = RUN_LIMITS["steps"][0]
        limit = run_limit("steps")
        raise ScenarioError(f"{what} is {steps:.3g} steps, over the limit of {limit:.3g} (set {var} to raise it)")
    if n > run_limit("agents"):
        var = RUN_LIMITS["agents"][0]
        limit = run_limit("agents")
        raise ScenarioError(f"{scenario.source}: {n} agents, over the limit of {limit:g} (set {var} to raise it)")
    if size > run_limit("memory_gb") * 1e9:
        var = RUN_LIMITS["memory_gb"][0]
        raise ScenarioError(
            f"{what} keeps about {size / 1e9:.3g} GB of arrays ({steps:.3g} steps of {n} agents), over the limit of "
            f"{run_limit('memory_gb'):g} GB (set {var} to raise it)"
        )


def run_scenario(scenario: Scenario, options: RunOptions) -> Scenario:
    """The scenario with the run's plant kind, estimator kind and travel time.

    A ``--plant``/``--estimator`` override must meet every rule a file would (rates that divide ``dt`` on
    MuJoCo, the unicycle model's robot, a filter's noise model), so it goes through the schema's cross-key
    rules rather than being checked again here. A travel time only has to be a finite number of seconds > 0:
    the file's fault windows were checked against the file's run, and at another travel time a fault scheduled
    after the run's end simply never happens (a T* search tries many). Without an override the scenario itself
    is returned.
    """
    plant = options.plant or scenario.plant.kind
    estimator = options.estimator or scenario.estimator.kind
    travel = float(options.travel_time or scenario.time.travel_time)
    out = scenario
    if (plant, estimator) != (scenario.plant.kind, scenario.estimator.kind):
        out = revise(
            scenario,
            plant=dataclasses.replace(scenario.plant, kind=plant),
            estimator=dataclasses.replace(scenario.estimator, kind=estimator),
        )
    if travel != out.time.travel_time:
        if not (math.isfinite(travel) and travel > 0):
            detail = f"expected a finite number > 0 [s], got {travel:g}"
            raise ScenarioError.at(scenario.source, "time.travel_time", detail)
        out = dataclasses.replace(out, time=dataclasses.replace(out.time, travel_time=travel))
    return out


@dataclass(frozen=True)
class ResolvedRun:
    """One run with every override applied, built once (:func:`resolve`) and handed to every factory.

    Attributes
    ----------
    setup : Setup
        The scenario file's formation and plan (overrides change neither the agents nor the plan's shape).
    scenario : Scenario
        The scenario with the run's plant, estimator and travel time (:func:`run_scenario`), validated.
    options : RunOptions
        The run's choices, resolved: ``plant``, ``estimator`` and ``travel_time`` are never None.
    plan : LeaderPlan
        The leaders' plan at the run's travel time (the file's plan, time-scaled: no re-solve).
    steps : int
        Samples of the run (:func:`step_count` of :func:`run_span`).
    """

    setup: Setup
    scenario: Scenario
    options: RunOptions
    plan: LeaderPlan
    steps: int

    @property
    def formation(self) -> Formation:
        return self.setup.formation

    @property
    def dt(self) -> float:
        """Control step [s]."""
        return self.scenario.time.dt

    def times(self) -> NDArray[np.float64]:
        """(steps,) sample times [s]: 0, dt, ..."""
        return self.dt * np.arange(self.steps)


def resolve(setup: Setup, options: RunOptions | None = None) -> ResolvedRun:
    """``setup`` with ``options`` applied: the one place a run's overrides, plan and length are worked out.

    Raises
    ------
    ScenarioError
        When an override breaks a rule of the schema.
    """
    options = (options or RunOptions()).resolved(setup.scenario)
    scenario = run_scenario(setup.scenario, options)
    plan = setup.plan_for(options.travel_time)
    return ResolvedRun(setup, scenario, options, plan, step_count(run_span(scenario, options), scenario.time.dt))


def localization_pairs(setup: Setup) -> NDArray[np.int64]:
    """(M, 2) int: ``(observer row, target row)`` of every edge of the scenario's localization graph."""
    row = {int(i): k for k, i in enumerate(setup.formation.ids)}
    pairs = [(row[a.id], row[j]) for a in setup.scenario.agents for j in a.measures]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)
