"""The run folder of ``cdcl run`` (DESIGN.md section 6): ``summary.json`` and ``trajectory.npz``.

:func:`summarize` and :func:`write_trajectory` write them (atomically, ``sim/core/atomic.py``);
:func:`read_run` reads them back as an :class:`EpisodeRun`, which the figures and ``cdcl plot`` use.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimator.consistency import average_bounds, nees
from sim.core.atomic import atomic_write
from sim.episode import EpisodeResult, Setup
from sim.runs import RunFolderError, SummaryLookup


def path_lengths(r: np.ndarray) -> np.ndarray:
    """Length of each agent's path, (K, N, 2) [m] -> (N,) [m]."""
    return np.sum(np.linalg.norm(np.diff(r, axis=0), axis=-1), axis=0)


def position_nees(result: EpisodeResult, follower_index: np.ndarray) -> np.ndarray | None:
    """(K, N-3) NEES of each follower's 2-D position estimate, or None without covariances (truth)."""
    P = result.P[:, follower_index]
    if np.isnan(P).any():
        return None
    error = result.r_hat[:, follower_index] - result.r[:, follower_index]
    return nees(error, P)


def consistency(result: EpisodeResult, follower_index: np.ndarray) -> dict[str, Any]:
    """ANEES of the position block and the fraction of steps inside its 95% interval.

    ``anees`` is the NEES averaged over followers and steps, divided by its dimension 2 (1 is ideal).
    At each step the followers' average NEES is compared with the two-sided 95% chi-square interval of an
    average of ``N-3`` 2-D samples; the followers' errors are correlated through the cross-covariances, so
    that interval is approximate (the mean is exact), which is why Monte Carlo tests judge consistency
    over independent runs instead.
    """
    e = position_nees(result, follower_index)
    if e is None:
        return {"anees": None, "nees_in_bounds_fraction": None, "nees_bounds": None}
    low, high = average_bounds(e.shape[1], dof=2)
    per_step = e.mean(axis=1)
    return {
        "anees": float(per_step.mean() / 2.0),
        "nees_in_bounds_fraction": float(np.mean((per_step >= low) & (per_step <= high))),
        "nees_above_bounds_fraction": float(np.mean(per_step > high)),
        "nees_bounds": [low, high],
    }


def summarize(setup: Setup, result: EpisodeResult) -> dict[str, Any]:
    """The ``summary.json`` record of a run (contract keys of DESIGN.md section 6, then extras)."""
    scenario, formation, o = setup.scenario, setup.formation, result.options
    tracking = np.linalg.norm(result.r - result.r_ht, axis=-1)  # (K, N)
    F = formation.follower_index
    estimation = np.zeros_like(tracking)
    estimation[:, F] = np.linalg.norm(result.r_hat[:, F] - result.r[:, F], axis=-1)
    row = {int(i): k for k, i in enumerate(formation.ids)}
    excluded = set()
    for e in result.faults.get("events", []):  # an excluded robot is no longer localised: not an error
        if e["kind"] == "reconfiguration":
            estimation[e["step"] + 1 :, row[e["agent"]]] = 0.0
            excluded.add(row[e["agent"]])
    localised = np.setdiff1d(F, sorted(excluded))  # the consistency figures are of these followers
    lengths = path_lengths(result.r_ht)

    def fraction_of_distance(error: np.ndarray, rows: np.ndarray) -> float:
        # each agent's largest error over the length of its own desired path; the worst agent
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(lengths[rows] > 0, error[:, rows].max(axis=0) / lengths[rows], np.inf)
        return float(f.max())

    every = np.arange(formation.n_agents)
    tracking_fraction = fraction_of_distance(tracking, every)
    estimation_fraction = fraction_of_distance(estimation, F)
    simulated = float(result.t[-1] - result.t[0])
    s = result.safety
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "seed": o.seed if isinstance(o.seed, int) else {"entropy": o.seed.entropy, "spawn_key": o.seed.spawn_key},
        "plant": o.plant,
        "estimator": o.estimator,
        "noise": "on" if o.noise else "off",
        "travel_time": o.travel_time,
        "dt": scenario.time.dt,
        "max_tracking_error_m": float(tracking.max()),
        "max_estimation_error_m": float(estimation[:, F].max()),
        "min_separation_m": float(s.min_separation.min()),
        "min_containment": float(s.min_containment.min()),
        "safe": s.verdict(),
        # the paper's figure of merit lumps two things; the two parts follow, separately
        "max_error_fraction_of_distance": max(tracking_fraction, estimation_fraction),
        "anees": None,  # filled in below
        "wall_time_s": result.wall_time_s,
        "real_time_factor": simulated / result.wall_time_s if result.wall_time_s > 0 else None,
        "max_tracking_fraction_of_distance": tracking_fraction,
        "max_estimation_fraction_of_distance": estimation_fraction,
        # extras
        "settle_time": scenario.time.settle_time,
        "steps": int(result.t.size),
        "first_violation": s.first_violation(result.t, formation.ids),
        "max_deviation_m": float(s.max_deviation.max()),
        "thresholds": {"collision_m": 2 * s.epsilon, "delta_m": s.delta},
        "feedforward": o.feedforward,
        "leader_trajectory": setup.plan.kind,
        "path_length_m": {int(i): float(x) for i, x in zip(formation.ids, lengths, strict=True)},
    }
    summary.update(consistency(result, localised))
    summary.update(result.estimator_stats)
    if result.plant_stats:
        summary["plant_stats"] = result.plant_stats
    if result.communication:
        summary["communication"] = result.communication
    if result.faults:
        summary["faults"] = result.faults
    if result.frames is not None:  # camera views: their cost, kept apart from the loop's wall time
        summary["render"] = result.frames.stats()
    return summary


def write_trajectory(path: str | Path, setup: Setup, result: EpisodeResult) -> Path:
    """``trajectory.npz``: t, ids, r, r_hat, r_ht, P (contract) plus v, v_hat, v_ht, u, roles."""
    f = setup.formation
    roles = np.array(["follower"] * f.n_agents)
    roles[f.leader_index] = "leader"
    arrays = {
        "t": result.t,
        "ids": f.ids,
        "r": result.r,
        "r_hat": result.r_hat,
        "r_ht": result.r_ht,
        "P": result.P,
        "v": result.v,
        "v_hat": result.v_hat,
        "v_ht": result.v_ht,
        "u": result.u,
        "roles": roles,
    }
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


@dataclass(frozen=True)
class EpisodeRun(SummaryLookup):
    """What a run folder holds, as arrays (DESIGN.md section 6).

    Attributes
    ----------
    t : (K,) float, [s]
    ids : (N,) int
    roles : (N,) str
        ``"leader"`` or ``"follower"``.
    r, r_hat, r_ht : (K, N, 2) float, [m]
        True, estimated and desired positions.
    P : (K, N, 2, 2) float, [m^2]
        Position covariances, NaN where not estimated.
    summary : dict or None
        ``summary.json``, when present.
    """

    t: NDArray[np.float64]
    ids: NDArray[np.int64]
    roles: NDArray[np.str_]
    r: NDArray[np.float64]
    r_hat: NDArray[np.float64]
    r_ht: NDArray[np.float64]
    P: NDArray[np.float64]
    summary: dict[str, Any] | None

    @property
    def leaders(self) -> NDArray[np.int64]:
        return np.flatnonzero(self.roles == "leader")

    @property
    def followers(self) -> NDArray[np.int64]:
        return np.flatnonzero(self.roles != "leader")

    def title(self, what: str) -> str:
        s = self.summary or {}
        parts = [str(s[k]) for k in ("scenario",) if k in s]
        if "travel_time" in s:
            parts.append(f"T = {s['travel_time']:g} s")
        if "estimator" in s:
            parts.append(f"{s['estimator']} estimator")
        if "noise" in s:
            parts.append(f"noise {s['noise']}")
        return what + (f"\n{', '.join(parts)}" if parts else "")


def read_run(run_dir: str | Path) -> EpisodeRun:
    """Read ``trajectory.npz`` and, if present, ``summary.json`` of a ``cdcl run`` folder.

    Raises
    ------
    RunFolderError
        When ``trajectory.npz`` is missing or is not a trajectory file of cdcl.
    """
    run_dir = Path(run_dir)
    path = run_dir / "trajectory.npz"
    if not path.is_file():
        raise RunFolderError(f"{path}: no such file (is {run_dir} the output folder of `cdcl run`?)")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in ("t", "ids", "r", "r_hat", "r_ht", "P")}
            roles = z["roles"] if "roles" in z.files else None
    except (OSError, ValueError, KeyError) as err:
        raise RunFolderError(f"{path}: not a trajectory file of cdcl ({err})") from None
    if roles is None:  # older files: the paper's convention, three leaders first
        roles = np.array(["leader"] * 3 + ["follower"] * (arrays["ids"].size - 3))
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text(encoding="utf-8")) if summary_path.is_file() else None
    return EpisodeRun(roles=np.asarray(roles).astype(str), summary=summary, **arrays)
