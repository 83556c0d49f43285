"""Strict loading of TOML scenario files (DESIGN.md section 5 is the contract).

A scenario file describes one experiment: sample time and travel time, control gains, safety margins, the
leaders' plan, every agent's reference position and graphs, and optionally noise, estimator and plant.
Loading is strict because a misspelt key silently replaced by a default is a wrong experiment that still
runs: every unknown key, wrong type, missing key or out-of-range value is a :class:`ScenarioError` whose
one-line message names the file and the key, e.g.::

    paper10.toml: agents[5].in_neighbors: expected exactly 3 agent ids, got 2 (agent 6)

Array indices in key paths are 0-based positions in the file (``agents[5]`` is the sixth ``[[agents]]``
entry); the agent's id is added in parentheses. Only per-key and graph-bookkeeping rules live here;
geometric conditions (triangles, containment, M-matrix) belong to ``control/``.

The validator is table-driven: each section is a row of :data:`_SECTIONS` (a dataclass plus a schema of
key -> reader); a reader checks type and range and returns the value. A new section ([lidar],
[montecarlo], ...) is a frozen dataclass, a row in :data:`_SECTIONS` and a field of :class:`Scenario`.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "AgentSpec",
    "EstimatorConfig",
    "Gains",
    "LeadersConfig",
    "NoiseConfig",
    "PlantConfig",
    "SafetyConfig",
    "Scenario",
    "SensorConfig",
    "ScenarioError",
    "TimeConfig",
    "load_scenario",
    "parse_scenario",
]

ROLES = ("leader", "follower")
TRAJECTORIES = ("min_effort_constant_area", "cubic")
ESTIMATORS = ("joint", "decentralized", "naive", "truth")
MOTION_MODELS = ("double_integrator", "unicycle")  # what the filters assume of each robot's motion
PLANTS = ("point", "mujoco")
ROBOTS = ("diffdrive", "omni")  # folders of models/ (sim/mujoco_plant.py)
ARENAS = ("floor", "walled")  # files of models/arenas/

NUM_LEADERS = 3  # the leading triangle
NUM_IN_NEIGHBORS = 3  # a follower's weights are barycentric coordinates in its in-neighbours' triangle
MIN_AGENTS = NUM_LEADERS + 1
# measurement_period / dt may differ from an integer by this much, relative: 0.3 / 0.1 is 2.9999999999999996.
PERIOD_RTOL = 1e-9


class ScenarioError(ValueError):
    """A scenario file or dict that violates the contract of DESIGN.md section 5.

    ``str(err)`` is a single line, ``"<file name>: <key path>: <what was expected, what was found>"``,
    so the command line can print it as is (exit code 2, no traceback).

    Parameters
    ----------
    message : str
        The whole message; line breaks are replaced by spaces to keep it one line.
    source, key, detail : str, optional
        Its parts, kept as attributes for callers that want them (see :meth:`at`).
    """

    def __init__(self, message: str, *, source: str = "", key: str = "", detail: str = "") -> None:
        message = " ".join(message.splitlines())
        super().__init__(message)
        self.source = source
        self.key = key
        self.detail = detail

    @classmethod
    def at(cls, source: str, key: str, detail: str) -> ScenarioError:
        """Error about ``key`` (a path such as ``agents[5].in_neighbors``; empty for the whole file)."""
        prefix = f"{source}: {key}: " if key else f"{source}: "
        return cls(prefix + detail, source=source, key=key, detail=detail)


# ----------------------------------------------------------------------------------------------------------
# The scenario, as the rest of the code sees it.


def _readonly(a: ArrayLike, shape: tuple[int, ...], name: str) -> NDArray[np.float64]:
    out = np.array(a, dtype=np.float64)  # a copy, so freezing it cannot freeze the caller's array
    if out.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {out.shape}")
    out.setflags(write=False)
    return out


def _fields_equal(a: Any, b: Any) -> bool:
    # Dataclass equality compares field tuples with ==, which is ambiguous for arrays.
    if type(a) is not type(b):
        return NotImplemented
    return all(
        np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
        for x, y in ((getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a) if f.compare)
    )


@dataclass(frozen=True)
class TimeConfig:
    """Timing of an episode.

    Attributes
    ----------
    dt : float
        Control and estimation sample time (the paper's ΔT), in seconds.
    travel_time : float
        Duration T = t_f - t_0 of the leaders' manoeuvre, in seconds.
    settle_time : float
        Time simulated after t_f, in seconds.
    """

    dt: float
    travel_time: float
    settle_time: float = 15.0


@dataclass(frozen=True)
class Gains:
    """Control gains of ``u = g1 (v_ref - v) + g2 (r_ref - r)`` (DESIGN.md section 3).

    Attributes
    ----------
    g1 : float
        Velocity gain, in 1/s.
    g2 : float
        Position gain, in 1/s^2.
    """

    g1: float
    g2: float


@dataclass(frozen=True)
class SafetyConfig:
    """Safety margins (DESIGN.md section 3).

    Attributes
    ----------
    epsilon : float
        Radius of the smallest ball enclosing one agent, in metres; collision is ``|r_i - r_j| <= 2 epsilon``.
    delta : float
        Largest admissible deviation ``|r_i - r_i,HT|`` from the desired position, in metres.
    """

    epsilon: float
    delta: float


@dataclass(frozen=True, eq=False)
class LeadersConfig:
    """The leaders' plan.

    Attributes
    ----------
    trajectory : str
        ``"min_effort_constant_area"`` (the paper's plan) or ``"cubic"`` (straight-line rest-to-rest).
    final_positions : (3, 2) float, [m]
        Leaders' positions at t_f, read-only; row k belongs to the k-th smallest leader id.
    """

    trajectory: str
    final_positions: NDArray[np.float64]

    def __post_init__(self) -> None:
        shape = (NUM_LEADERS, 2)
        object.__setattr__(self, "final_positions", _readonly(self.final_positions, shape, "final_positions"))

    __eq__ = _fields_equal


@dataclass(frozen=True, eq=False)
class AgentSpec:
    """One ``[[agents]]`` entry.

    Attributes
    ----------
    id : int
        The paper's 1-based agent number.
    role : str
        ``"leader"`` or ``"follower"``.
    position : (2,) float, [m]
        Reference position r_i,0, also where the robot starts at rest; read-only.
    in_neighbors : tuple of int
        Communication graph: the three agents whose estimates a follower's control law uses; empty for
        leaders.
    measures : tuple of int
        Localization graph: the agents this follower takes range/azimuth measurements of; empty for leaders.
    index : int
        Position of the entry in the file's ``[[agents]]`` array (0-based), for messages about it.
    """

    id: int
    role: str
    position: NDArray[np.float64]
    in_neighbors: tuple[int, ...]
    measures: tuple[int, ...]
    index: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _readonly(self.position, (2,), "position"))
        object.__setattr__(self, "in_neighbors", tuple(int(j) for j in self.in_neighbors))
        object.__setattr__(self, "measures", tuple(int(j) for j in self.measures))

    __eq__ = _fields_equal

    @property
    def key(self) -> str:
        """Key path of this entry in its file, e.g. ``"agents[5]"``."""
        return f"agents[{self.index}]"


@dataclass(frozen=True)
class NoiseConfig:
    """Process and measurement noise (the paper's section "Simulation Results").

    Attributes
    ----------
    process_accel_std : float
        Standard deviation of the acceleration disturbance η on each axis, in m/s^2.
    range_std : float
        Standard deviation of a lidar range, in metres.
    azimuth_std : float
        Standard deviation of a lidar azimuth, in radians.
    measurement_period : float
        Time between measurements, in seconds; an integer multiple of ``TimeConfig.dt``.
    gps_std : float
        Standard deviation of a leader's GPS position on each axis, in metres (0: exact fixes).
    """

    process_accel_std: float = 0.5
    range_std: float = 0.03
    azimuth_std: float = 0.01
    measurement_period: float = 0.1
    gps_std: float = 0.0


@dataclass(frozen=True)
class EstimatorConfig:
    """Which localization filter runs, and how it starts and gates.

    Attributes
    ----------
    kind : str
        ``"joint"``, ``"decentralized"``, ``"naive"`` or ``"truth"``.
    initial_position_std, initial_velocity_std : float
        Standard deviations of the initial estimate, in m and m/s: P0 is diagonal with their squares, and the
        initial estimate is drawn from N(truth, P0).
    gating : bool
        Reject measurements whose normalized innovation squared exceeds the chi-square(2) quantile of
        ``gate_probability``.
    gate_probability : float
        In (0, 1); the probability that a measurement consistent with the model passes the gate.
    motion_model : str
        ``"double_integrator"`` (the paper's model, driven by the commanded accelerations) or ``"unicycle"``
        (each robot's control-point pose driven by its wheel encoders, body-frame lidar bearings;
        ``sim/unicycle_estimation.py``), the latter only with ``plant.kind = "mujoco"`` and
        ``plant.robot = "diffdrive"``.
    """

    kind: str = "joint"
    # The robots start at rest on surveyed reference positions, so the initial estimate is good; an initial
    # error comparable to delta (0.5 m) would make the followers' first second violate boundedness whatever
    # the travel time, and T* would not exist.
    initial_position_std: float = 0.1
    initial_velocity_std: float = 0.05
    gating: bool = True
    gate_probability: float = 0.9999
    motion_model: str = "double_integrator"


@dataclass(frozen=True)
class SensorConfig:
    """The followers' relative range/azimuth sensor on the ideal plant.

    Attributes
    ----------
    max_range : float or None
        Pairs farther apart than this, in metres, give no measurement; None (key absent): unlimited.
    occlusion : bool
        A pair whose line of sight crosses a third agent's ε-disk gives no measurement.
    outlier_fraction : float
        Fault injection: this fraction of range measurements, chosen at random, is off by ``outlier_range_m``.
    outlier_range_m : float
        Size of an injected range outlier, in metres (added to the range).
    outlier_start_s : float
        Time from which outliers are injected, in seconds.
    """

    max_range: float | None = None
    occlusion: bool = False
    outlier_fraction: float = 0.0
    outlier_range_m: float = 2.0
    outlier_start_s: float = 0.0


@dataclass(frozen=True)
class PlantConfig:
    """Which plant is simulated, and for ``kind = "mujoco"`` the robot, its rates and its lidar.

    The keys after ``kind`` only matter for the MuJoCo plant (``sim/mujoco_plant.py``, ``sim/lidar.py``);
    with it the lidar period ``1 / lidar_rate_hz`` takes the place of ``noise.measurement_period``.

    Attributes
    ----------
    kind : str
        ``"point"`` (the paper's ideal double integrator) or ``"mujoco"``.
    robot : str
        ``"diffdrive"`` (differential drive, look-ahead point controlled) or ``"omni"`` (holonomic base).
    arena : str
        ``"floor"`` (unbounded floor) or ``"walled"`` (the floor fenced around the paper10 workspace).
    physics_rate_hz : float
        Physics rate, in Hz (timestep ``1 / physics_rate_hz``).
    control_rate_hz : float
        Drive-loop rate, in Hz; ``time.dt * control_rate_hz`` and ``physics_rate_hz / control_rate_hz`` must be
        integers.
    lidar_rate_hz : float
        Lidar scans per second, in Hz; ``1 / lidar_rate_hz`` must be an integer multiple of ``time.dt``.
    lidar_rays : int
        Rays per scan (a ring; angular resolution ``2π / lidar_rays``).
    lidar_max_range : float
        Longest lidar return, in metres.
    lidar_min_hits : int
        Rays that must hit a robot for it to be measured (>= 2: the circle fit needs two points).
    all_detections : bool
        Report every robot the lidars detect, not only the localization graph's pairs.
    initial_heading : float
        Heading of every robot at t = 0, in radians (x axis of the robot from the world x axis).
    compass_std : float
        Standard deviation of the heading reading that turns a body-frame bearing into a world-frame
        azimuth, in radians (0: exact).
    """

    kind: str = "point"
    robot: str = "diffdrive"
    arena: str = "floor"
    physics_rate_hz: float = 500.0
    control_rate_hz: float = 50.0
    lidar_rate_hz: float = 10.0
    lidar_rays: int = 360
    lidar_max_range: float = 20.0
    lidar_min_hits: int = 2
    all_detections: bool = False
    initial_heading: float = 0.0
    compass_std: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A validated scenario.

    Attributes
    ----------
    path : Path or None
        File it was loaded from, as given to :func:`load_scenario`; None when built from a dict.
    name, description : str
        Identification.
    time, gains, safety, leaders, noise, estimator, plant
        The sections of the file, with defaults filled in.
    agents : tuple of AgentSpec
        Sorted by id.
    label : str
        Name used in messages when ``path`` is None (keyword only).
    """

    path: Path | None
    name: str
    description: str
    time: TimeConfig
    gains: Gains
    safety: SafetyConfig
    leaders: LeadersConfig
    agents: tuple[AgentSpec, ...]
    noise: NoiseConfig = NoiseConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    plant: PlantConfig = PlantConfig()
    sensor: SensorConfig = SensorConfig()
    label: str = field(default="<scenario>", kw_only=True, repr=False, compare=False)

    @property
    def source(self) -> str:
        """File name to start messages with (``"paper10.toml"``), or ``label`` without a file."""
        return self.path.name if self.path is not None else self.label

    @property
    def ids(self) -> NDArray[np.int64]:
        """(N,) int, agent ids in increasing order (the row order of every per-agent array)."""
        return np.array([a.id for a in self.agents], dtype=np.int64)

    @property
    def positions(self) -> NDArray[np.float64]:
        """(N, 2) float, [m], reference positions r_i,0 in id order."""
        return np.array([a.position for a in self.agents], dtype=np.float64).reshape(-1, 2)

    @property
    def leader_ids(self) -> NDArray[np.int64]:
        """(3,) int, leader ids in increasing order (the row order of ``leaders.final_positions``)."""
        return np.array([a.id for a in self.agents if a.role == "leader"], dtype=np.int64)

    @property
    def follower_ids(self) -> NDArray[np.int64]:
        """(N - 3,) int, follower ids in increasing order."""
        return np.array([a.id for a in self.agents if a.role == "follower"], dtype=np.int64)

    def agent(self, agent_id: int) -> AgentSpec:
        """The agent with this id; KeyError if there is none."""
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(f"{self.source}: no agent with id {agent_id}")

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields replaced, validated again.

        For example ``s.replace(time=dataclasses.replace(s.time, travel_time=T))`` for a ``--travel-time``
        override. The result goes through :func:`parse_scenario`, so an invalid override (a negative travel
        time, an in-neighbour that does not exist) raises :class:`ScenarioError` instead of running.
        """
        changed = dataclasses.replace(self, **changes)
        return _parse(changed.to_dict(), changed.source, changed.path, changed.label)

    def to_dict(self) -> dict[str, Any]:
        """The scenario as plain TOML-compatible data (lists, floats, str), the inverse of ``parse_scenario``.

        Agents come in file order, so ``AgentSpec.index`` survives a round trip.
        """
        out: dict[str, Any] = {"name": self.name, "description": self.description}
        for key in _SECTIONS:
            section = getattr(self, key)
            values = {f.name: _plain(getattr(section, f.name)) for f in dataclasses.fields(section)}
            out[key] = {k: v for k, v in values.items() if v is not None}  # None: the key was absent
        agents = []
        for a in sorted(self.agents, key=lambda a: a.index):
            entry: dict[str, Any] = {"id": a.id, "role": a.role, "position": a.position.tolist()}
            if a.in_neighbors:
                entry["in_neighbors"] = list(a.in_neighbors)
            if a.measures:
                entry["measures"] = list(a.measures)
            agents.append(entry)
        out["agents"] = agents
        return out


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, tuple):
        return list(v)
    return v


# ----------------------------------------------------------------------------------------------------------
# Readers: one per kind of value. Each checks type and range and returns the value to store, or raises
# _Invalid with a message of the form "expected ..., got ...". `at` extends the key path into arrays.


class _Invalid(Exception):
    def __init__(self, detail: str, at: str = "") -> None:
        super().__init__(detail)
        self.detail = detail
        self.at = at


def _describe(v: Any) -> str:
    """How a found value reads in a message: its TOML type and a short rendering."""
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if isinstance(v, numbers.Integral):
        return f"integer {v}"
    if isinstance(v, numbers.Real):
        return f"float {_render(v)}"
    if isinstance(v, str):
        return f"string {_render(v)}"
    if isinstance(v, list | tuple | np.ndarray):
        return f"array {_render(v)}"
    if isinstance(v, Mapping):
        return f"table {_render(v)}"
    return f"{type(v).__name__} {_render(v)}"  # TOML dates and times


def _render(v: Any, limit: int = 60) -> str:
    if isinstance(v, bool):
        text = str(v).lower()
    elif isinstance(v, str):
        text = '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    elif isinstance(v, numbers.Real):
        text = repr(float(v)) if not isinstance(v, numbers.Integral) else str(int(v))
    elif isinstance(v, list | tuple | np.ndarray):
        text = "[" + ", ".join(_render(x, limit) for x in v) + "]"
    elif isinstance(v, Mapping):
        text = "{" + ", ".join(f"{k} = {_render(x, limit)}" for k, x in v.items()) + "}"
    else:
        text = str(v)
    text = " ".join(text.splitlines())  # a string value with a line break must not break the one-line rule
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_integer(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    # bool is an int subclass in Python, but `dt = true` is a mistake, not 1 s.
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _is_array(v: Any) -> bool:
    # tomllib only produces lists; tuples and arrays are welcome from programmatic callers.
    return isinstance(v, list | tuple) or (isinstance(v, np.ndarray) and v.ndim >= 1)


def _unit(unit: str) -> str:
    return f" [{unit}]" if unit else ""


@dataclass(frozen=True)
class _Number:
    """A finite number (an integer is accepted), optionally bounded below."""

    above: float | None = None  # strict lower bound
    at_least: float | None = None  # inclusive lower bound
    unit: str = ""
    below: float | None = None  # strict upper bound

    @property
    def expects(self) -> str:
        bound = f" > {self.above:g}" if self.above is not None else ""
        bound += f" >= {self.at_least:g}" if self.at_least is not None else ""
        bound += f"{' and' if bound else ''} < {self.below:g}" if self.below is not None else ""
        return f"a finite number{bound}{_unit(self.unit)}"

    def __call__(self, v: Any) -> float:
        if not _is_number(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        x = float(v)
        if not math.isfinite(x):  # TOML has nan and inf literals
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        if (
            (self.above is not None and not x > self.above)
            or (self.at_least is not None and x < self.at_least)
            or (self.below is not None and not x < self.below)
        ):
            raise _Invalid(f"expected {self.expects}, got {_render(v)}")
        return x


@dataclass(frozen=True)
class _Text:
    """A string, optionally non-empty or one of a fixed set of choices."""

    choices: tuple[str, ...] = ()
    nonempty: bool = False

    @property
    def expects(self) -> str:
        if self.choices:
            return "one of " + ", ".join(f'"{c}"' for c in self.choices)
        return "a non-empty string" if self.nonempty else "a string"

    def __call__(self, v: Any) -> str:
        if not isinstance(v, str):
            prefix = "a string, " if self.choices else ""
            raise _Invalid(f"expected {prefix}{self.expects}, got {_describe(v)}")
        if (self.choices and v not in self.choices) or (self.nonempty and not v.strip()):
            raise _Invalid(f"expected {self.expects}, got {_render(v)}")
        return v


@dataclass(frozen=True)
class _Integer:
    """An integer (not a float, not a boolean), at least ``at_least``."""

    at_least: int = 0

    @property
    def expects(self) -> str:
        return f"an integer >= {self.at_least}"

    def __call__(self, v: Any) -> int:
        if not _is_integer(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        if v < self.at_least:
            raise _Invalid(f"expected {self.expects}, got {int(v)}")
        return int(v)


@dataclass(frozen=True)
class _Bool:
    """A TOML boolean (``true``/``false``; not 0/1 or a string)."""

    expects: str = "true or false"

    def __call__(self, v: Any) -> bool:
        if not isinstance(v, bool):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        return v


@dataclass(frozen=True)
class _AgentId:
    """A positive integer agent id."""

    expects: str = "a positive integer agent id"

    def __call__(self, v: Any) -> int:
        if not _is_integer(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        if v < 1:
            raise _Invalid(f"expected {self.expects}, got {int(v)}")
        return int(v)


@dataclass(frozen=True)
class _IdList:
    """An array of agent ids; graph rules (count, distinct, existing) are checked with all agents known."""

    expects: str = "an array of agent ids"

    def __call__(self, v: Any) -> tuple[int, ...]:
        if not _is_array(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        out = []
        for k, x in enumerate(v):
            try:
                out.append(_AgentId()(x))
            except _Invalid as e:
                raise _Invalid(e.detail, at=f"[{k}]") from None
        return tuple(out)


@dataclass(frozen=True)
class _Points:
    """``count`` planar points [[x, y], ...], or a single [x, y] when ``count`` is None."""

    count: int | None = None
    unit: str = ""

    @property
    def expects(self) -> str:
        if self.count is None:
            return f"[x, y], two finite numbers{_unit(self.unit)}"
        return f"exactly {self.count} [x, y] pairs{_unit(self.unit)}"

    def _pair(self, v: Any) -> list[float]:
        if not _is_array(v) or len(v) != 2:
            raise _Invalid(f"expected [x, y], two finite numbers{_unit(self.unit)}, got {_describe(v)}")
        coordinate = _Number(unit=self.unit)
        out = []
        for k, x in enumerate(v):
            try:
                out.append(coordinate(x))
            except _Invalid as e:
                raise _Invalid(e.detail, at=f"[{k}]") from None
        return out

    def __call__(self, v: Any) -> NDArray[np.float64]:
        if self.count is None:
            return np.array(self._pair(v))
        if not _is_array(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        if len(v) != self.count:
            raise _Invalid(f"expected {self.expects}, got {len(v)}")
        rows = []
        for k, x in enumerate(v):
            try:
                rows.append(self._pair(x))
            except _Invalid as e:
                raise _Invalid(e.detail, at=f"[{k}]{e.at}") from None
        return np.array(rows)


class _Reader(Protocol):
    """What a schema row needs of a reader: a description for "missing" messages, and the check."""

    @property
    def expects(self) -> str: ...

    def __call__(self, v: Any) -> Any: ...


@dataclass(frozen=True)
class _Key:
    """One schema row: how to read a key, and whether it must be present.

    An optional key that is absent is simply not passed to the section's dataclass, so the dataclass
    default is the one place a default is written.
    """

    read: _Reader
    required: bool = False


@dataclass(frozen=True)
class _Section:
    """One ``[section]``: the dataclass it builds and the schema of its keys (field name = TOML key)."""

    build: type
    keys: Mapping[str, _Key]
    required: bool


# ----------------------------------------------------------------------------------------------------------
# The schema. Units in the rows appear in messages.

_TOP_KEYS: dict[str, _Key] = {
    "name": _Key(_Text(nonempty=True), required=True),
    "description": _Key(_Text()),
}

_SECTIONS: dict[str, _Section] = {
    "time": _Section(
        TimeConfig,
        {
            "dt": _Key(_Number(above=0.0, unit="s"), required=True),
            "travel_time": _Key(_Number(above=0.0, unit="s"), required=True),
            "settle_time": _Key(_Number(at_least=0.0, unit="s")),
        },
        required=True,
    ),
    "gains": _Section(
        Gains,
        {
            "g1": _Key(_Number(above=0.0, unit="1/s"), required=True),
            "g2": _Key(_Number(above=0.0, unit="1/s^2"), required=True),
        },
        required=True,
    ),
    "safety": _Section(
        SafetyConfig,
        {
            "epsilon": _Key(_Number(above=0.0, unit="m"), required=True),
            "delta": _Key(_Number(above=0.0, unit="m"), required=True),
        },
        required=True,
    ),
    "leaders": _Section(
        LeadersConfig,
        {
            "trajectory": _Key(_Text(TRAJECTORIES), required=True),
            "final_positions": _Key(_Points(NUM_LEADERS, unit="m"), required=True),
        },
        required=True,
    ),
    "noise": _Section(
        NoiseConfig,
        {
            "process_accel_std": _Key(_Number(at_least=0.0, unit="m/s^2")),
            "range_std": _Key(_Number(at_least=0.0, unit="m")),
            "azimuth_std": _Key(_Number(at_least=0.0, unit="rad")),
            "measurement_period": _Key(_Number(above=0.0, unit="s")),
            "gps_std": _Key(_Number(at_least=0.0, unit="m")),
        },
        required=False,
    ),
    "estimator": _Section(
        EstimatorConfig,
        {
            "kind": _Key(_Text(ESTIMATORS)),
            "initial_position_std": _Key(_Number(above=0.0, unit="m")),
            "initial_velocity_std": _Key(_Number(above=0.0, unit="m/s")),
            "gating": _Key(_Bool()),
            "gate_probability": _Key(_Number(above=0.0, below=1.0)),
            "motion_model": _Key(_Text(MOTION_MODELS)),
        },
        required=False,
    ),
    "plant": _Section(
        PlantConfig,
        {
            "kind": _Key(_Text(PLANTS)),
            "robot": _Key(_Text(ROBOTS)),
            "arena": _Key(_Text(ARENAS)),
            "physics_rate_hz": _Key(_Number(above=0.0, unit="Hz")),
            "control_rate_hz": _Key(_Number(above=0.0, unit="Hz")),
            "lidar_rate_hz": _Key(_Number(above=0.0, unit="Hz")),
            "lidar_rays": _Key(_Integer(at_least=3)),
            "lidar_max_range": _Key(_Number(above=0.0, unit="m")),
            "lidar_min_hits": _Key(_Integer(at_least=2)),
            "all_detections": _Key(_Bool()),
            "initial_heading": _Key(_Number(unit="rad")),
            "compass_std": _Key(_Number(at_least=0.0, unit="rad")),
        },
        required=False,
    ),
    "sensor": _Section(
        SensorConfig,
        {
            "max_range": _Key(_Number(above=0.0, unit="m")),
            "occlusion": _Key(_Bool()),
            "outlier_fraction": _Key(_Number(at_least=0.0, below=1.0)),
            "outlier_range_m": _Key(_Number(unit="m")),
            "outlier_start_s": _Key(_Number(at_least=0.0, unit="s")),
        },
        required=False,
    ),
}

# in_neighbors and measures are optional here; which role needs or forbids them is checked afterwards.
_AGENT_KEYS: dict[str, _Key] = {
    "id": _Key(_AgentId(), required=True),
    "role": _Key(_Text(ROLES), required=True),
    "position": _Key(_Points(unit="m"), required=True),
    "in_neighbors": _Key(_IdList()),
    "measures": _Key(_IdList()),
}

_AGENTS_EXPECTS = "an array of tables, one [[agents]] entry per agent"
_ALL_TOP = (*_TOP_KEYS, *_SECTIONS, "agents")


# ----------------------------------------------------------------------------------------------------------
# Reading.


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _unknown(source: str, path: str, key: Any, expected: tuple[str, ...], suffix: str = "") -> ScenarioError:
    detail = f"unknown key {str(key)!r} (expected one of: {', '.join(expected)})"
    guess = difflib.get_close_matches(str(key), expected, n=1)
    if guess:
        detail += f"; did you mean {guess[0]!r}?"
    return ScenarioError.at(source, _join(path, str(key)), detail + suffix)


def _read_table(
    table: Mapping[str, Any], keys: Mapping[str, _Key], path: str, source: str, suffix: str = ""
) -> dict[str, Any]:
    """Read the keys of one table by its schema; only keys present in ``table`` are in the result."""
    for k in table:
        if k not in keys:
            raise _unknown(source, path, k, tuple(keys), suffix)
    out: dict[str, Any] = {}
    for k, row in keys.items():
        kp = _join(path, k)
        if k not in table:
            if row.required:
                raise ScenarioError.at(source, kp, f"missing required key (expected {row.read.expects}){suffix}")
            continue
        try:
            out[k] = row.read(table[k])
        except _Invalid as e:
            raise ScenarioError.at(source, kp + e.at, e.detail + suffix) from None
    return out


def _read_section(data: Mapping[str, Any], name: str, section: _Section, source: str) -> Any:
    if name not in data:
        if section.required:
            raise ScenarioError.at(source, name, f"missing required section [{name}]")
        return section.build()
    table = data[name]
    if not isinstance(table, Mapping):
        raise ScenarioError.at(source, name, f"expected a table ([{name}] section), got {_describe(table)}")
    return section.build(**_read_table(table, section.keys, name, source))


def _read_agents(raw: Any, source: str) -> tuple[AgentSpec, ...]:
    """Read ``[[agents]]``: per-entry schema, role rules, unique ids, then the two graphs."""
    if not _is_array(raw) or not all(isinstance(a, Mapping) for a in raw):
        raise ScenarioError.at(source, "agents", f"expected {_AGENTS_EXPECTS}, got {_describe(raw)}")
    agents: list[AgentSpec] = []
    first_index: dict[int, int] = {}
    for index, table in enumerate(raw):
        path = f"agents[{index}]"
        # The id makes every later message about this entry easier to act on; it may itself be invalid.
        raw_id = table.get("id")
        tag = f" (agent {raw_id})" if _is_integer(raw_id) and raw_id >= 1 else ""
        values = _read_table(table, _AGENT_KEYS, path, source, tag)
        agent_id, role = values["id"], values["role"]
        if agent_id in first_index:
            raise ScenarioError.at(
                source,
                f"{path}.id",
                f"duplicate agent id {agent_id} (already used by agents[{first_index[agent_id]}])",
            )
        first_index[agent_id] = index
        if role == "leader":
            # Leaders track the planned trajectory and have GPS: they neither listen nor measure.
            for key, why in (
                ("in_neighbors", "leaders track their planned trajectory"),
                ("measures", "only followers take measurements"),
            ):
                if values.get(key):
                    raise ScenarioError.at(
                        source,
                        f"{path}.{key}",
                        f"{why}; expected absent or [], got {_render(list(values[key]))}{tag}",
                    )
        elif "in_neighbors" not in values:
            raise ScenarioError.at(
                source,
                f"{path}.in_neighbors",
                f"missing required key for a follower (expected exactly {NUM_IN_NEIGHBORS} agent ids){tag}",
            )
        agents.append(
            AgentSpec(
                id=agent_id,
                role=role,
                position=values["position"],
                in_neighbors=values.get("in_neighbors", ()),
                measures=values.get("measures", ()),
                index=index,
            )
        )

    if len(agents) < MIN_AGENTS:
        raise ScenarioError.at(
            source,
            "agents",
            f"expected at least {MIN_AGENTS} agents ({NUM_LEADERS} leaders and at least one follower), "
            f"got {len(agents)}",
        )
    leaders = [a.id for a in agents if a.role == "leader"]
    if len(leaders) != NUM_LEADERS:
        found = f" (ids {', '.join(map(str, leaders))})" if leaders else ""
        raise ScenarioError.at(
            source,
            "agents",
            f'expected exactly {NUM_LEADERS} agents with role "leader", got {len(leaders)}{found}',
        )

    for a in agents:
        _check_id_list(a, "in_neighbors", first_index, source, count=NUM_IN_NEIGHBORS if a.role == "follower" else None)
        _check_id_list(a, "measures", first_index, source)
    return tuple(sorted(agents, key=lambda a: a.id))


def _check_id_list(a: AgentSpec, key: str, known: Mapping[int, int], source: str, count: int | None = None) -> None:
    ids = getattr(a, key)
    path, tag = f"{a.key}.{key}", f" (agent {a.id})"
    if count is not None and len(ids) != count:
        raise ScenarioError.at(source, path, f"expected exactly {count} agent ids, got {len(ids)}{tag}")
    repeated = sorted({j for j in ids if ids.count(j) > 1})
    if repeated:
        raise ScenarioError.at(
            source,
            path,
            f"expected distinct agent ids, got {_render(list(ids))} (repeats {repeated[0]}){tag}",
        )
    for k, j in enumerate(ids):
        if j == a.id:
            raise ScenarioError.at(source, f"{path}[{k}]", f"an agent cannot list itself, got {j}{tag}")
        if j not in known:
            existing = ", ".join(map(str, sorted(known)))
            raise ScenarioError.at(source, f"{path}[{k}]", f"no agent has id {j} (existing ids: {existing}){tag}")


def _check_measurement_period(data: Mapping[str, Any], sections: Mapping[str, Any], source: str) -> None:
    """Measurements arrive on control steps, so their period must be a whole number of steps."""
    dt, period = sections["time"].dt, sections["noise"].measurement_period
    steps = period / dt
    if round(steps) >= 1 and abs(period - round(steps) * dt) <= PERIOD_RTOL * period:
        return
    key = "noise.measurement_period"
    if "measurement_period" in data.get("noise", {}):
        detail = f"expected an integer multiple of time.dt = {dt:g} [s], got {period:g} ({steps:.6g} dt)"
    else:
        detail = (
            f"the default {period:g} [s] is not an integer multiple of time.dt = {dt:g} [s]; "
            "set measurement_period in [noise]"
        )
    raise ScenarioError.at(source, key, detail)


def _check_plant_rates(data: Mapping[str, Any], sections: Mapping[str, Any], source: str) -> None:
    """The MuJoCo plant's drive ticks fit whole into dt and physics steps into ticks; scans fall on steps."""
    plant, dt = sections["plant"], sections["time"].dt
    if plant.kind != "mujoco":
        return
    given = data.get("plant", {})
    for key, ratio, what in (
        ("control_rate_hz", dt * plant.control_rate_hz, f"time.dt * control_rate_hz (dt = {dt:g} s)"),
        (
            "physics_rate_hz",
            plant.physics_rate_hz / plant.control_rate_hz,
            f"physics_rate_hz / control_rate_hz (control_rate_hz = {plant.control_rate_hz:g} Hz)",
        ),
        ("lidar_rate_hz", 1.0 / (plant.lidar_rate_hz * dt), f"1 / (lidar_rate_hz * time.dt) (dt = {dt:g} s)"),
    ):
        if round(ratio) >= 1 and abs(ratio - round(ratio)) <= PERIOD_RTOL * ratio:
            continue
        value = getattr(plant, key)
        origin = "" if key in given else "the default "
        raise ScenarioError.at(
            source, f"plant.{key}", f"expected {what} to be a positive integer, got {ratio:.6g} ({origin}{value:g} Hz)"
        )


def _check_motion_model(data: Mapping[str, Any], sections: Mapping[str, Any], source: str) -> None:
    """The unicycle model runs on wheel encoders and a body-frame lidar: only the MuJoCo diffdrive has them."""
    plant = sections["plant"]
    if sections["estimator"].motion_model != "unicycle" or (plant.kind, plant.robot) == ("mujoco", "diffdrive"):
        return
    raise ScenarioError.at(
        source,
        "estimator.motion_model",
        '"unicycle" needs wheel encoders: expected plant.kind = "mujoco" and plant.robot = "diffdrive", '
        f'got plant.kind = "{plant.kind}", plant.robot = "{plant.robot}"',
    )


# Rules that involve more than one section; a later section adds its own here.
_CROSS_CHECKS: tuple[Callable[[Mapping[str, Any], Mapping[str, Any], str], None], ...] = (
    _check_measurement_period,
    _check_plant_rates,
    _check_motion_model,
)


def _parse(data: Any, source: str, path: Path | None, label: str = "<scenario>") -> Scenario:
    if not isinstance(data, Mapping):
        raise ScenarioError.at(source, "", f"expected a table at the top level, got {_describe(data)}")
    for k in data:
        if k not in _ALL_TOP:
            raise _unknown(source, "", k, _ALL_TOP)
    top = _read_table({k: data[k] for k in _TOP_KEYS if k in data}, _TOP_KEYS, "", source)
    sections = {name: _read_section(data, name, section, source) for name, section in _SECTIONS.items()}
    if "agents" not in data:
        raise ScenarioError.at(source, "agents", f"missing required key (expected {_AGENTS_EXPECTS})")
    agents = _read_agents(data["agents"], source)
    for check in _CROSS_CHECKS:
        check(data, sections, source)
    return Scenario(
        path=path,
        name=top["name"],
        description=top.get("description", ""),
        agents=agents,
        label=label,
        **sections,
    )


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate scenario data (as ``tomllib`` returns it) and build a :class:`Scenario`.

    Parameters
    ----------
    data : mapping
        Top-level table of a scenario file. Arrays may be lists, tuples or 1-D numpy arrays.
    source : str
        Name that starts error messages, usually the file name; kept as ``Scenario.label``.

    Returns
    -------
    Scenario
        With ``path=None``.

    Raises
    ------
    ScenarioError
        On the first violation of the contract, naming ``source`` and the key.
    """
    return _parse(data, source, None, source)


_TOML_LOCATION = re.compile(r"\(at line (\d+), column \d+\)$")


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario file.

    Parameters
    ----------
    path : str or Path
        The file; kept as given in ``Scenario.path``.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        If the file is missing or unreadable (message starts with ``path``), is not valid TOML (starts
        with the file name and ``line N``), or violates the contract (file name and key).
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such scenario file", source=str(path)) from None
    except IsADirectoryError:
        raise ScenarioError(f"{path}: is a directory, not a scenario file", source=str(path)) from None
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read scenario file ({e.strerror})", source=str(path)) from None
    source = p.name
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ScenarioError.at(source, f"line {line}", "not UTF-8 text (TOML files must be UTF-8)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        message = str(e)
        # Python 3.11's TOMLDecodeError has no lineno attribute; the position is only in the message.
        m = _TOML_LOCATION.search(message)
        line = int(m.group(1)) if m else max(1, len(text.splitlines()))  # "(at end of document)"
        raise ScenarioError.at(source, f"line {line}", f"TOML syntax error: {message}") from None
    return _parse(data, source, p)
