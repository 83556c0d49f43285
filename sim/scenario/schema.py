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

The validator is table-driven: each section is a row of :data:`_SECTIONS` (a dataclass of
``sim/scenario/config.py`` plus a schema of key -> reader); a reader checks type and range and returns the
value. A new section ([lidar], [montecarlo], ...) is a frozen dataclass in ``config.py`` (with its
defaults, written nowhere else), a row in :data:`_SECTIONS` and a field of :class:`Scenario`. Rules that
involve more than one key (``measurement_period`` a multiple of ``dt``, the unicycle model needing the
diffdrive robot, ...) are the functions of :data:`_CROSS_CHECKS`, and live nowhere else.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import re
import sys
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from control import plugins
from control import registry as control_registry
from control.graphs import chained_to_leaders
from estimator import registry
from sim.plants.mujoco.config import ARENAS, ROBOTS
from sim.scenario.config import (
    COORDINATE_LIMIT,
    FAILURE_MODES,
    MIN_AGENTS,
    NUM_IN_NEIGHBORS,
    NUM_LEADERS,
    PERIOD_RTOL,
    PLANTS,
    ROLES,
    SECTIONS,
    TRAJECTORIES,
    AgentSpec,
    ControlConfig,
    EstimatorConfig,
    Failure,
    FaultsConfig,
    Gains,
    GpsOutage,
    LeadersConfig,
    NoiseConfig,
    PlantConfig,
    SafetyConfig,
    Scenario,
    ScenarioError,
    SensorConfig,
    TimeConfig,
)

__all__ = ["load_scenario", "parse_scenario"]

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
        return f"integer {_render(v)}"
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
    elif isinstance(v, numbers.Integral):
        text = _int_text(int(v))
    elif isinstance(v, numbers.Real):
        text = repr(float(v))
    elif isinstance(v, list | tuple | np.ndarray):
        text = "[" + ", ".join(_render(x, limit) for x in v) + "]"
    elif isinstance(v, Mapping):
        text = "{" + ", ".join(f"{k} = {_render(x, limit)}" for k, x in v.items()) + "}"
    else:
        text = str(v)
    text = " ".join(text.splitlines())  # a string value with a line break must not break the one-line rule
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _int_text(v: int) -> str:
    try:
        return str(v)
    except ValueError:  # more digits than sys.get_int_max_str_digits() allows converting
        return f"{'-' if v < 0 else ''}an integer of about {int(abs(v).bit_length() * math.log10(2))} digits"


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


def _each(read: Callable[[Any], Any], v: Any) -> list[Any]:
    """``read`` every element of the array ``v``; an element's error names its index (``[k]``)."""
    out = []
    for k, x in enumerate(v):
        try:
            out.append(read(x))
        except _Invalid as e:
            raise _Invalid(e.detail, at=f"[{k}]{e.at}") from None
    return out


@dataclass(frozen=True)
class _Number:
    """A finite number (an integer is accepted), optionally bounded."""

    above: float | None = None  # strict lower bound
    at_least: float | None = None  # inclusive lower bound
    unit: str = ""
    below: float | None = None  # strict upper bound
    at_most: float | None = None  # inclusive upper bound
    magnitude: float | None = None  # inclusive bound on the absolute value (its own message)

    @property
    def expects(self) -> str:
        bound = f" > {self.above:g}" if self.above is not None else ""
        bound += f" >= {self.at_least:g}" if self.at_least is not None else ""
        bound += f"{' and' if bound else ''} < {self.below:g}" if self.below is not None else ""
        bound += f"{' and' if bound else ''} <= {self.at_most:g}" if self.at_most is not None else ""
        return f"a finite number{bound}{_unit(self.unit)}"

    def __call__(self, v: Any) -> float:
        if not _is_number(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        try:
            x = float(v)
        except OverflowError:  # an integer beyond the largest float (tomllib reads integers of any size)
            x = math.inf
        if not math.isfinite(x):  # TOML has nan and inf literals
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        if (
            (self.above is not None and not x > self.above)
            or (self.at_least is not None and x < self.at_least)
            or (self.below is not None and not x < self.below)
            or (self.at_most is not None and x > self.at_most)
        ):
            raise _Invalid(f"expected {self.expects}, got {_render(v)}")
        if self.magnitude is not None and abs(x) > self.magnitude:
            raise _Invalid(
                f"expected a number of magnitude at most {self.magnitude:g}{_unit(self.unit)}, got {_render(v)}"
            )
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
class _EstimatorKind:
    """An estimator kind: a name of the registry, or a ``package.module:factory`` plug-in, imported and checked
    here (``estimator/registry.py``), so that ``cdcl check`` refuses one that ``cdcl run`` could not make."""

    @property
    def expects(self) -> str:
        return "one of " + ", ".join(f'"{c}"' for c in registry.names()) + ' or a plug-in "package.module:factory"'

    def __call__(self, v: Any) -> str:
        if not isinstance(v, str):
            raise _Invalid(f"expected a string, {self.expects}, got {_describe(v)}")
        try:
            registry.get(v)
        except registry.RegistryError as err:
            if plugins.is_plugin(v):
                raise _Invalid(str(err)) from None
            raise _Invalid(f"expected {self.expects}, got {_render(v)}") from None
        return v


@dataclass(frozen=True)
class _FollowerLaw:
    """A follower law: a name of the control-law registry or a ``package.module:factory`` plug-in, imported and
    checked here (``control/registry.py``)."""

    @property
    def expects(self) -> str:
        return ("one of " + ", ".join(f'"{c}"' for c in control_registry.names())
                + ' or a plug-in "package.module:factory"')  # fmt: skip

    def __call__(self, v: Any) -> str:
        if not isinstance(v, str):
            raise _Invalid(f"expected a string, {self.expects}, got {_describe(v)}")
        try:
            control_registry.get(v)
        except control_registry.ControlLawError as err:
            if plugins.is_plugin(v):
                raise _Invalid(str(err)) from None
            raise _Invalid(f"expected {self.expects}, got {_render(v)}") from None
        return v


# TOML integers are 64-bit signed (TOML 1.0, "Integer"); tomllib reads any size, and ids go into int64 arrays.
_INT64_MAX = 2**63 - 1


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
            raise _Invalid(f"expected {self.expects}, got {_render(v)}")
        if v > _INT64_MAX:
            raise _Invalid(f"expected {self.expects} that fits in 64 bits, got {_render(v)}")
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
            raise _Invalid(f"expected {self.expects}, got {_render(v)}")
        if v > _INT64_MAX:
            raise _Invalid(f"expected {self.expects} that fits in 64 bits, got {_render(v)}")
        return int(v)


@dataclass(frozen=True)
class _IdList:
    """An array of agent ids; graph rules (count, distinct, existing) are checked with all agents known."""

    expects: str = "an array of agent ids"

    def __call__(self, v: Any) -> tuple[int, ...]:
        if not _is_array(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        return tuple(_each(_AgentId(), v))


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
        return _each(_Number(unit=self.unit, magnitude=COORDINATE_LIMIT), v)

    def __call__(self, v: Any) -> NDArray[np.float64]:
        if self.count is None:
            return np.array(self._pair(v))
        if not _is_array(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        if len(v) != self.count:
            raise _Invalid(f"expected {self.expects}, got {len(v)}")
        return np.array(_each(self._pair, v))


@dataclass(frozen=True)
class _Interval:
    """A number ``x`` (read as ``[x, x]``) or an interval ``[min, max]`` of numbers with ``min <= max``."""

    at_least: float = 0.0
    unit: str = ""

    @property
    def expects(self) -> str:
        return f"a number >= {self.at_least:g}{_unit(self.unit)} or [min, max] with {self.at_least:g} <= min <= max"

    def __call__(self, v: Any) -> tuple[float, float]:
        bound = _Number(at_least=self.at_least, unit=self.unit)
        if _is_number(v):
            try:
                x = bound(v)
            except _Invalid:
                raise _Invalid(f"expected {self.expects}, got {_describe(v)}") from None
            return (x, x)
        if not _is_array(v) or len(v) != 2:
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        ends = _each(bound, v)
        if ends[0] > ends[1]:
            raise _Invalid(f"expected {self.expects}, got {_render(v)} (min > max)")
        return (ends[0], ends[1])


@dataclass(frozen=True)
class _Records:
    """An array of inline tables ``[{key = value, ...}, ...]``, each read by ``keys`` into ``build``."""

    build: type
    keys: Mapping[str, _Key]

    @property
    def expects(self) -> str:
        return "an array of tables {" + ", ".join(self.keys) + "}"

    def __call__(self, v: Any) -> tuple[Any, ...]:
        if not _is_array(v):
            raise _Invalid(f"expected {self.expects}, got {_describe(v)}")
        out = []
        for k, table in enumerate(v):
            if not isinstance(table, Mapping):
                raise _Invalid(f"expected a table {{{', '.join(self.keys)}}}, got {_describe(table)}", at=f"[{k}]")
            for key in table:
                if key not in self.keys:
                    detail = f"unknown key {str(key)!r} (expected one of: {', '.join(self.keys)})"
                    raise _Invalid(detail, at=f"[{k}].{key}")
            values = {}
            for key, row in self.keys.items():
                if key not in table:
                    if row.required:
                        raise _Invalid(f"missing required key (expected {row.read.expects})", at=f"[{k}].{key}")
                    continue
                try:
                    values[key] = row.read(table[key])
                except _Invalid as e:
                    raise _Invalid(e.detail, at=f"[{k}].{key}{e.at}") from None
            out.append(self.build(**values))
        return tuple(out)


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
            "kind": _Key(_EstimatorKind()),
            "initial_position_std": _Key(_Number(above=0.0, unit="m")),
            "initial_velocity_std": _Key(_Number(above=0.0, unit="m/s")),
            "gating": _Key(_Bool()),
            "gate_probability": _Key(_Number(above=0.0, below=1.0)),
            "motion_model": _Key(_Text(registry.MOTION_MODELS)),
            "initial_heading_std": _Key(_Number(above=0.0, unit="rad")),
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
    "faults": _Section(
        FaultsConfig,
        {
            "dropout_probability": _Key(_Number(at_least=0.0, below=1.0)),
            "burst_enter_probability": _Key(_Number(at_least=0.0, below=1.0)),
            "burst_exit_probability": _Key(_Number(above=0.0, at_most=1.0)),
            "latency_s": _Key(_Interval(unit="s")),
            "broadcast_loss_probability": _Key(_Number(at_least=0.0, below=1.0)),
            "broadcast_delay_s": _Key(_Number(at_least=0.0, unit="s")),
            "communication_range_m": _Key(_Number(above=0.0, unit="m")),
            "broadcast_input_change_std": _Key(_Number(at_least=0.0, unit="m/s^2")),
            "gps_outages": _Key(
                _Records(
                    GpsOutage,
                    {
                        "agent": _Key(_AgentId(), required=True),
                        "start_s": _Key(_Number(at_least=0.0, unit="s"), required=True),
                        "end_s": _Key(_Number(above=0.0, unit="s"), required=True),
                    },
                )
            ),
            "failures": _Key(
                _Records(
                    Failure,
                    {
                        "agent": _Key(_AgentId(), required=True),
                        "time_s": _Key(_Number(at_least=0.0, unit="s"), required=True),
                        "mode": _Key(_Text(FAILURE_MODES), required=True),
                    },
                )
            ),
            "reconfigure": _Key(_Bool()),
        },
        required=False,
    ),
    "control": _Section(
        ControlConfig,
        {"follower_law": _Key(_FollowerLaw())},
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
assert tuple(_SECTIONS) == SECTIONS, "the schema has one row per section of Scenario, in its field order"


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


def read_agents(raw: Any, source: str) -> tuple[AgentSpec, ...]:
    """Read ``[[agents]]``: per-entry schema, role rules, unique ids, then the two graphs."""
    if not _is_array(raw) or not all(isinstance(a, Mapping) for a in raw):
        raise ScenarioError.at(source, "agents", f"expected {_AGENTS_EXPECTS}, got {_describe(raw)}")
    agents: list[AgentSpec] = []
    first_index: dict[int, int] = {}
    for index, table in enumerate(raw):
        path = f"agents[{index}]"
        # The id makes every later message about this entry easier to act on; it may itself be invalid.
        raw_id = table.get("id")
        tag = f" (agent {raw_id})" if _is_integer(raw_id) and 1 <= raw_id <= _INT64_MAX else ""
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


def _whole(ratio: float) -> bool:
    """``ratio`` is a positive integer, but for float rounding (False for inf: 1e308 / 0.1, 0.1 / 5e-324)."""
    return math.isfinite(ratio) and round(ratio) >= 1 and abs(ratio - round(ratio)) <= PERIOD_RTOL * ratio


def _check_measurement_period(data: Mapping[str, Any], sections: Mapping[str, Any], source: str) -> None:
    """Measurements arrive on control steps, so their period must be a whole number of steps.

    A period shorter than one step is the period's fault, unless the step is not even shorter than the
    manoeuvre (``dt = 100`` with T = 12 s): then ``time.dt`` is the value to fix.
    """
    timing = sections["time"]
    dt, period = timing.dt, sections["noise"].measurement_period
    steps = period / dt
    if _whole(steps):
        return
    if steps < 1 and dt >= timing.travel_time:
        raise ScenarioError.at(
            source,
            "time.dt",
            f"expected a sample time shorter than time.travel_time = {timing.travel_time:g} [s] and at most "
            f"noise.measurement_period = {period:g} [s], got {dt:g}",
        )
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
    scan = plant.lidar_rate_hz * dt  # 0.0 when the product underflows (5e-324 Hz)
    for key, ratio, what in (
        ("control_rate_hz", dt * plant.control_rate_hz, f"time.dt * control_rate_hz (dt = {dt:g} s)"),
        (
            "physics_rate_hz",
            plant.physics_rate_hz / plant.control_rate_hz,
            f"physics_rate_hz / control_rate_hz (control_rate_hz = {plant.control_rate_hz:g} Hz)",
        ),
        ("lidar_rate_hz", 1.0 / scan if scan else math.inf, f"1 / (lidar_rate_hz * time.dt) (dt = {dt:g} s)"),
    ):
        if _whole(ratio):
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


def _check_filter_noise(data: Mapping[str, Any], sections: Mapping[str, Any], source: str) -> None:
    """A filter models the lidar noise: its R must be positive definite (``truth`` needs no noise model)."""
    if not _capabilities(sections).needs_measurements:
        return
    noise = sections["noise"]
    for key in ("range_std", "azimuth_std"):
        if getattr(noise, key) <= 0:
            raise ScenarioError.at(
                source,
                f"noise.{key}",
                f"the {sections['estimator'].kind} filter models this noise: expected > 0, got {getattr(noise, key):g} "
                "(to simulate exact sensors, keep the model and run with --noise off)",
            )


def localizable(agents: tuple[AgentSpec, ...], kind: str, motion_model: str = "double_integrator") -> NDArray[np.bool_]:
    """(N,) bool in ``agents`` order: the ``kind`` filter can localise the agent from the leaders' GPS.

    A leader always can. A follower can when a chain of ``measures`` leads from it to a leader; for a filter
    whose update also corrects the target (``Capabilities.corrects_target``), a chain in either direction will do.
    """
    row = {a.id: k for k, a in enumerate(agents)}
    observer = np.array([row[a.id] for a in agents for _ in a.measures], dtype=np.int64)
    target = np.array([row[j] for a in agents for j in a.measures], dtype=np.int64)
    leaders = np.array([row[a.id] for a in agents if a.role == "leader"], dtype=np.int64)
    both = registry.get(kind).capabilities(motion_model).corrects_target
    return chained_to_leaders(len(agents), leaders, observer, target, both)


def check_localization(agents: tuple[AgentSpec, ...], sections: Mapping[str, Any], source: str) -> None:
    """Every follower's position must be observable by the filter: a chain of measurements to a leader."""
    kind, model = sections["estimator"].kind, sections["estimator"].motion_model
    able = _capabilities(sections)
    if not able.needs_measurements:
        return
    lost = [a for a, ok in zip(agents, localizable(agents, kind, model), strict=True) if not ok]
    if not lost:
        return
    shown = ", ".join(str(a.id) for a in lost[:8]) + (f" and {len(lost) - 8} more" if len(lost) > 8 else "")
    way = "either way " if able.corrects_target else ""
    raise ScenarioError.at(
        source,
        f"{lost[0].key}.measures",
        f"the {kind} filter cannot localise follower(s) {shown}: no chain of measurements links them {way}to a "
        f"leader, so their estimates would drift without bound; expected each follower to measure a leader or a "
        f'follower that does (or estimator.kind = "{registry.reference_name()}")',
    )


def _capabilities(sections: Mapping[str, Any]) -> registry.Capabilities:
    """What the section's estimator kind can do for its motion model (checked by :func:`_check_estimator_model`)."""
    est = sections["estimator"]
    return registry.get(est.kind).capabilities(est.motion_model)


def _check_estimator_model(data: Mapping[str, Any], sections: Mapping[str, Any], source: str) -> None:
    """The estimator kind has a filter for the motion model asked for (a plug-in may run only one)."""
    est = sections["estimator"]
    kind = registry.get(est.kind)
    if est.motion_model not in kind.motion_models:
        raise ScenarioError.at(
            source, "estimator.motion_model",
            f'estimator.kind = "{est.kind}" runs the {" and ".join(kind.motion_models)} motion model(s), got '
            f'"{est.motion_model}"',
        )  # fmt: skip


# Rules that involve more than one section; a later section adds its own here.
_CROSS_CHECKS: tuple[Callable[[Mapping[str, Any], Mapping[str, Any], str], None], ...] = (
    _check_measurement_period,
    _check_plant_rates,
    _check_motion_model,
    _check_estimator_model,
    _check_filter_noise,
)


def _able(capability: str) -> list[str]:
    """The registered kinds whose double-integrator filter has ``capability``, for messages."""
    return [n for n in registry.names() if getattr(registry.get(n).capabilities("double_integrator"), capability)]


def _check_faults(
    data: Mapping[str, Any], agents: tuple[AgentSpec, ...], sections: Mapping[str, Any], source: str
) -> None:
    """[faults]: scheduled agents exist and have the right role, windows are ordered, each fault has a filter
    it acts on (latency needs one that re-runs late measurements, broadcasts one that fuses them)."""
    faults, kind = sections["faults"], sections["estimator"].kind
    given = data.get("faults", {})
    role = {a.id: a.role for a in agents}
    timing = sections["time"]
    length = timing.travel_time + timing.settle_time  # the run's length [s]
    run = f"time.travel_time + time.settle_time = {length:g} [s]"
    unicycle = sections["estimator"].motion_model == "unicycle"
    for key, value in (("latency_s", faults.latency_s[1]), ("broadcast_delay_s", faults.broadcast_delay_s)):
        if value >= length:
            raise ScenarioError.at(source, f"faults.{key}", f"expected less than the run's length {run}, got {value:g}")
    broadcasting = bool(faults.broadcast_loss_probability or faults.broadcast_delay_s or faults.communication_range_m)
    if unicycle and (faults.latency_s[1] > 0 or broadcasting):
        key = "latency_s" if faults.latency_s[1] > 0 else "broadcast_*"
        raise ScenarioError.at(
            source, f"faults.{key}",
            'not modelled by the unicycle filters (estimator.motion_model = "unicycle"); expected the '
            '"double_integrator" model',
        )  # fmt: skip
    able = _capabilities(sections)
    if faults.failures and faults.reconfigure and not able.exposes_innovations:
        what = f'estimator.kind = "{kind}"' if not unicycle else 'estimator.motion_model = "unicycle"'
        raise ScenarioError.at(
            source, "faults.reconfigure",
            f"detection reads a filter's innovations, and {what} reports none: nothing would be detected or "
            "reconfigured; expected a double-integrator filter, or reconfigure = false",
        )  # fmt: skip
    if faults.burst_enter_probability > 0 and "burst_exit_probability" not in given:
        raise ScenarioError.at(
            source, "faults.burst_exit_probability",
            "missing: bursts are on (burst_enter_probability > 0), so give the probability in (0, 1] that a "
            "burst ends at each measurement time",
        )  # fmt: skip
    if faults.latency_s[1] > 0 and not able.replays_late:
        raise ScenarioError.at(
            source, "faults.latency_s",
            f"late measurements are re-run by the {', '.join(_able('replays_late'))} filters only; got "
            f'estimator.kind = "{kind}"',
        )  # fmt: skip
    for key in ("broadcast_loss_probability", "broadcast_delay_s", "communication_range_m"):
        if getattr(faults, key) and not able.fuses_broadcasts:  # 0 and None inject nothing
            raise ScenarioError.at(
                source, f"faults.{key}",
                f"broadcasts are fused by the {', '.join(_able('fuses_broadcasts'))} filters only; got "
                f'estimator.kind = "{kind}"',
            )  # fmt: skip
    for k, outage in enumerate(faults.gps_outages):
        at = f"faults.gps_outages[{k}]"
        if role.get(outage.agent) != "leader":
            found = "no such agent" if outage.agent not in role else "a follower"
            raise ScenarioError.at(source, f"{at}.agent", f"expected a leader's id, got {outage.agent} ({found})")
        if not outage.end_s > outage.start_s:
            raise ScenarioError.at(
                source, f"{at}.end_s", f"expected > start_s = {outage.start_s:g} [s], got {outage.end_s:g}"
            )
        if outage.start_s >= length:
            raise ScenarioError.at(
                source, f"{at}.start_s", f"expected a time within the run, before {run}, got {outage.start_s:g}"
            )
        for j, other in enumerate(faults.gps_outages[:k]):
            if other.agent == outage.agent and outage.start_s < other.end_s and other.start_s < outage.end_s:
                raise ScenarioError.at(
                    source, f"{at}.start_s",
                    f"overlaps faults.gps_outages[{j}] of the same leader {outage.agent} "
                    f"([{other.start_s:g}, {other.end_s:g}) s): merge them into one window",
                )  # fmt: skip
    failed: dict[int, int] = {}
    for k, failure in enumerate(faults.failures):
        at = f"faults.failures[{k}].agent"
        if failure.agent not in role:
            raise ScenarioError.at(source, at, f"expected an agent id, got {failure.agent} (no such agent)")
        if failure.agent in failed:
            raise ScenarioError.at(
                source, at, f"agent {failure.agent} already fails in faults.failures[{failed[failure.agent]}]"
            )
        failed[failure.agent] = k
        if failure.time_s >= length:
            raise ScenarioError.at(
                source, f"faults.failures[{k}].time_s",
                f"expected a time within the run, before {run}, got {failure.time_s:g}",
            )  # fmt: skip
        if faults.reconfigure and role[failure.agent] == "leader":
            raise ScenarioError.at(
                source, at,
                f"reconfigure = true excludes failed followers only; agent {failure.agent} is a leader (the "
                "leading triangle has no replacement)",
            )  # fmt: skip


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
    agents = read_agents(data["agents"], source)
    for check in _CROSS_CHECKS:
        check(data, sections, source)
    check_localization(agents, sections, source)
    _check_faults(data, agents, sections, source)
    return Scenario(
        path=path,
        name=top["name"],
        description=top.get("description", ""),
        agents=agents,
        label=label,
        **sections,
    )


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>", *, path: Path | None = None) -> Scenario:
    """Validate scenario data (as ``tomllib`` returns it) and build a :class:`Scenario`.

    Parameters
    ----------
    data : mapping
        Top-level table of a scenario file. Arrays may be lists, tuples or 1-D numpy arrays.
    source : str
        Name that starts error messages, usually the file name; kept as ``Scenario.label``.
    path : Path, optional
        The file the data came from, kept as ``Scenario.path`` (``Scenario.replace`` passes it on).

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        On the first violation of the contract, naming ``source`` and the key.
    """
    return _parse(data, source, path, source)


def revise(scenario: Scenario, **changes: Any) -> Scenario:
    """A copy of ``scenario`` with some fields replaced, validated again like a file.

    For example ``revise(s, time=dataclasses.replace(s.time, travel_time=T))`` for a ``--travel-time``
    override. The result goes through :func:`parse_scenario`, so an invalid change (a negative travel time,
    an in-neighbour that does not exist) raises :class:`ScenarioError` instead of running.
    """
    changed = dataclasses.replace(scenario, **changes)
    return parse_scenario(changed.to_dict(), changed.source, path=changed.path)


_TOML_LOCATION = re.compile(r"\(at line (\d+), column \d+\)$")
_DIGITS = re.compile(r"[0-9A-Fa-f_]+")


def _longest_number(line: str) -> int:
    """Digits in the longest run of (hexadecimal) digits of ``line``, underscores not counted."""
    return max((len(m[0]) - m[0].count("_") for m in _DIGITS.finditer(line)), default=0)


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
    except ValueError as e:  # tomllib's int() refuses a literal of more than sys.get_int_max_str_digits() digits
        limit = sys.get_int_max_str_digits()
        line = next((k for k, t in enumerate(text.splitlines(), 1) if _longest_number(t) > limit), None)
        if line is None:
            raise ScenarioError.at(source, "line 1", f"TOML syntax error: {e}") from None
        raise ScenarioError.at(
            source, f"line {line}", f"an integer literal of more than {limit} digits (TOML integers are 64-bit)"
        ) from None
    except RecursionError:  # tomllib reads nested arrays and inline tables recursively
        lines = text.splitlines() or [""]
        line = max(range(len(lines)), key=lambda k: lines[k].count("[") + lines[k].count("{")) + 1
        raise ScenarioError.at(source, f"line {line}", "arrays or inline tables nested too deeply to read") from None
    return _parse(data, source, p)
