"""Simulation side of cdcl: scenarios, plants, sensors, the episode loop, studies, run folders, viz and the CLI.

Layout (README "What is here"): ``scenario/`` (dataclasses, strict schema, and ``build.py``, the one seam
from a scenario to components), ``plants/`` (protocol, point, mujoco/), ``sensors/``, ``episode.py`` (the
loop, written against the protocols), ``studies/`` (T*, Monte Carlo), ``datasets/`` (MRCLAM), ``runs/``
(run-folder formats), ``viz/`` (Rerun, matplotlib) and ``cli.py`` (arguments and exit codes only).
"""

import os

# The matrices here are tiny (at most a few dozen rows): a multi-threaded BLAS only adds contention, and
# halves the planner's speed when the other core is busy. Parallelism comes from running episodes in
# separate processes instead. Set before numpy is first imported by the command line; respects a user's
# explicit setting.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# MuJoCo picks its OpenGL backend when it is first imported. Headless software EGL works on a machine without
# a display (GLFW needs one, OSMesa a library Debian does not install by default); a user's choice wins.
# No GL context is made unless something is rendered (``--render``, ``cdcl render``).
os.environ.setdefault("MUJOCO_GL", "egl")


class CdclError(Exception):
    """A user error: bad input (a scenario, a flag, a dataset, a run folder) or an unmet precondition.

    ``str(err)`` is one line naming the file, key or flag and what was expected; the command line prints it
    as is and exits 2 (``sim/cli.py``, the one place that maps errors to exit codes). Every user error of
    ``sim`` derives from it; the pure packages' own errors (``control.formation.FormationError``,
    ``control.planning.PlanningError``) are turned into :class:`~sim.scenario.ScenarioError` at the seam
    that builds a scenario's components (``sim/scenario/build.py``).
    """
