"""Simulation side of cdcl, and its library façade for scripts and notebooks.

    import sim
    scenario = sim.load("scenarios/paper10.toml")
    run = sim.run(scenario, estimator="ci", travel_time=20.0, seed=0)
    run.safe, run.summary, run.result
    run.save("runs/x")

The façade's names (:func:`load`, :func:`run`, :func:`tstar`, :func:`montecarlo`, :func:`revise` and their
result types, ``sim/api.py``) are imported on first use, so importing a room of the house (the MuJoCo plant,
the scenario schema) does not load every other one. Importing ``sim`` changes no environment variable; the
command line (``sim/cli.py``) sets the ones it needs.

The rooms, from the ground floor up (``tests/test_layout.py`` checks that no import runs back up):
``core/`` (errors, atomic writes, colours), ``plants/``, ``sensors/``, ``scenario/`` (dataclasses, schema,
generator), ``faults/``, ``compose/`` (the one seam from a resolved run to its components), ``episode.py`` (the
loop), ``runs/`` (run-folder formats), ``datasets/`` (MRCLAM), ``studies/`` (T*, Monte Carlo, check),
``viz/`` (Rerun, matplotlib), ``api.py`` and ``cli.py`` (arguments and exit codes only).
"""

from __future__ import annotations

from typing import Any

from sim.core.errors import CdclError

_API = ("load", "run", "tstar", "montecarlo", "revise", "Run", "TStar", "MonteCarlo", "register_estimator",
        "register_control")  # fmt: skip

__all__ = ["CdclError", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        from sim import api

        return getattr(api, name)
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
