"""Run outputs (DESIGN.md section 6): ``summary.json`` and ``trajectory.npz``, written atomically.

A file appears under its final name only once it is complete (written to a temporary file in the same
folder, then renamed), so a crash or Ctrl-C never leaves half an output behind.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

from estimator.consistency import average_bounds, nees
from sim.episode import EpisodeResult, Setup


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary sibling of ``path`` to write to; renamed onto ``path`` when the block succeeds.

    On an exception (or Ctrl-C) the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; an output is an ordinary file
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], None]) -> Path:
    """Write a file through ``write(fileobj)`` into a temporary sibling, then rename it into place."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    return Path(path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None  # JSON has no NaN/inf; null means "not defined for this run"
    return x


def to_json(obj: Any) -> str:
    """Strict JSON (no NaN) of plain data and numpy scalars."""
    return json.dumps(_jsonable(obj), indent=2, allow_nan=False)


def write_json(path: str | Path, obj: Any) -> Path:
    text = to_json(obj) + "\n"
    return atomic_write(path, lambda f: f.write(text.encode()))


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
    worst = np.maximum(tracking.max(axis=0), estimation.max(axis=0))
    lengths = path_lengths(result.r_ht)
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = np.where(lengths > 0, worst / lengths, np.inf)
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
        "max_error_fraction_of_distance": float(fraction.max()),
        "anees": None,  # filled in below
        "wall_time_s": result.wall_time_s,
        "real_time_factor": simulated / result.wall_time_s if result.wall_time_s > 0 else None,
        # extras
        "settle_time": scenario.time.settle_time,
        "steps": int(result.t.size),
        "first_violation": s.first_violation(result.t),
        "max_deviation_m": float(s.max_deviation.max()),
        "thresholds": {"collision_m": 2 * s.epsilon, "delta_m": s.delta},
        "feedforward": o.feedforward,
        "leader_trajectory": setup.plan.kind,
        "path_length_m": {int(i): float(x) for i, x in zip(formation.ids, lengths, strict=True)},
    }
    summary.update(consistency(result, F))
    summary.update(result.estimator_stats)
    if result.plant_stats:
        summary["plant_stats"] = result.plant_stats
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
