"""The one seam from a scenario to the components of a run (above ``sim/faults/``, below the loop).

``run`` resolves a run once (:func:`resolve`: the scenario with every override applied, the plan at its travel
time, its steps) and bounds its size; ``components`` makes the plant, sensors, estimator, cameras and fault
channel from that resolved run. Nothing else reads a :class:`~sim.scenario.config.Scenario` to build a
component.
"""

from sim.compose.components import (
    Components,
    add_faults,
    broadcast_options,
    make_components,
    make_estimator,
    make_film,
    make_plant,
    make_sensors,
)
from sim.compose.run import (
    RenderOptions,
    ResolvedRun,
    RunOptions,
    Setup,
    build_formation,
    check_run_size,
    localization_pairs,
    log_dtype,
    resolve,
    run_limit,
    run_scenario,
    run_size,
    run_span,
    step_count,
)

__all__ = [
    "Components",
    "RenderOptions",
    "ResolvedRun",
    "RunOptions",
    "Setup",
    "add_faults",
    "broadcast_options",
    "build_formation",
    "check_run_size",
    "localization_pairs",
    "log_dtype",
    "make_components",
    "make_estimator",
    "make_film",
    "make_plant",
    "make_sensors",
    "resolve",
    "run_limit",
    "run_scenario",
    "run_size",
    "run_span",
    "step_count",
]
