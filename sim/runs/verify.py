"""Checks a run folder before anything reads it for drawing or viewing (``cdcl plot``, ``cdcl view``).

:func:`verify_run_folder` loads ``summary.json`` and ``trajectory.npz`` of a ``cdcl run`` or ``cdcl mrclam``
folder and checks everything the figures use, so that a damaged folder (a truncated or non-finite
trajectory, a summary that is not JSON, a ``figures`` path that is a file) is refused with one line naming
the file and what is wrong, before a figure is drawn or a viewer started. It returns the run it read, so what
is drawn is what was checked.

What is checked, and why (the figures would raise, or draw something false, otherwise):

- ``summary.json`` (optional for ``cdcl run`` folders, as the figures draw without it): a JSON object; each
  key the figures read (titles, thresholds, the NEES interval, per-robot labels) has its type when present,
  numbers finite. A summary naming a ``dataset`` makes it a ``cdcl mrclam`` folder.
- ``trajectory.npz``: a readable archive holding the arrays of its kind with consistent shapes, numeric;
  ``t`` [s] finite and increasing, with at least two samples (a time axis); positions ``r``, ``r_hat``,
  ``r_ht`` [m] and headings [rad] finite: the figures do not skip samples, and a non-finite position in a
  file cdcl wrote means the file was damaged (or the filter failed, which the figures cannot show either).
  Covariances ``P`` [m²] of the followers are all finite or all NaN (the ``truth`` estimator keeps none);
  an MRCLAM ``nees`` may be NaN (samples without an estimate) but not infinite.
- ``figures``: absent or a folder (not a file or a link), and the run folder writable, since new figures are
  staged beside it and swapped in whole.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from sim.runs import RunFolderError
from sim.runs.episode import EpisodeRun, read_run
from sim.runs.mrclam import MrclamRun, read_mrclam_run

# Errors of a damaged archive: numpy raises the zip module's own (a truncated file), zlib's (a damaged member)
# or EOFError (a member cut short), none of which is an OSError or ValueError.
ZIP_MAGIC = b"PK\x03\x04"  # how a zip archive (an .npz file) starts
ARCHIVE_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _pair(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_number(x) for x in v)


def _numbers(v: Any) -> bool:
    return isinstance(v, dict) and all(_number(x) for x in v.values())


# key path -> (check, what is expected): the keys the figures read, checked when present
_NUMBER = (_number, "a finite number")
_NUMBER_OR_NULL = (lambda v: v is None or _number(v), "a finite number or null")
_TEXT = (lambda v: isinstance(v, str), "a string")
_OBJECT = (lambda v: isinstance(v, dict), "an object")
_BOUNDS = (lambda v: v is None or _pair(v), "null or [low, high], two finite numbers")
EPISODE_KEYS = {
    ("scenario",): _TEXT,
    ("estimator",): _TEXT,
    ("noise",): _TEXT,
    ("travel_time",): _NUMBER,
    ("thresholds",): _OBJECT,
    ("thresholds", "collision_m"): _NUMBER_OR_NULL,
    ("thresholds", "delta_m"): _NUMBER_OR_NULL,
    ("safe",): _OBJECT,
    ("safe", "all"): (lambda v: isinstance(v, bool), "true or false"),
    ("nees_bounds",): _BOUNDS,
}
MRCLAM_KEYS = {
    ("dataset",): _TEXT,
    ("estimator",): _TEXT,
    ("measurement_set",): _TEXT,
    ("duration_s",): _NUMBER_OR_NULL,
    ("start_s",): _NUMBER_OR_NULL,
    ("anchor",): (lambda v: v is None or (isinstance(v, int) and not isinstance(v, bool)), "a robot id or null"),
    ("rmse_m",): (_numbers, "an object of finite numbers by robot id"),
    ("mean_rmse_m",): _NUMBER_OR_NULL,
    ("heading_error_rad",): _NUMBER_OR_NULL,
    ("anees",): _NUMBER_OR_NULL,
    ("nees_in_bounds_fraction",): _NUMBER_OR_NULL,
    ("nees_bounds",): _BOUNDS,
}


def _load_summary(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise RunFolderError(f"{path}: cannot be read ({getattr(err, 'strerror', None) or err})") from None
    except ValueError as err:
        raise RunFolderError(f"{path}: not JSON ({err})") from None
    if not isinstance(summary, dict):
        raise RunFolderError(f"{path}: expected a JSON object, got {type(summary).__name__}")
    return summary


def _zip_header(path: Path) -> None:
    """An .npz file is a zip archive: refuse anything else by its first bytes (numpy would try it as a pickle)."""
    if not path.is_file():
        return  # the readers say "no such file" in their own words
    try:
        with open(path, "rb") as f:
            head = f.read(len(ZIP_MAGIC))
    except OSError as err:
        raise RunFolderError(f"{path}: cannot be read ({err.strerror or err})") from None
    if head != ZIP_MAGIC:
        raise RunFolderError(f"{path}: not a trajectory file of cdcl (not an .npz archive: it starts with {head!r}, "
                             f"expected {ZIP_MAGIC!r})")  # fmt: skip


def _check_keys(path: Path, summary: dict[str, Any], table: dict[tuple[str, ...], Any]) -> None:
    for keys, (ok, expected) in table.items():
        value: Any = summary
        for key in keys:
            if not isinstance(value, dict) or key not in value:
                break
            value = value[key]
        else:
            if not ok(value):
                raise RunFolderError(f"{path}: {'.'.join(keys)}: expected {expected}, got {json.dumps(value)[:60]}")


def _finite(path: Path, name: str, a: np.ndarray, allow_nan: bool = False) -> None:
    if a.dtype.kind not in "iuf":
        raise RunFolderError(f"{path}: {name}: expected numbers, got dtype {a.dtype}")
    bad = ~np.isfinite(a) & ~(np.isnan(a) if allow_nan else False)
    if bad.any():
        where = np.argwhere(bad)[0]
        what = "infinite" if allow_nan else "not finite"
        raise RunFolderError(f"{path}: {name}: {int(bad.sum())} value(s) {what}, the first at index "
                             f"{tuple(int(i) for i in where)} (expected finite values)")  # fmt: skip


def _time_axis(path: Path, t: np.ndarray) -> None:
    _finite(path, "t", t)
    if t.ndim != 1 or t.size < 2:
        raise RunFolderError(f"{path}: t: expected (K,) sample times [s] with K >= 2, got shape {t.shape}")
    if not np.all(np.diff(t) > 0):
        raise RunFolderError(f"{path}: t: expected increasing sample times [s], got a step back at index "
                             f"{int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1}")  # fmt: skip


def _check_episode(path: Path, run: EpisodeRun) -> None:
    _time_axis(path, run.t)
    K, N = run.t.size, run.ids.size
    if run.ids.ndim != 1 or run.ids.dtype.kind not in "iu":
        raise RunFolderError(f"{path}: ids: expected (N,) integers, got {run.ids.dtype} of shape {run.ids.shape}")
    if run.roles.shape != (N,) or not np.isin(run.roles, ("leader", "follower", "anchor")).all():
        raise RunFolderError(f"{path}: roles: expected ({N},) of 'leader', 'follower' or 'anchor'")
    if run.leaders.size != 3 or run.followers.size < 1:
        raise RunFolderError(f"{path}: roles: expected 3 leaders and at least one follower, got "
                             f"{run.leaders.size} and {run.followers.size}")  # fmt: skip
    # a run whose summary says its states went non-finite (``non_finite``, sim/runs/episode.py: gains the check
    # refuses, run through the library) is whole, not damaged: its figures leave those samples out
    declared = isinstance(run.get("non_finite"), dict)
    for name, shape in (("r", (K, N, 2)), ("r_hat", (K, N, 2)), ("r_ht", (K, N, 2)), ("P", (K, N, 2, 2))):
        a = getattr(run, name)
        if a.shape != shape:
            raise RunFolderError(f"{path}: {name}: expected {shape} (K samples, N agents), got {a.shape}")
        if name != "P" and not declared:
            _finite(path, name, a)
    if declared:
        return
    P = run.P[:, run.followers]
    _finite(path, "P", P, allow_nan=True)
    if np.isnan(P).any() and not np.isnan(P).all():
        raise RunFolderError(f"{path}: P: the followers' covariances are partly NaN (expected all finite, or all "
                             "NaN for a run without covariances)")  # fmt: skip


def _check_mrclam(path: Path, run: MrclamRun) -> None:
    _time_axis(path, run.t)
    for name in ("r", "r_hat", "theta", "theta_hat", "landmarks"):
        _finite(path, name, run.arrays[name])
    _finite(path, "nees", run.nees, allow_nan=True)
    L = run.landmark_ids.size
    if run.landmarks.shape != (L, 2):
        raise RunFolderError(f"{path}: landmarks: expected ({L}, 2) (one row per landmark id), got "
                             f"{run.landmarks.shape}")  # fmt: skip


def verify_run_folder(
    run_dir: str | Path, kind: str | None = None, *, figures_in_place: bool = True
) -> EpisodeRun | MrclamRun:
    """Read a run folder and check what its figures and recording need (module docstring); returns the run.

    Parameters
    ----------
    run_dir : str or Path
        Output folder of ``cdcl run`` or ``cdcl mrclam --out``.
    kind : {"episode", "mrclam"}, optional
        The kind expected; by default told from ``summary.json`` (a ``dataset`` key makes it MRCLAM's).
    figures_in_place : bool
        The figures are to be drawn into ``run_dir/figures``: check that it is a folder (or absent) and that
        ``run_dir`` is writable. False for a viewer, or for figures drawn elsewhere.

    Returns
    -------
    EpisodeRun or MrclamRun
        What the folder holds, checked.

    Raises
    ------
    RunFolderError
        One line naming the file (or folder) and what is wrong with it. Nothing is written.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        why = "is a file; expected a run folder" if run_dir.exists() else "no such folder"
        raise RunFolderError(f"{run_dir}: {why}")
    summary_path, trajectory = run_dir / "summary.json", run_dir / "trajectory.npz"
    summary = _load_summary(summary_path)
    if kind is None:
        kind = "mrclam" if summary is not None and "dataset" in summary and "scenario" not in summary else "episode"
    if summary is not None:
        _check_keys(summary_path, summary, MRCLAM_KEYS if kind == "mrclam" else EPISODE_KEYS)
    _zip_header(trajectory)
    try:
        run: EpisodeRun | MrclamRun = read_mrclam_run(run_dir) if kind == "mrclam" else read_run(run_dir)
    except RunFolderError:  # the readers' own one-line error (a ValueError too) as it is
        raise
    except ARCHIVE_ERRORS as err:  # what the readers do not turn into their own one-line error
        raise RunFolderError(f"{trajectory}: not a readable archive ({type(err).__name__}: {err})") from None
    if isinstance(run, MrclamRun):
        _check_mrclam(trajectory, run)
    else:
        _check_episode(trajectory, run)
    figures = run_dir / "figures"
    if not figures_in_place:
        return run
    if figures.is_symlink() or (figures.exists() and not figures.is_dir()):
        what = "a symbolic link" if figures.is_symlink() else "a file"
        raise RunFolderError(f"{figures}: is {what}; expected the folder of the run's figures (move it away)")
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise RunFolderError(f"{run_dir}: not writable (new figures are staged beside {figures.name}/)")
    return run
