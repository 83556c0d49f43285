"""A still of a scenario's MuJoCo scene at a time of its run (``cdcl render``; the README's picture).

The scenario runs on the MuJoCo plant (whatever its ``[plant] kind``) with the run's options up to time T,
and the scene is rendered there by the overview camera (``sim/plants/mujoco/camera.py``: from the south,
35 degrees down, on the leading triangle), robots coloured by role and labelled by id.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from sim.compose import RenderOptions, RunOptions, Setup, resolve, step_count
from sim.core.atomic import atomic_path
from sim.episode import run_episode
from sim.scenario.config import ScenarioError

STILL_SIZE = (1280, 720)  # [px] the default of ``cdcl render``


def render_still(
    setup: Setup, options: RunOptions, out: str | Path, *, time: float | None, width: int, height: int
) -> float:
    """Simulate ``setup`` on the MuJoCo plant up to ``time`` [s] (None: half the travel time) and write the
    overview camera's view there to ``out`` (PNG, atomically). Returns the time rendered, on the step grid."""
    run = resolve(setup, dataclasses.replace(options, plant="mujoco"))
    dt = run.dt
    end = dt * (step_count(run.options.travel_time + run.scenario.time.settle_time, dt) - 1)  # the last step's time
    t = 0.5 * run.options.travel_time if time is None else float(time)
    if not 0 < t <= end:
        raise ScenarioError(f"--time: expected a time in (0, {end:g}] s (travel time plus settle time), got {t:g}")
    if not math.isfinite(end):
        raise ScenarioError(f"--travel-time: expected a finite travel time, got {run.options.travel_time:g}")
    k = max(1, int(round(t / dt)))
    render = RenderOptions(rate_hz=1.0 / (k * dt), width=width, height=height, cameras=("overview",), encoding="PNG",
                           shadows=True)  # fmt: skip
    short = dataclasses.replace(run.options, duration=k * dt, render=render)
    result = run_episode(dataclasses.replace(run, options=short, steps=step_count(k * dt, dt)))
    image = result.frames.images["overview"][-1]  # frames at steps 0 and k: the last is at time k dt
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        Path(tmp).write_bytes(image)
    return float(result.frames.t[-1])
