"""A warning, not an error: the leaders' plan asks for more speed than the run's robots have.

Under a homogeneous deformation a follower's desired velocity is a convex combination of the leaders' (it is
affine in the reference position and the follower lies inside the leading triangle), so the leaders' peak
plan speed bounds every agent's. On MuJoCo's diffdrive the wheel servos clamp at the robot's top speed
(``sim.plants.mujoco.limits``): beyond it the plant saturates, tracking falls behind and a run that looks
like a short travel time silently tests a robot it does not have. ``cdcl check`` and ``cdcl run`` print the
line this module words on stderr and carry on; the point plant (the paper's double integrator) has no limit.
"""

from __future__ import annotations

import math

import numpy as np

from control.planning import LeaderPlan
from sim.compose.run import ResolvedRun

PLAN_SAMPLES = 2001  # times over [0, T] at which the plan's speed is evaluated


def peak_speed(plan: LeaderPlan) -> float:
    """The largest speed [m/s] of any leader along ``plan``, sampled at :data:`PLAN_SAMPLES` times.

    The minimum-effort plan's velocities are piecewise linear and the cubic's smooth, so the samples miss
    the peak by a fraction of a percent at most: enough for a warning.
    """
    _, v, _ = plan.state(np.linspace(0.0, plan.travel_time, PLAN_SAMPLES))
    return float(np.max(np.linalg.norm(v, axis=-1)))


def speed_warning(run: ResolvedRun, source: str | None = None) -> str | None:
    """One line (no trailing newline) when the plan of ``run`` is faster than its robots, else None.

    ``source`` names where the travel time came from (a flag such as ``--travel-time``); by default the
    scenario file's ``time.travel_time``. The line gives the shortest travel time that keeps within the top
    speed (speeds scale with 1 / T), rounded up to 0.01 s.
    """
    scenario = run.scenario
    if scenario.plant.kind != "mujoco":
        return None
    try:
        from sim.plants.mujoco.limits import top_speed  # compiles one robot's model: only for a MuJoCo run
    except RuntimeError as err:  # mujoco refuses an unknown MUJOCO_GL when imported: the plant says so in a line
        if "MUJOCO_GL" not in str(err):
            raise
        return None

    limit = top_speed(scenario.plant.robot)
    if limit is None:
        return None
    peak = peak_speed(run.plan)
    if not peak > limit:
        return None
    travel = run.plan.travel_time
    where = source or f"{run.setup.scenario.source}: time.travel_time"
    return (
        f"warning: {where}: at a travel time of {travel:g} s the leaders' plan peaks at {peak:.3g} m/s, over the "
        f"{scenario.plant.robot} robot's top speed of {limit:g} m/s (its wheels saturate and tracking falls behind); "
        f"a travel time of at least {math.ceil(travel * peak / limit * 100) / 100:g} s keeps within it"
    )
