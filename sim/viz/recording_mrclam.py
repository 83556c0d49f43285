"""Rerun recording of an MRCLAM replay (``cdcl mrclam``, issue 7): its streams, its blueprint, its file.

One job: :func:`record_mrclam` records a replay of the MRCLAM dataset from its record or its output folder,
on ``sim_time`` alone (seconds on the dataset clock): ``world/robots/{true,estimated}/<id>`` (a point) and
``.../<id>/path`` (one segment per sample, a trail), ``world/landmarks`` (static, labelled by subject),
``world/covariance/<id>``, ``world/measurements`` (rays at the times the measurements arrived, accepted and
gated coloured apart), ``world/gps`` (an anchor's fixes), ``plots/position_error/<id>``,
``plots/heading_error/<id>``, ``plots/nees`` and ``run/summary``; its streams are :data:`MRCLAM_STREAMS`.
What it draws like an episode's recording comes from :mod:`sim.viz.recording_common`.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from estimator.models import wrap_angle
from sim.core.atomic import atomic_path
from sim.runs.mrclam import MrclamRun, read_mrclam_run
from sim.viz.recording_common import (
    APPLICATION_ID,
    DISK_ALPHA,
    ESTIMATE_ALPHA,
    ESTIMATE_RADIUS,
    VALUE_LOW_HIGH,
    agent_series_style,
    covariance_ellipses,
    log_series,
    log_world_frame,
    plain_json,
    strips_array,
    time_trail,
    xy_norm,
)

# robot k has the k-th colour of matplotlib's tab10, as in the figures
ROBOT_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
                (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # fmt: skip
LANDMARK = (90, 90, 90)
ACCEPTED = (23, 190, 207, 200)  # measurement rays the filter used
GATED = (255, 0, 255, 255)  # rays its NIS gate rejected
ROBOT_RADIUS = 0.17  # [m] an iRobot Create's footprint
LANDMARK_RADIUS = 0.08  # [m]
GPS_RADIUS = 0.06  # [m]


@dataclass(frozen=True)
class MrclamContext:
    """What the MRCLAM streams read.

    Attributes
    ----------
    summary : mapping
        The ``cdcl mrclam`` record without its arrays (``summary.json``).
    a : mapping
        Its arrays (``sim.runs.mrclam.MrclamRun`` lists them): ``t (K,)`` [s], ``r``, ``r_hat (K, N, 2)`` [m],
        ``theta``, ``theta_hat (K, N)`` [rad], ``P (K, N, 2, 2)`` [m²], ``nees (K, N)``, the measurements
        ``meas_* (M, ...)``, ``landmarks (L, 2)`` [m] and the GPS fixes ``gps_* (G, ...)``.
    index : list of rerun.TimeColumn
        ``sim_time`` [s] of every sample.
    """

    summary: Mapping[str, Any]
    a: Mapping[str, NDArray[Any]]
    index: list[rr.TimeColumn]

    @property
    def ids(self) -> NDArray[np.int64]:
        return np.asarray(self.a["ids"], dtype=np.int64)


def _robot_color(k: int, alpha: int = 255) -> tuple[int, ...]:
    return (*ROBOT_COLORS[k % len(ROBOT_COLORS)], alpha)


def log_mrclam_robots(rec: rr.RecordingStream, ctx: MrclamContext) -> None:
    """``world/robots/{true,estimated}/<id>`` (a point, labelled) and ``.../<id>/path`` (one segment per sample)."""
    t = np.asarray(ctx.a["t"], dtype=np.float64)
    later = [rr.TimeColumn("sim_time", duration=t[1:])]
    for kind, r in (("true", ctx.a["r"]), ("estimated", ctx.a["r_hat"])):
        for k, i in enumerate(ctx.ids):
            path = f"world/robots/{kind}/{int(i)}"
            if kind == "true":
                color, radius = _robot_color(k, DISK_ALPHA), ROBOT_RADIUS
            else:  # the robot's colour, lighter: one colour per robot on the map and in the plots
                color, radius = _robot_color(k, ESTIMATE_ALPHA), ESTIMATE_RADIUS / 2
            style = rr.Points2D.from_fields(radii=radius, colors=color, labels=str(int(i)), show_labels=kind == "true")
            rec.log(path, style, static=True)
            rec.send_columns(path, ctx.index, rr.Points2D.columns(positions=r[:, k]))
            if t.size < 2:
                continue
            # the true path on top (draw order), the estimate thinner and lighter under it
            line = rr.LineStrips2D.from_fields(
                colors=_robot_color(k) if kind == "true" else _robot_color(k, 120),
                radii=rr.Radius.ui_points(2.0 if kind == "true" else 1.0),
                draw_order=30.0 if kind == "true" else 20.0,
            )
            rec.log(f"{path}/path", line, static=True)
            segments = np.stack([r[:-1, k], r[1:, k]], axis=1)  # (K-1, 2, 2)
            rec.send_columns(f"{path}/path", later, rr.LineStrips2D.columns(strips=strips_array(segments)))


def log_mrclam_landmarks(rec: rr.RecordingStream, ctx: MrclamContext) -> None:
    """``world/landmarks``: the surveyed landmarks, static, labelled by subject."""
    labels = [str(int(s)) for s in ctx.a["landmark_ids"]]
    rec.log(
        "world/landmarks",
        rr.Points2D(ctx.a["landmarks"], radii=LANDMARK_RADIUS, colors=LANDMARK, labels=labels, show_labels=True),
        static=True,
    )


def log_mrclam_covariance(rec: rr.RecordingStream, ctx: MrclamContext) -> None:
    """``world/covariance/<id>``: each robot's 95% position ellipse around its estimate (closed strip)."""
    P = np.asarray(ctx.a["P"], dtype=np.float64)
    if np.isnan(P).all():
        return
    ellipses = covariance_ellipses(ctx.a["r_hat"], np.nan_to_num(P))  # (K, N, n, 2)
    for k, i in enumerate(ctx.ids):
        path = f"world/covariance/{int(i)}"
        rec.log(path, rr.LineStrips2D.from_fields(colors=_robot_color(k)), static=True)
        rec.send_columns(path, ctx.index, rr.LineStrips2D.columns(strips=strips_array(ellipses[:, k])))


def measurement_rays(a: Mapping[str, NDArray[Any]]) -> NDArray[np.float64]:
    """(M, 2, 2) [m]: each measurement drawn from its observer's estimated position to the point it measured.

    The range/bearing ``z`` is in the observer's body frame; it is rotated by the observer's estimated
    heading. The replay records the estimate only at its samples (``t``), so the observer's estimated pose
    at a measurement's time is interpolated between the samples around it (the heading along the shorter
    arc; held before the first sample), which is within one sample period of the filter's own.
    """
    t, ids = np.asarray(a["t"], dtype=np.float64), np.asarray(a["ids"])
    meas_t, observer, z = a["meas_t"], a["meas_observer"], np.asarray(a["meas_z"], dtype=np.float64)
    rays = np.empty((meas_t.size, 2, 2))
    for k, i in enumerate(ids):
        mine = observer == i
        tm = meas_t[mine]
        x = np.interp(tm, t, a["r_hat"][:, k, 0])
        y = np.interp(tm, t, a["r_hat"][:, k, 1])
        heading = np.interp(tm, t, np.unwrap(a["theta_hat"][:, k])) + z[mine, 1]
        rays[mine, 0, 0], rays[mine, 0, 1] = x, y
        rays[mine, 1, 0] = x + z[mine, 0] * np.cos(heading)
        rays[mine, 1, 1] = y + z[mine, 0] * np.sin(heading)
    return rays


def _events(event_t: NDArray[np.float64], t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Times at which a stream of events is logged, and how many events fall at each.

    The union of the event times and the samples ``t``: at a sample without an event an empty row is
    logged, so that what arrived at an event shows until the next sample or event, not until the next event.
    """
    times = np.union1d(event_t, t)
    counts = np.zeros(times.size, dtype=np.int64)
    np.add.at(counts, np.searchsorted(times, event_t), 1)
    return times, counts


def log_mrclam_measurements(rec: rr.RecordingStream, ctx: MrclamContext) -> None:
    """``world/measurements``: rays at the times the measurements arrived, accepted and gated coloured apart."""
    a = ctx.a
    order = np.argsort(a["meas_t"], kind="stable")
    meas_t = np.asarray(a["meas_t"], dtype=np.float64)[order]
    rays = measurement_rays(a)[order]
    colors = np.where(np.asarray(a["meas_accepted"], dtype=bool)[order, None], ACCEPTED, GATED).astype(np.uint8)
    times, counts = _events(meas_t, np.asarray(a["t"], dtype=np.float64))
    rec.send_columns(
        "world/measurements",
        [rr.TimeColumn("sim_time", duration=times)],
        rr.LineStrips2D.columns(strips=strips_array(rays), colors=colors).partition(counts),
    )


def log_mrclam_gps(rec: rr.RecordingStream, ctx: MrclamContext) -> None:
    """``world/gps``: the anchor's GPS fixes at their times (accepted and gated coloured apart), when any."""
    gps_t = np.asarray(ctx.a["gps_t"], dtype=np.float64)
    if gps_t.size == 0:
        return
    colors = np.where(np.asarray(ctx.a["gps_accepted"], dtype=bool)[:, None], ACCEPTED, GATED).astype(np.uint8)
    rec.log("world/gps", rr.Points2D.from_fields(radii=GPS_RADIUS), static=True)
    rec.send_columns(
        "world/gps",
        [rr.TimeColumn("sim_time", duration=gps_t)],
        rr.Points2D.columns(positions=ctx.a["gps_z"], colors=colors),
    )


def log_mrclam_errors(rec: rr.RecordingStream, ctx: MrclamContext) -> None:
    """``plots/position_error/<id>`` (x, y, norm [m]) and ``plots/heading_error/<id>`` ([rad], wrapped)."""
    position = xy_norm(ctx.a["r_hat"] - ctx.a["r"])  # (K, N, 3)
    heading = wrap_angle(ctx.a["theta_hat"] - ctx.a["theta"])  # (K, N)
    for k, i in enumerate(ctx.ids):
        style = agent_series_style(int(i), _robot_color(k)[:3], noun="robot")
        log_series(rec, ctx.index, f"plots/position_error/{int(i)}", position[:, k], style)
        log_series(rec, ctx.index, f"plots/heading_error/{int(i)}", heading[:, k, None],
                rr.SeriesLines(names=f"robot {int(i)} [rad]", colors=_robot_color(k)))  # fmt: skip


def log_mrclam_nees(rec: rr.RecordingStream, ctx: MrclamContext) -> None:
    """``plots/nees``: the robots' mean position NEES divided by 2 (1 is ideal, as ``anees``), with the
    summary's 95% interval ``nees_bounds`` when it has one."""
    mean = np.asarray(ctx.a["nees"], dtype=np.float64).mean(axis=1) / 2.0
    if np.isnan(mean).all():
        return
    n = ctx.ids.size
    names, columns = [f"mean NEES / 2 of {n} robots"], [mean]
    bounds = ctx.summary.get("nees_bounds")
    if bounds is not None:
        names += ["95% low", "95% high"]
        columns += [np.full_like(mean, bounds[0]), np.full_like(mean, bounds[1])]
    style = rr.SeriesLines(names=names, colors=VALUE_LOW_HIGH[: len(names)])
    log_series(rec, ctx.index, "plots/nees", np.column_stack(columns), style)


def log_mrclam_summary(rec: rr.RecordingStream, ctx: MrclamContext) -> None:
    """``run/summary``: the ``summary.json`` record as a static markdown document."""
    s = ctx.summary
    text = json.dumps(plain_json(s), indent=2)
    title = f"# {s.get('dataset')}: {s.get('estimator')} filter, {s.get('measurement_set')} measurements"
    rec.log("run/summary", rr.TextDocument(f"{title}\n\n```json\n{text}\n```\n", media_type=rr.MediaType.MARKDOWN),
            static=True)  # fmt: skip


MRCLAM_STREAMS: tuple[Callable[[rr.RecordingStream, MrclamContext], None], ...] = (
    log_world_frame,
    log_mrclam_summary,
    log_mrclam_landmarks,
    log_mrclam_robots,
    log_mrclam_covariance,
    log_mrclam_measurements,
    log_mrclam_gps,
    log_mrclam_errors,
    log_mrclam_nees,
)


def mrclam_blueprint(ids: NDArray[np.int64]) -> rrb.Blueprint:
    """The arena map (paths as trails) beside tabs of position error, heading error and NEES, and the summary."""
    trail = time_trail("sim_time")
    paths = [f"world/robots/{kind}/{int(i)}/path" for kind in ("true", "estimated") for i in ids]
    world = rrb.Spatial2DView(name="arena (x right, y up)", origin="/", contents=["+ /world/**"],
                              overrides=dict.fromkeys(paths, trail))  # fmt: skip
    plots = rrb.Vertical(
        rrb.Tabs(
            rrb.TimeSeriesView(
                name="position error", origin="plots/position_error", plot_legend=rrb.PlotLegend(visible=False)
            ),
            rrb.TimeSeriesView(
                name="heading error", origin="plots/heading_error", plot_legend=rrb.PlotLegend(visible=False)
            ),
            rrb.TimeSeriesView(name="NEES", origin="plots/nees"),
        ),
        rrb.TextDocumentView(name="summary", origin="run/summary"),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(rrb.Horizontal(world, plots, column_shares=[3, 2]), rrb.TimePanel(timeline="sim_time"))


def _mrclam_context(run: MrclamRun | str | Path) -> MrclamContext:
    if isinstance(run, str | Path):
        run = read_mrclam_run(run)
    if run.arrays is None:
        raise ValueError("the MRCLAM run has no arrays (run_mrclam(..., keep_arrays=True) keeps them)")
    t = np.asarray(run.arrays["t"], dtype=np.float64)
    return MrclamContext(run.summary, run.arrays, [rr.TimeColumn("sim_time", duration=t)])


def record_mrclam(path: str | Path, run: MrclamRun | str | Path) -> Path:
    """Write the recording of an MRCLAM replay to ``path`` (``run.rrd``), atomically, with its blueprint.

    Parameters
    ----------
    path : str or Path
        The ``.rrd`` file; it appears only once complete.
    run : MrclamRun, str or Path
        The run ``sim.datasets.mrclam.replay.run_mrclam`` returned (with its arrays), or the folder
        ``sim.runs.mrclam.write_mrclam_run`` wrote it into (``summary.json`` and ``trajectory.npz``).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    RunFolderError
        When ``run`` is a folder that holds no MRCLAM outputs.
    ValueError
        When the run kept no arrays.
    """
    path = Path(path)
    ctx = _mrclam_context(run)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
        rec.save(str(tmp), default_blueprint=mrclam_blueprint(ctx.ids))
        with rec:
            for stream in MRCLAM_STREAMS:
                stream(rec, ctx)
        rec.disconnect()
    return path
