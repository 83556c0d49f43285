"""Getting an episode's recording out of the process: a worker thread, a live viewer, ``cdcl view``.

One job, the viewer side of :mod:`sim.viz.recording`: :func:`record_in_background` writes ``run.rrd`` in a
worker thread while the run's other outputs are written; :func:`spawn_episode` starts (or finds) a native
Rerun viewer and streams the run to it (``cdcl run --spawn``); :func:`view` opens a recording in the viewer
and waits for it to close (``cdcl view``), once the folder has been checked as ``cdcl plot`` checks it
(``sim/runs/verify.py``) and ``run.rrd`` starts as a Rerun recording does. Their errors are one-line
:class:`RecordingError` (or :class:`~sim.runs.RunFolderError` for a damaged folder).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import uuid
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from sim.compose import Setup
from sim.core.errors import CdclError
from sim.episode import EpisodeResult
from sim.runs.verify import verify_run_folder
from sim.viz.recording import (
    ELLIPSE_SCALE,
    default_blueprint,
    episode_context,
    log_episode,
    record_episode,
    safety_axes,
)
from sim.viz.recording_common import APPLICATION_ID


class RecordingError(CdclError, RuntimeError):
    """A recording could not be written or streamed, or the viewer could not be started (one line)."""


def record_in_background(
    path: str | Path,
    setup: Setup,
    result: EpisodeResult,
    summary: Mapping[str, Any],
    *,
    measured: NDArray[np.bool_] | None = None,
    lidar: Mapping[int, NDArray[np.float64]] | None = None,
    ellipse_scale: float = ELLIPSE_SCALE,
) -> Future[Path]:
    """:func:`record_episode` in a worker thread; ``.result()`` waits for the file (and re-raises its errors).

    Writing ``trajectory.npz`` (zlib) and drawing figures overlap with the recording this way: both spend
    most of their time outside the GIL, as rerun's encoder does.
    """
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cdcl-rrd")
    future = pool.submit(
        record_episode, path, setup, result, summary, measured=measured, lidar=lidar, ellipse_scale=ellipse_scale
    )
    pool.shutdown(wait=False)  # the worker finishes its one job; the interpreter joins it at exit
    return future


def _display_available() -> bool:
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


RRD_MAGIC = b"RRF"  # how a Rerun recording file starts (then a format digit): rerun's ``RRF2`` today
VIEWER_PORT = 9876  # rerun's default: a viewer already open there receives the stream
FLUSH_TIMEOUT_S = 30.0  # [s]
NO_DISPLAY = "no display to open the Rerun viewer on (DISPLAY and WAYLAND_DISPLAY are unset)"


def spawn_episode(
    setup: Setup,
    result: EpisodeResult,
    summary: Mapping[str, Any],
    *,
    measured: NDArray[np.bool_] | None = None,
    lidar: Mapping[int, NDArray[np.float64]] | None = None,
) -> None:
    """Stream the run to a live Rerun viewer (started if none is running); arguments as :func:`record_episode`.

    Raises
    ------
    RecordingError
        When no viewer can be started (no display, no ``rerun`` executable, or the spawn fails).
    """
    if not _display_available():
        raise RecordingError(f"--spawn: {NO_DISPLAY}; record a file instead and open it elsewhere")
    ctx = episode_context(setup, result, summary, measured, lidar)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
    try:
        blueprint = default_blueprint(
        cameras=result.frames is not None, safety=safety_axes(result), faults=bool(result.faults)
    )
        rr.spawn(port=VIEWER_PORT, executable_path=viewer_executable(), default_blueprint=blueprint, recording=rec)
    except Exception as err:  # the bindings raise assorted errors with paragraphs of advice; keep the first line
        first = " ".join(str(err).split()).split(". ")[0].rstrip(".")
        raise RecordingError(f"--spawn: could not start the Rerun viewer: {first}") from None
    # a viewer that dies on start-up (no usable display or GPU) still lets spawn() return, and flushing to it
    # would then wait forever: check that something listens before sending
    try:
        socket.create_connection(("127.0.0.1", VIEWER_PORT), timeout=1.0).close()
    except OSError:
        rec.disconnect()
        raise RecordingError(
            f"--spawn: the Rerun viewer did not start (nothing listens on port {VIEWER_PORT}; see its message above)"
        ) from None
    log_episode(rec, ctx)
    try:
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
    except Exception as err:
        raise RecordingError(f"--spawn: streaming to the Rerun viewer failed: {' '.join(str(err).split())}") from None


def viewer_executable() -> str | None:
    """The ``rerun`` executable: on PATH, else next to this Python (an unactivated venv); None if neither."""
    exe = shutil.which("rerun")
    if exe is None and Path(sys.executable).with_name("rerun").is_file():
        exe = str(Path(sys.executable).with_name("rerun"))
    return exe


def viewer_command(rrd: str | Path) -> list[str]:
    """The command that opens ``rrd`` in the native Rerun viewer (the ``rerun`` CLI of rerun-sdk)."""
    exe = viewer_executable()
    return [exe, str(rrd)] if exe is not None else [sys.executable, "-m", "rerun", str(rrd)]


def view(run_dir: str | Path) -> int:
    """Open ``run_dir/run.rrd`` (or an ``.rrd`` file given directly) in the Rerun viewer; wait for it to close.

    Returns
    -------
    int
        The viewer's exit code.

    Raises
    ------
    RecordingError
        When the recording is missing or is not one, or no viewer can be started (headless machine).
    RunFolderError
        When the run folder is damaged (``sim/runs/verify.py``): checked before any viewer starts.
    """
    run_dir = Path(run_dir)
    rrd = run_dir if run_dir.suffix == ".rrd" else run_dir / "run.rrd"
    if not rrd.is_file():
        raise RecordingError(f"{rrd}: no recording (run `cdcl run` without --no-rrd first)")
    try:
        with open(rrd, "rb") as f:
            head = f.read(len(RRD_MAGIC))
    except OSError as err:
        raise RecordingError(f"{rrd}: cannot be read ({err.strerror or err})") from None
    if head != RRD_MAGIC:
        raise RecordingError(f"{rrd}: not a Rerun recording (it starts with {head!r}, expected {RRD_MAGIC!r})")
    if rrd is not run_dir:  # a run folder, not a recording given alone: the whole folder is checked
        verify_run_folder(run_dir, figures_in_place=False)
    if not _display_available():
        raise RecordingError(f"{NO_DISPLAY}; copy {rrd} to a machine with a display and run `rerun {rrd.name}`")
    try:
        return subprocess.run(viewer_command(rrd), check=False).returncode
    except OSError as err:
        raise RecordingError(f"could not start the Rerun viewer: {err}") from None
