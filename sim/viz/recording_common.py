"""What the episode and MRCLAM recordings share: the pieces of a Rerun recording that are not one run's.

One job: the common vocabulary of :mod:`sim.viz.recording` (an episode) and :mod:`sim.viz.recording_mrclam`
(an MRCLAM replay), so that both draw alike: the recording's application id, the colours and marker sizes
both use, the 95% covariance ellipse, columnar line strips as one Arrow array (batching without the SDK's
per-strip loop), time series named and coloured by agent, plain JSON for the summary document, the mirror at
``world`` that shows y upwards (:data:`WORLD_UP`), the blueprint's trails (:func:`time_trail`) and the
recording phase's progress bar (:func:`phase_progress`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

CHI2_2DOF_95 = 5.991  # 95% quantile of the chi-square distribution with 2 degrees of freedom
ELLIPSE_POINTS = 21  # vertices of a covariance ellipse, the first repeated at the end (closed strip)
APPLICATION_ID = "cdcl"

# colours, RGBA 0-255, of both recordings
XY_NORM = [(31, 119, 180), (255, 127, 14), (40, 40, 40)]
VALUE_LOW_HIGH = [(40, 40, 40), (214, 39, 40), (214, 39, 40)]

DISK_ALPHA = 110  # the ε-disks are translucent so paths and edges under them stay visible
ESTIMATE_ALPHA = 170  # an estimate is drawn in its agent's colour, a little lighter than the truth
ESTIMATE_RADIUS = 0.12  # [m] marker of an estimated position


PROGRESS_DELAY_S = 1.0  # [s] a recording that takes longer shows a progress bar (on a terminal only)


def phase_progress(total: int, desc: str, unit: str, enabled: bool = True, stream: Any = None) -> Any:
    """A tqdm bar on stderr for the recording phase: shown only on a terminal, only once the phase has taken
    :data:`PROGRESS_DELAY_S`, cleared when done (as ``sim.episode.LoopProgress``; the figures' twin is
    ``sim.viz.figures.phase_progress``, kept apart so that neither module imports the other's library)."""
    import sys

    from tqdm import tqdm

    stream = sys.stderr if stream is None else stream
    on = bool(enabled) and bool(getattr(stream, "isatty", lambda: False)())
    return tqdm(total=total, desc=desc, unit=unit, file=stream, leave=False, delay=PROGRESS_DELAY_S, disable=not on)


# --- geometry ----------------------------------------------------------------------------------------------
def covariance_ellipses(
    centre: NDArray[np.float64], P: NDArray[np.float64], n_points: int = ELLIPSE_POINTS
) -> NDArray[np.float64]:
    """Closed polygons of the 95% confidence ellipses ``(x - c)ᵀ P⁻¹ (x - c) = χ²₂(0.95)``.

    Parameters
    ----------
    centre : (..., 2) float, [m]
        Ellipse centres (the position estimates).
    P : (..., 2, 2) float, [m^2]
        Position covariances, symmetric positive semi-definite.
    n_points : int
        Vertices per ellipse, the first one repeated at the end.

    Returns
    -------
    (..., n_points, 2) float, [m]
    """
    centre = np.asarray(centre, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    if P.shape != centre.shape + (2,) or centre.shape[-1:] != (2,):
        raise ValueError(f"centre (..., 2) and P (..., 2, 2) expected, got {centre.shape} and {P.shape}")
    # x = c + sqrt(χ²) L [cos θ, sin θ] with L Lᵀ = P (Cholesky, in closed form for 2x2) sweeps the
    # ellipse; the last θ equals the first, so the strip closes
    a, b, c = P[..., 0, 0, None], P[..., 0, 1, None], P[..., 1, 1, None]
    l11 = np.sqrt(np.clip(a, 0.0, None))
    l21 = np.divide(b, l11, out=np.zeros_like(b), where=l11 > 0)
    l22 = np.sqrt(np.clip(c - l21**2, 0.0, None))
    theta = np.linspace(0.0, 2.0 * np.pi, n_points)
    cos, sin = np.sqrt(CHI2_2DOF_95) * np.cos(theta), np.sqrt(CHI2_2DOF_95) * np.sin(theta)
    out = np.empty(centre.shape[:-1] + (n_points, 2))
    out[..., 0] = centre[..., 0, None] + l11 * cos
    out[..., 1] = centre[..., 1, None] + l21 * cos + l22 * sin
    return out


# --- batches and series ------------------------------------------------------------------------------------
# Arrow type of a batch of 2-D line strips, taken from the SDK itself (list of fixed-size lists of float32)
STRIPS_TYPE = rr.components.LineStrip2DBatch([[[0.0, 0.0], [1.0, 1.0]]]).as_arrow_array().type


def strips_array(points: NDArray[np.float64]) -> pa.Array:
    """Equal-length line strips as one Arrow array, without the SDK's per-strip Python loop.

    Parameters
    ----------
    points : (S, n, 2) float, [m]
        S strips of n points each.
    """
    S, n = points.shape[0], points.shape[1]
    flat = pa.array(np.ascontiguousarray(points, dtype=np.float32).reshape(-1), type=STRIPS_TYPE.value_type.value_type)
    inner = pa.FixedSizeListArray.from_arrays(flat, type=STRIPS_TYPE.value_type)
    return pa.ListArray.from_arrays(pa.array(n * np.arange(S + 1, dtype=np.int32)), inner, type=STRIPS_TYPE)


def log_series(
    rec: rr.RecordingStream, index: list[rr.TimeColumn], path: str, values: NDArray[np.float64], style: rr.SeriesLines
) -> None:
    # one entity, several lines: Scalars with one instance per line, named by a static SeriesLines
    rec.log(path, style, static=True)
    rec.send_columns(path, index, rr.Scalars.columns(scalars=values))


def xy_norm(e: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.concatenate([e, np.linalg.norm(e, axis=-1, keepdims=True)], axis=-1)


def agent_series_style(agent_id: int, color: Any, noun: str = "agent") -> rr.SeriesLines:
    """x, y and norm of one agent's error, named by agent and in its colour; only the norm is shown at
    first (x and y are one click away: the series' visibility in the selection panel)."""
    light = tuple(int(c + (255 - c) * 0.45) for c in color)
    return rr.SeriesLines(
        names=[f"{noun} {agent_id} x [m]", f"{noun} {agent_id} y [m]", f"{noun} {agent_id} [m]"],
        colors=[light, light, tuple(color)],
        widths=[1.0, 1.0, 1.5],
        visible_series=[False, False, True],
    )


def plain_json(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): plain_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain_json(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


# --- world frame and blueprint -----------------------------------------------------------------------------
# Rerun's 2-D views draw y downwards and ignore view coordinates (rerun issue #1387, open), so a map logged
# in world coordinates (x right, y up, as in the paper's figures) shows upside down. The data stay in world
# coordinates; one static transform at ``world`` mirrors y for display, and the map view is rooted above
# it (origin "/", contents ``world/**``), so the mirror applies to everything under ``world``. Labels are
# drawn by the viewer, not transformed, so they stay readable.
WORLD_UP = rr.Transform3D(scale=[1.0, -1.0, 1.0])


def log_world_frame(rec: rr.RecordingStream, ctx: Any) -> None:
    """``world``: the mirror that shows the world's y axis upwards (comment above)."""
    rec.log("world", WORLD_UP, static=True)


def time_trail(*timelines: str) -> rrb.VisibleTimeRanges:
    """Visible time range "from the start to the cursor" on each timeline: segments add up to a trail."""
    start, end = rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.cursor_relative()
    return rrb.VisibleTimeRanges([rrb.VisibleTimeRange(t, start=start, end=end) for t in timelines])
