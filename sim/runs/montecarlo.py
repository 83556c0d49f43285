"""The run folder of ``cdcl montecarlo``: ``montecarlo.json`` (statistics) and ``envelope.npz`` (per step).

:func:`write_montecarlo_run` writes both atomically; :func:`read_montecarlo_run` reads them back, so the
figures can be drawn from the folder alone.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.core.atomic import atomic_write, write_json
from sim.runs import RunFolderError


def write_montecarlo_run(
    out_dir: str | Path, summary: dict[str, Any], envelope: dict[str, NDArray[np.float64]]
) -> dict[str, Path]:
    """``envelope.npz`` (the per-step arrays of ``sim.studies.montecarlo.monte_carlo``), then ``montecarlo.json``."""
    out = Path(out_dir)
    return {
        "envelope": atomic_write(out / "envelope.npz", lambda f: np.savez_compressed(f, **envelope)),
        "summary": write_json(out / "montecarlo.json", summary),
    }


def read_montecarlo_run(out_dir: str | Path) -> tuple[dict[str, Any], dict[str, NDArray[np.float64]]]:
    """``(summary, envelope)`` of a ``cdcl montecarlo`` folder.

    Raises
    ------
    RunFolderError
        When ``montecarlo.json`` or ``envelope.npz`` is missing or unreadable.
    """
    out = Path(out_dir)
    try:
        summary = json.loads((out / "montecarlo.json").read_text())
        with np.load(out / "envelope.npz") as z:
            envelope = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise RunFolderError(f"{out}: not a cdcl montecarlo folder ({err})") from None
    return summary, envelope
