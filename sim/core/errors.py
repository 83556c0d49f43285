"""The one base class of user errors; the command line maps it to exit code 2 in one place."""


class CdclError(Exception):
    """A user error: bad input (a scenario, a flag, a dataset, a run folder) or an unmet precondition.

    ``str(err)`` is one line naming the file, key or flag and what was expected; the command line prints it
    as is and exits 2 (``sim/cli.py``, the one place that maps errors to exit codes). Every user error of
    ``sim`` derives from it; the pure packages' own errors (``control.formation.FormationError``,
    ``control.planning.PlanningError``) are turned into :class:`~sim.scenario.ScenarioError` at the seam
    that builds a scenario's components (``sim/compose/``).
    """
