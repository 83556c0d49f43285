"""Estimator kinds: each name maps to its family, what it can do, and its factory for each motion model.

The one place that knows which filters exist. The scenario schema asks it which kinds are valid and what
each needs (a noise model, chains of measurements one way or both ways); the run's composition asks it for the
filter; faults, ``cdcl check`` and the recording ask it what a filter can do (re-run late measurements, fuse
broadcasts, expose innovations, keep a covariance). No list of kind names lives anywhere else.

A user's own filter joins without editing the package, two ways:

- named in a scenario as ``estimator.kind = "package.module:factory"``, imported on first use (also in each
  worker process of a study, which imports it by the same name);
- registered from Python with :func:`register` (``sim.register_estimator``) under a short name.

The factory is called with one :class:`FilterContext` and returns an object of the
:class:`~estimator.base.Estimator` protocol. What it can do is read from an optional ``capabilities``
attribute of the factory (a :class:`Capabilities`; by default it corrects the observer only, keeps a
covariance and has none of the optional abilities), and which motion models it handles from an optional
``motion_models`` attribute (by default the paper's ``double_integrator``).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control import plugins
from estimator.base import Estimator
from estimator.noise import NoiseModel

MOTION_MODELS = ("double_integrator", "unicycle")  # what a filter assumes of each robot's motion
FAMILIES = ("central", "per_agent", "reference", "user")
DEFAULT_KIND = "joint"  # the paper's filter: a scenario without estimator.kind runs it
# The NIS gate of every filter unless a scenario or caller says otherwise: episodes ([estimator]
# gate_probability) and real-data replays (cdcl mrclam) alike.
DEFAULT_GATE_PROBABILITY = 0.9999
# "package.module:factory" (dotted Python identifiers on both sides of one colon)


class RegistryError(ValueError):
    """A kind that is not registered, a plug-in that cannot be imported or has the wrong shape (one line)."""


@dataclass(frozen=True)
class Capabilities:
    """What a filter can do, beyond the :class:`~estimator.base.Estimator` protocol.

    Attributes
    ----------
    corrects_target : bool
        A relative update corrects the measured agent as well as the observer (the filter holds their
        cross-covariance), so a follower is localisable when a chain of measurements in either direction links
        it to a leader; otherwise the chain must lead from the observer to a leader.
    replays_late : bool
        It can be rewound and re-run from the step a late measurement was taken (``estimator/replay.py``'s
        ``Rewindable``): ``[faults] latency_s`` needs it.
    fuses_broadcasts : bool
        It fuses its neighbours' broadcast estimates, so that their loss, delay and range matter
        (``[faults] broadcast_*``); it accepts ``broadcast_horizon_steps`` and ``broadcast_input_change_std``.
    exposes_innovations : bool
        It keeps the normalized innovations of its last update (``innovations``), for NIS fault detection.
    keeps_covariance : bool
        Its ``Estimate.P`` is a covariance (NEES, covariance ellipses); False: P is NaN.
    needs_measurements : bool
        False only for the reference that is handed the full state instead of sensor readings (``truth``):
        it needs no noise model and no localization graph.
    """

    corrects_target: bool = False
    replays_late: bool = False
    fuses_broadcasts: bool = False
    exposes_innovations: bool = False
    keeps_covariance: bool = True
    needs_measurements: bool = True


@dataclass(frozen=True)
class FilterContext:
    """Everything a factory needs to make the filter of one run.

    Attributes
    ----------
    kind : str
        The kind asked for (a registered name, or the ``module:factory`` of a plug-in).
    n_agents : int
        N, the agents; rows 0..N-1 in the scenario's id order.
    leader_index, follower_index : (L,), (N-L,) int
        Rows of the agents with GPS (the three leaders, then any anchors: ``Formation.gps_index``; the filters
        treat them all as leaders) and of the followers.
    dt : float
        Control step, in seconds.
    noise : NoiseModel
        The noise the filter models, its initial uncertainty and its gate.
    measures : dict of int to tuple of int
        Observer row -> the rows it measures (range and azimuth), the localization graph.
    motion_model : str
        One of :data:`MOTION_MODELS`.
    geometry : estimator.diffdrive.DiffDriveGeometry or None
        The robots' geometry, for the unicycle model (None otherwise).
    broadcast_horizon_steps : int
        Past broadcasts a per-agent filter keeps (``[faults] broadcast_*``; 0: the fault-free filter).
    broadcast_input_change_std : float or None
        Bound on a neighbour's command change between broadcasts, in m/s^2 per step (with a horizon only).
    """

    kind: str
    n_agents: int
    leader_index: NDArray[np.int64]
    follower_index: NDArray[np.int64]
    dt: float
    noise: NoiseModel
    measures: Mapping[int, tuple[int, ...]] = field(default_factory=dict)
    motion_model: str = "double_integrator"
    geometry: Any = None
    broadcast_horizon_steps: int = 0
    broadcast_input_change_std: float | None = None


Factory = Callable[[FilterContext], Estimator]


@dataclass(frozen=True)
class Variant:
    """A kind's filter for one motion model: its factory and what that filter can do."""

    factory: Factory
    capabilities: Capabilities


@dataclass(frozen=True)
class EstimatorKind:
    """One registered kind.

    Attributes
    ----------
    name : str
        What a scenario's ``estimator.kind`` says.
    family : str
        ``"central"`` (one filter over every follower: a central computer), ``"per_agent"`` (one filter per
        follower, fused with its neighbours' broadcasts), ``"reference"`` (the exact state) or ``"user"``.
    variants : dict of str to Variant
        Motion model -> its factory (:class:`FilterContext` -> Estimator) and capabilities; the keys are the
        models the kind runs.
    summary : str
        One line for ``--help`` and the docs.
    """

    name: str
    family: str
    variants: Mapping[str, Variant]
    summary: str = ""

    @property
    def motion_models(self) -> tuple[str, ...]:
        return tuple(self.variants)

    def capabilities(self, motion_model: str | None = None) -> Capabilities:
        """What the kind's filter for ``motion_model`` can do (None: its first model, the double integrator for
        every built-in kind); RegistryError when it has none for that model."""
        return self._variant(self.motion_models[0] if motion_model is None else motion_model).capabilities

    def make(self, context: FilterContext) -> Estimator:
        """The filter of one run; RegistryError when the kind does not run ``context.motion_model``."""
        return self._variant(context.motion_model).factory(context)

    def _variant(self, motion_model: str) -> Variant:
        variant = self.variants.get(motion_model)
        if variant is None:
            raise RegistryError(
                f"estimator {self.name!r} runs the {' and '.join(self.motion_models)} motion model(s), "
                f"not {motion_model!r}"
            )
        return variant


_REGISTRY: dict[str, EstimatorKind] = {}


def register(kind: EstimatorKind, *, replace: bool = False) -> EstimatorKind:
    """Add ``kind`` under its name (a plain identifier); RegistryError if the name is taken (unless ``replace``)."""
    if not plugins.NAME.match(kind.name):
        raise RegistryError(f"estimator name {kind.name!r}: expected a plain identifier (letters, digits, _)")
    if kind.family not in FAMILIES:
        raise RegistryError(f"estimator {kind.name!r}: family {kind.family!r}, expected one of {', '.join(FAMILIES)}")
    unknown = [m for m in kind.variants if m not in MOTION_MODELS]
    if unknown or not kind.variants:
        raise RegistryError(f"estimator {kind.name!r}: motion models {unknown or 'none'}; expected some of "
                            f"{', '.join(MOTION_MODELS)}")  # fmt: skip
    if kind.name in _REGISTRY and not replace:
        raise RegistryError(f"estimator {kind.name!r} is registered already (pass replace=True to replace it)")
    _REGISTRY[kind.name] = kind
    return kind


def unregister(name: str) -> None:
    """Remove a kind registered from Python (the built-in kinds cannot be removed)."""
    if name in BUILT_IN_NAMES:
        raise RegistryError(f"estimator {name!r} is built in and cannot be unregistered")
    _REGISTRY.pop(name, None)


def names(motion_model: str | None = None) -> tuple[str, ...]:
    """The registered kinds, built-in first, in registration order; only those running ``motion_model`` if given."""
    return tuple(n for n, k in _REGISTRY.items() if motion_model is None or motion_model in k.variants)


def is_plugin(name: str) -> bool:
    """Whether ``name`` has the ``package.module:factory`` form of a plug-in named in a scenario."""
    return plugins.is_plugin(name)


def get(name: str) -> EstimatorKind:
    """The kind called ``name``: a registered one, or a ``package.module:factory`` plug-in (imported, checked).

    Raises
    ------
    RegistryError
        An unknown name, a module or attribute that cannot be imported, or a factory whose signature does not
        take one context argument.
    """
    if name in _REGISTRY:
        return _REGISTRY[name]
    if not isinstance(name, str) or not is_plugin(name):
        raise RegistryError(
            f"unknown estimator {name!r}; expected one of {', '.join(names())} or a plug-in 'package.module:factory'"
        )
    return plugin(name)


def plugin(spec: str) -> EstimatorKind:
    """The kind of the factory named ``package.module:factory`` (imported now; cached by the import system)."""
    try:
        factory = plugins.load_object(spec, "estimator")
    except plugins.PluginError as err:
        raise RegistryError(str(err)) from None
    capabilities = getattr(factory, "capabilities", Capabilities())
    models = getattr(factory, "motion_models", ("double_integrator",))
    return _user_kind(spec, factory, capabilities, models, f"estimator plug-in {spec!r}")


def _user_kind(name: str, factory: Any, capabilities: Any, motion_models: Any, what: str) -> EstimatorKind:
    try:
        plugins.check_callable(factory, what, "estimator", (None,), "one argument (a FilterContext)")
    except plugins.PluginError as err:
        raise RegistryError(str(err)) from None
    if not isinstance(capabilities, Capabilities):
        raise RegistryError(f"{what}: its capabilities are a {type(capabilities).__name__}, not an "
                            "estimator.registry.Capabilities")  # fmt: skip
    models = tuple(motion_models) if isinstance(motion_models, tuple | list) else ()
    if not models or any(m not in MOTION_MODELS for m in models):
        raise RegistryError(f"{what}: motion_models {motion_models!r}, expected some of {', '.join(MOTION_MODELS)}")
    doc = inspect.getdoc(factory)
    return EstimatorKind(name, "user", {m: Variant(factory, capabilities) for m in models},
                         doc.splitlines()[0] if doc else "")  # fmt: skip


def register_factory(
    name: str,
    factory: Factory,
    *,
    capabilities: Capabilities | None = None,
    motion_models: tuple[str, ...] = ("double_integrator",),
    replace: bool = False,
) -> EstimatorKind:
    """Register a user's filter ``factory`` (:class:`FilterContext` -> Estimator) under the short ``name``.

    ``capabilities`` default to the factory's own ``capabilities`` attribute, else :class:`Capabilities`().
    A study that runs in worker processes (``workers > 1``, Dask) imports the factory there by its module and
    name, so it must be importable (not a lambda, a local function or one defined in ``__main__``).
    """
    if capabilities is None:
        capabilities = getattr(factory, "capabilities", Capabilities())
    return register(_user_kind(name, factory, capabilities, motion_models, f"estimator {name!r}"), replace=replace)


def portable(name: str) -> tuple[str, str, tuple[str, ...], Capabilities] | None:
    """How a worker process gets a kind registered from Python: ``(name, "module:qualname" of its factory,
    motion models, capabilities)`` for :func:`restore`; None for a built-in kind or a plug-in spec, which every
    process knows by its name.

    Raises
    ------
    RegistryError
        When the factory cannot be imported by name (a lambda, a local function, one defined in ``__main__``).
    """
    if name in BUILT_IN_NAMES or is_plugin(name) or name not in _REGISTRY:
        return None
    kind = _REGISTRY[name]
    factories = {v.factory for v in kind.variants.values()}
    capabilities = {v.capabilities for v in kind.variants.values()}
    spec = plugins.importable_name(next(iter(factories))) if len(factories) == len(capabilities) == 1 else None
    if spec is None:
        raise RegistryError(
            f"estimator {name!r}: a study in worker processes imports its factory by module and name, and this one "
            "cannot be (a lambda, a local function, or defined in __main__); define it in a module, or run with "
            "workers=1"
        )
    return name, spec, kind.motion_models, next(iter(capabilities))


def restore(entry: tuple[str, str, tuple[str, ...], Capabilities]) -> None:
    """Register again, in a worker process, a kind that :func:`portable` described (nothing if it is known)."""
    name, spec, models, capabilities = entry
    known = _REGISTRY.get(name)
    if known is not None and {plugins.importable_name(v.factory) for v in known.variants.values()} == {spec}:
        return  # registered already with this factory (a worker's second job)
    try:
        factory = plugins.load_object(spec, "estimator")
    except plugins.PluginError as err:
        raise RegistryError(str(err)) from None
    register_factory(name, factory, capabilities=capabilities, motion_models=models, replace=True)


PROTOCOL_METHODS = ("reset", "predict", "update", "estimate", "stats")  # of estimator.base.Estimator


def protocol_gaps(estimator: Any) -> list[str]:
    """The methods of the :class:`~estimator.base.Estimator` protocol that ``estimator`` lacks (none: [])."""
    return [m for m in PROTOCOL_METHODS if not callable(getattr(estimator, m, None))]


def first_of_family(family: str) -> str:
    """The first registered kind of ``family`` (``"per_agent"``: the default of generated formations, whose
    filters scale to thousands of followers)."""
    return next(n for n, k in _REGISTRY.items() if k.family == family)


def reference_name() -> str:
    """The kind that is handed the exact state (the noise-free reference of ``cdcl tstar``)."""
    return next(n for n, k in _REGISTRY.items() if not k.capabilities().needs_measurements)


# --------------------------------------------------------------------------------------------------------------
# The built-in kinds


def _cooperative_ekf(context: FilterContext) -> Estimator:
    from estimator.double_integrator.ekf import CooperativeEKF

    return CooperativeEKF(
        context.kind, n_agents=context.n_agents, leader_index=context.leader_index,
        follower_index=context.follower_index, dt=context.dt, noise=context.noise, measures=context.measures,
    )  # fmt: skip


def _split_ci(context: FilterContext) -> Estimator:
    from estimator.double_integrator.split_ci import SplitCIFollowers

    broadcast: dict[str, Any] = {}
    if context.broadcast_horizon_steps:
        broadcast = {"broadcast_horizon_steps": context.broadcast_horizon_steps,
                     "broadcast_input_change_std": context.broadcast_input_change_std}  # fmt: skip
    return SplitCIFollowers(
        context.kind, n_agents=context.n_agents, leader_index=context.leader_index,
        follower_index=context.follower_index, dt=context.dt, noise=context.noise, **broadcast,
    )  # fmt: skip


def _unicycle(context: FilterContext) -> Estimator:
    from estimator.unicycle.followers import UnicycleEstimation

    if context.geometry is None:
        raise RegistryError("the unicycle motion model needs the robots' geometry (FilterContext.geometry)")
    return UnicycleEstimation(
        context.kind, context.geometry, context.leader_index, context.follower_index, noise=context.noise,
        measures=context.measures,
    )  # fmt: skip


def _truth(context: FilterContext) -> Estimator:
    from estimator.truth import TruthEstimator

    return TruthEstimator()


# The unicycle filters (estimator/unicycle/followers.py) re-run no late measurement, fuse no broadcast and keep
# no innovations; their joint kinds correct the target as the double-integrator ones do.
_UNICYCLE_ONE_WAY = Capabilities()
_UNICYCLE_BOTH_WAYS = Capabilities(corrects_target=True)


def _kind(name: str, family: str, double_integrator: tuple[Factory, Capabilities],
          unicycle: tuple[Factory, Capabilities] | None, summary: str) -> EstimatorKind:  # fmt: skip
    variants = {"double_integrator": Variant(*double_integrator)}
    if unicycle is not None:
        variants["unicycle"] = Variant(*unicycle)
    return EstimatorKind(name, family, variants, summary)


_JOINT = Capabilities(corrects_target=True, replays_late=True, exposes_innovations=True)
_PER_AGENT = Capabilities(fuses_broadcasts=True, exposes_innovations=True)
_REFERENCE = Capabilities(keeps_covariance=False, needs_measurements=False)
BUILT_IN = (
    _kind("joint", "central", (_cooperative_ekf, _JOINT), (_unicycle, _UNICYCLE_BOTH_WAYS),
          "one EKF over every follower with all cross-covariances (the paper's; a central computer)"),
    _kind("decentralized", "per_agent", (_split_ci, _PER_AGENT),
          (_unicycle, _UNICYCLE_ONE_WAY),
          "split covariance intersection: one filter per follower, fusing its neighbours' broadcasts"),
    _kind("ci", "per_agent", (_split_ci, _PER_AGENT), (_unicycle, _UNICYCLE_ONE_WAY),
          "covariance intersection: one filter per follower, every part treated as dependent"),
    _kind("joint_sparse", "central", (_cooperative_ekf, _JOINT), (_unicycle, _UNICYCLE_BOTH_WAYS),
          "the joint EKF keeping only the cross-covariances of measured pairs"),
    _kind("naive", "central", (_cooperative_ekf, Capabilities(replays_late=True, exposes_innovations=True)),
          (_unicycle, _UNICYCLE_ONE_WAY), "the joint EKF ignoring cross-covariances (overconfident on purpose)"),
    _kind("truth", "reference", (_truth, _REFERENCE), (_truth, _REFERENCE),
          "the exact state: a reference without sensors (the paper's noise-free case)"),
)  # fmt: skip
BUILT_IN_NAMES = tuple(k.name for k in BUILT_IN)
for _built_in in BUILT_IN:
    register(_built_in)


# --------------------------------------------------------------------------------------------------------------
# Robot-pose filters of a real-data replay (``cdcl mrclam``): the robots' own poses (x, y, heading) from wheel
# odometry, landmarks and robot-to-robot measurements; the same kinds of the unicycle family, and dead reckoning.


def _pose_cl(kind: str, n_robots: int, landmarks: Any, landmark_cov: Any, gate_probability: float | None,
             neighbors: Mapping[int, Any] | None) -> Any:  # fmt: skip
    from estimator.unicycle.ekf import UnicycleCL

    return UnicycleCL(kind, n_robots=n_robots, landmarks=landmarks, landmark_cov=landmark_cov,
                      gate_probability=gate_probability, neighbors=neighbors)  # fmt: skip


def _pose_split_ci(kind: str, n_robots: int, landmarks: Any, landmark_cov: Any, gate_probability: float | None,
                   neighbors: Mapping[int, Any] | None) -> Any:  # fmt: skip
    from estimator.unicycle.split_ci import SplitCIUnicycle

    # every robot of a replay can receive what others measured of it (the measurement as a message)
    return SplitCIUnicycle(kind, n_robots=n_robots, landmarks=landmarks, landmark_cov=landmark_cov,
                           gate_probability=gate_probability, two_way=True)  # fmt: skip


_POSE_FILTERS: dict[str, Callable[..., Any]] = {
    "joint": _pose_cl, "decentralized": _pose_split_ci, "ci": _pose_split_ci, "joint_sparse": _pose_cl,
    "naive": _pose_cl, "odometry": _pose_cl,
}  # fmt: skip


_DEAD_RECKONING = ("odometry",)  # pose filters that fold in no measurement


def pose_filter_label(kind: str) -> str:
    """How a replay's title names its filter: ``"<kind> filter"``, or what dead reckoning is."""
    return "dead reckoning (odometry only)" if kind in _DEAD_RECKONING else f"{kind} filter"


def pose_filter_measures(kind: str) -> bool:
    """Whether the replay's filter folds in measurements (False for dead reckoning)."""
    return kind not in _DEAD_RECKONING


def pose_filter_names() -> tuple[str, ...]:
    """The kinds a real-data replay can run (``cdcl mrclam --estimator``)."""
    return tuple(_POSE_FILTERS)


def make_pose_filter(kind: str, *, n_robots: int, landmarks: Any, landmark_cov: Any, gate_probability: float | None,
                     neighbors: Mapping[int, Any] | None = None) -> Any:  # fmt: skip
    """The robot-pose filter ``kind`` of a replay (``estimator.unicycle.ekf.UnicycleCL`` or
    ``estimator.unicycle.split_ci.SplitCIUnicycle``): ``n_robots`` robots, landmarks (L, 2) [m] with covariances
    (L, 2, 2) [m^2], the gate, and for ``joint_sparse`` the robot rows whose cross-covariances are kept
    (``neighbors``)."""
    if kind not in _POSE_FILTERS:
        raise RegistryError(f"unknown estimator {kind!r}; valid: {', '.join(_POSE_FILTERS)}")
    return _POSE_FILTERS[kind](kind, n_robots, landmarks, landmark_cov, gate_probability,
                               neighbors if kind == "joint_sparse" else None)  # fmt: skip

