"""The minimum safe travel time T* (paper eq. min_T) by bisection on the travel time.

A candidate T is feasible when its episode is safe at every step from 0 to T + settle (DESIGN.md
section 3; feasibility is monotone in T in every case we tried, which bisection relies on). This module is
the noise-free search; Monte Carlo feasibility builds on ``evaluate``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from sim.episode import RunOptions, Setup, run_episode

MAX_TRAVEL_TIME = 2000.0  # [s] give up bracketing beyond this: the plan is unsafe at any speed


class NoSafeTravelTime(Exception):
    """No candidate up to ``MAX_TRAVEL_TIME`` was feasible; ``history`` holds the candidates tried."""

    def __init__(self, history: list[dict[str, Any]]):
        super().__init__(f"no safe travel time up to {MAX_TRAVEL_TIME:g} s")
        self.history = history


def evaluate(setup: Setup, options: RunOptions, travel_time: float, runs: int = 1) -> dict[str, Any]:
    """One candidate travel time: feasible when all ``runs`` seeded runs are safe.

    Run ``m`` uses ``SeedSequence(options.seed).spawn(runs)[m]``, so the verdict depends only on the seed.
    The candidate stops at its first unsafe run.

    Returns
    -------
    dict
        ``{travel_time, safe, runs, violations, first_violation}``; ``runs`` counts the runs simulated and
        ``first_violation`` (with the failing ``run`` index) is None when all were safe.
    """
    seeds = np.random.SeedSequence(options.seed).spawn(runs) if runs > 1 else [options.seed]
    done = 0
    for m, seed in enumerate(seeds):
        result = run_episode(setup, dataclasses.replace(options, travel_time=travel_time, seed=seed))
        done += 1
        first = result.safety.first_violation(result.t)
        if first is not None:
            return {
                "travel_time": travel_time,
                "safe": False,
                "runs": done,
                "violations": 1,
                "first_violation": {"run": m, **first},
            }
    return {"travel_time": travel_time, "safe": True, "runs": done, "violations": 0, "first_violation": None}


def bisect_travel_time(
    feasible: Callable[[float], dict[str, Any]], start: float, tol: float, floor: float
) -> tuple[float, list[dict[str, Any]]]:
    """Smallest feasible travel time to within ``tol`` [s].

    Brackets from ``start`` by doubling (while infeasible) or halving (while feasible, down to ``floor``),
    then bisects. Returns T* (the smallest candidate found feasible) and the history of candidates.

    Raises
    ------
    NoSafeTravelTime
        When no travel time up to ``MAX_TRAVEL_TIME`` is feasible.
    """
    if not (tol > 0 and start > 0 and floor > 0):
        raise ValueError(f"tol, start and floor must be > 0, got {tol}, {start}, {floor}")
    history: list[dict[str, Any]] = []

    def check(T: float) -> bool:
        record = feasible(T)
        history.append(record)
        return bool(record["safe"])

    lo, hi = None, None
    T = start
    if check(T):
        hi = T
        while lo is None:
            T = T / 2
            if T < floor:
                return hi, history  # safe at the smallest travel time we are willing to try
            if check(T):
                hi = T
            else:
                lo = T
    else:
        lo = T
        while hi is None:
            T = 2 * T
            if T > MAX_TRAVEL_TIME:
                raise NoSafeTravelTime(history)
            if check(T):
                hi = T
            else:
                lo = T
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if check(mid):
            hi = mid
        else:
            lo = mid
    return hi, history


def find_tstar(setup: Setup, options: RunOptions, tol: float = 0.05, runs: int = 1) -> dict[str, Any]:
    """T* search from the scenario's travel time; the ``tstar.json`` record.

    ``tstar`` is None when the plan is unsafe at every travel time up to ``MAX_TRAVEL_TIME``.

    With ``runs`` > 1 a candidate is feasible when every one of its seeded runs is safe.
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    options = options.resolved(setup.scenario)
    try:
        tstar, history = bisect_travel_time(
            lambda T: evaluate(setup, options, T, runs),
            start=float(options.travel_time),
            tol=tol,
            floor=setup.scenario.time.dt,
        )
    except NoSafeTravelTime as none:
        tstar, history = None, none.history
    return {
        "scenario": setup.scenario.name,
        "tstar": tstar,
        "runs_per_candidate": runs,
        "tol": tol,
        "plant": options.plant,
        "estimator": options.estimator,
        "noise": "on" if options.noise else "off",
        "seed": options.seed,
        "leader_trajectory": setup.plan.kind,
        "history": history,
    }
