"""The UTIAS Multi-Robot Cooperative Localization and Mapping dataset (MRCLAM): loader and replay.

Leung, Halpern, Barfoot, Liu, "The UTIAS Multi-Robot Cooperative Localization and Mapping Dataset",
IJRR 30(8), 2011. Five iRobot Create robots (subjects 1-5) drive among 15 landmarks (subjects 6-20) in an
indoor arena; Vicon ground truth. One dataset folder holds, whitespace separated with ``#`` headers and
times in UNIX seconds:

``Barcodes.dat``               subject, barcode
``Landmark_Groundtruth.dat``   subject, x [m], y [m], x std [m], y std [m]
``RobotN_Groundtruth.dat``     time, x [m], y [m], heading [rad] (Vicon, about 60 Hz)
``RobotN_Odometry.dat``        time, forward speed [m/s], yaw rate [rad/s] (commands, about 100 Hz)
``RobotN_Measurement.dat``     time, **barcode**, range [m], bearing [rad] in the robot's frame

:func:`load_dataset` reads any of the nine datasets: it maps barcodes to subjects (a barcode that is in no
subject's row is a misread of the camera: dropped and counted), puts every stream on one clock (seconds
since the first ground-truth sample of any robot) and interpolates ground truth, the heading on the circle.

:func:`run_mrclam` replays odometry and measurements in time order through
:class:`estimator.unicycle.UnicycleCL` and scores the estimate against ground truth (the ``cdcl mrclam``
record of DESIGN.md section 6); :func:`write_outputs` writes ``summary.json`` and ``trajectory.npz``.
The noise model and what it was fitted on are in :data:`NOISE` and :func:`calibrate`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator.consistency import average_bounds, nees
from estimator.unicycle import UnicycleCL, odometry_increments

ROBOT_IDS = (1, 2, 3, 4, 5)
LANDMARK_IDS = tuple(range(6, 21))


class MrclamError(ValueError):
    """Bad input to the loader or the replay (the message says what): the command line's exit code 2."""


class DatasetError(MrclamError):
    """A dataset folder that is missing files or holds malformed ones (the message names the file)."""


# ----------------------------------------------------------------------------------------------------------
# loading


def _read_table(path: Path, columns: int) -> NDArray[np.float64]:
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    try:
        with open(path) as f:
            rows = [line.split() for line in f if line.strip() and not line.lstrip().startswith("#")]
        data = np.array(rows, dtype=np.float64).reshape(len(rows), -1)
    except ValueError as err:
        raise DatasetError(f"{path}: not a table of numbers ({err})") from None
    if data.shape[1] != columns:
        raise DatasetError(f"{path}: expected {columns} columns, got {data.shape[1]}")
    if not np.isfinite(data).all():
        raise DatasetError(f"{path}: non-finite values")
    return data


def _sorted_by_time(data: NDArray[np.float64], path: Path) -> NDArray[np.float64]:
    if data.shape[0] == 0:
        raise DatasetError(f"{path}: no rows")
    if np.any(np.diff(data[:, 0]) < 0):  # never seen in the published files; cheap insurance
        data = data[np.argsort(data[:, 0], kind="stable")]
    return data


@dataclass(frozen=True)
class Robot:
    """One robot's streams on the dataset's clock.

    Attributes
    ----------
    id : int
        Subject number, 1-5.
    groundtruth : (K, 4) float
        Columns time [s], x [m], y [m], heading [rad] (wrapped to [-π, π)).
    odometry : (K, 3) float
        Columns time [s], forward speed v [m/s], yaw rate ω [rad/s].
    measurements : (M, 4) float
        Columns time [s], subject (robot 1-5 or landmark 6-20, as a float), range [m], bearing [rad].
    unknown_barcodes : int
        Measurement rows dropped because their barcode belongs to no subject (a misread) or to the
        observer itself.
    """

    id: int
    groundtruth: NDArray[np.float64]
    odometry: NDArray[np.float64]
    measurements: NDArray[np.float64]
    unknown_barcodes: int
    _heading_unwrapped: NDArray[np.float64] = field(repr=False)

    def pose_at(self, t: ArrayLike) -> NDArray[np.float64]:
        """Ground-truth pose interpolated at times ``t`` (linear in x, y; heading along the shorter arc).

        Parameters
        ----------
        t : (M,) float, [s]
            Times on the dataset clock; outside the ground-truth span the end sample is held.

        Returns
        -------
        (M, 3) float, [m, m, rad]
            ``[x, y, θ]``, θ wrapped to [-π, π).
        """
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        g = self.groundtruth
        out = np.empty((t.size, 3))
        out[:, 0] = np.interp(t, g[:, 0], g[:, 1])
        out[:, 1] = np.interp(t, g[:, 0], g[:, 2])
        out[:, 2] = _wrap(np.interp(t, g[:, 0], self._heading_unwrapped))
        return out


@dataclass(frozen=True)
class Dataset:
    """An MRCLAM dataset on one clock.

    Attributes
    ----------
    name : str
        The folder's name (``MRCLAM_Dataset7``).
    path : Path
    t0 : float
        UNIX time of the clock's zero [s]: the first ground-truth sample of any robot.
    start, end : float
        The span [s] on which every robot has ground truth (the scored span).
    robots : tuple of Robot
        Robots 1-5 in id order.
    landmark_ids : (L,) int
        Subjects 6-20.
    landmarks : (L, 2) float, [m]
        Surveyed landmark positions, rows in ``landmark_ids`` order.
    landmark_std : (L, 2) float, [m]
        Their standard deviations on each axis.
    barcodes : dict of int to int
        Barcode -> subject.
    """

    name: str
    path: Path
    t0: float
    start: float
    end: float
    robots: tuple[Robot, ...]
    landmark_ids: NDArray[np.int64]
    landmarks: NDArray[np.float64]
    landmark_std: NDArray[np.float64]
    barcodes: dict[int, int]

    @property
    def duration(self) -> float:
        """Length of the scored span, in seconds."""
        return self.end - self.start

    def robot(self, robot_id: int) -> Robot:
        """The robot with subject number ``robot_id`` (1-5)."""
        for r in self.robots:
            if r.id == int(robot_id):
                return r
        raise KeyError(f"{self.name}: no robot {robot_id!r}; robots are {[r.id for r in self.robots]}")

    def landmark(self, subject: int) -> NDArray[np.float64]:
        """Surveyed position (2,) [m] of landmark ``subject`` (6-20)."""
        k = np.flatnonzero(self.landmark_ids == int(subject))
        if k.size != 1:
            raise KeyError(f"{self.name}: no landmark {subject!r}")
        return self.landmarks[k[0]].copy()


def _wrap(a: ArrayLike) -> NDArray[np.float64]:
    return np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi


def load_dataset(path: str | Path) -> Dataset:
    """Read an MRCLAM dataset folder (any of the nine).

    Parameters
    ----------
    path : str or Path
        The folder holding ``Barcodes.dat``, ``Landmark_Groundtruth.dat`` and ``Robot{1..5}_*.dat``.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        When the folder or a file is missing or malformed (the message names the file).
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: not a folder (an MRCLAM dataset folder, e.g. MRCLAM_Dataset7)")
    bc = _read_table(path / "Barcodes.dat", 2).astype(np.int64)
    barcodes = {int(b): int(s) for s, b in bc}
    subjects = set(barcodes.values())
    if not set(ROBOT_IDS) | set(LANDMARK_IDS) <= subjects or len(barcodes) != len(bc):
        raise DatasetError(f"{path / 'Barcodes.dat'}: expected distinct barcodes of subjects 1-20")
    lm = _read_table(path / "Landmark_Groundtruth.dat", 5)
    lm = lm[np.argsort(lm[:, 0])]
    landmark_ids = lm[:, 0].astype(np.int64)
    if not set(landmark_ids) <= set(LANDMARK_IDS):
        raise DatasetError(f"{path / 'Landmark_Groundtruth.dat'}: subjects must be landmarks 6-20")

    raw = []
    for rid in ROBOT_IDS:
        files = [path / f"Robot{rid}_{kind}.dat" for kind in ("Groundtruth", "Odometry", "Measurement")]
        g, o, m = (_sorted_by_time(_read_table(f, c), f) for f, c in zip(files, (4, 3, 4), strict=True))
        raw.append((g, o, m))
    t0 = min(g[0, 0] for g, _, _ in raw)

    # A lookup table barcode -> subject (-1: unknown barcode, a misread).
    table = np.full(max(barcodes) + 1, -1, dtype=np.int64)
    table[list(barcodes)] = list(barcodes.values())
    robots = []
    for rid, (g, o, m) in zip(ROBOT_IDS, raw, strict=True):
        g, o, m = g.copy(), o.copy(), m.copy()
        for a in (g, o, m):
            a[:, 0] -= t0
        g[:, 3] = _wrap(g[:, 3])
        code = m[:, 1].astype(np.int64)
        subject = np.where((code >= 0) & (code < table.size), table[np.clip(code, 0, table.size - 1)], -1)
        known = (subject > 0) & (subject != rid)
        m[:, 1] = subject
        robots.append(Robot(rid, g, o, m[known], int((~known).sum()), np.unwrap(g[:, 3])))
    start = max(r.groundtruth[0, 0] for r in robots)
    end = min(r.groundtruth[-1, 0] for r in robots)
    return Dataset(
        name=path.name,
        path=path,
        t0=float(t0),
        start=float(start),
        end=float(end),
        robots=tuple(robots),
        landmark_ids=landmark_ids,
        landmarks=lm[:, 1:3].copy(),
        landmark_std=lm[:, 3:5].copy(),
        barcodes=barcodes,
    )


# ----------------------------------------------------------------------------------------------------------
# noise model


@dataclass(frozen=True)
class NoiseModel:
    """Odometry correction and noise, and measurement noise, of an MRCLAM replay (fitted by :func:`calibrate`).

    Odometry: the robot moves as ``v_true(t) = v_scale · v(t - odometry_delay)``,
    ``ω_true(t) = omega_scale · ω(t - odometry_delay)`` (the logged values are commands: the robot follows
    them late and short), with white noise of variance rates ``q_v = v_noise² · |v|`` [m²/s] on the speed
    and ``q_ω = omega_noise² · |ω| + omega_drift² · [moving]`` [rad²/s] on the yaw rate: the distance error
    grows with the distance travelled, the heading error with the angle turned and the time spent moving;
    nothing accrues while a robot stands (zero commands).

    Measurements: range ``σ_ρ = range_std + range_std_per_m · ρ`` (landmarks and robots alike), bearing
    ``σ_β = bearing_std[observer]`` (each robot's camera has its own). No bias is removed: robot ranges
    read 3-6 cm long (the dataset's README says +0.04 m), but landmark ranges read 1-4 cm long at the same
    distances, so correcting robot ranges alone sets the two against each other and made the filter worse
    (tried on the fit window with an earlier version of this model: mean RMSE 0.087 -> 0.090 m, ANEES
    1.9 -> 2.2); per-camera bearing biases (-0.006 to +0.004 rad) changed nothing measurable. Errors of
    repeated measurements of the same observer-subject pair are strongly correlated in time (persistent
    biases): each variance is multiplied by the number of measurements of that pair in the last
    ``correlation_time`` seconds (itself included), so that a burst of n nearly identical errors carries
    about the information of one measurement, not of n; and by ``inflation``. Tuples are per observer, in
    id order.
    """

    odometry_delay: float  # [s]
    v_scale: float  # [1]
    omega_scale: float  # [1]
    v_noise: float  # [m^0.5]
    omega_noise: float  # [rad^0.5]
    omega_drift: float  # [rad/s^0.5]
    range_std: float  # [m]
    range_std_per_m: float  # [1]
    bearing_std: tuple[float, ...]  # [rad]
    correlation_time: float = 0.0  # [s]
    inflation: float = 1.0  # [1]
    fitted_on: str = "not fitted"

    def as_dict(self) -> dict[str, Any]:
        """Plain data (for summary.json)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


FIT_WINDOW = (600.0, 900.0)  # [s] of Dataset 7 the noise is fitted on; the acceptance runs score 0-600 s
FIT_HORIZON = 16.0  # [s] odometry noise fit horizon (see NOISE)
FIT_INFLATION = 2.0  # measurement variance inflation (see NOISE)

NOISE = NoiseModel(
    odometry_delay=0.22,
    v_scale=0.9194,
    omega_scale=0.9275,
    v_noise=0.1046,
    omega_noise=0.1567,
    omega_drift=0.0,
    range_std=0.0,
    range_std_per_m=0.04236,
    bearing_std=(0.02500, 0.008990, 0.008410, 0.01162, 0.005353),
    correlation_time=5.073,
    inflation=FIT_INFLATION,
    fitted_on="MRCLAM_Dataset7 600-900 s, odometry horizon 16 s, inflation 2",
)
"""The default noise model: ``calibrate(Dataset 7, FIT_WINDOW, FIT_HORIZON, FIT_INFLATION)``, rounded.

Everything is fitted on 600-900 s of Dataset 7 against its ground truth (:func:`calibrate` says how); the
acceptance figures are scored on 0-600 s, which no fitted parameter saw. Two settings are choices, made
on results of the joint filter (all measurements) on the fit window: the odometry-noise horizon, 16 s
rather than 8 s (the errors are correlated in time, so rates fitted over short intervals understate the
long stretches without measurements: dead reckoning alone over the fit window has ANEES 4.5 with the
1 s rates, 2.3 with 8 s, 1.6 with 16 s), and the inflation 2 (fit-window ANEES 2.5 without it, 1.8 with
it, 1.5 with 4; mean RMSE 0.091, 0.089, 0.091 m), by the rule "ANEES at most 2.5 on the fit window, then
the smallest error". The correlation time is where the residuals' autocorrelation falls to 1/e. Fitted
on 0-600 s instead, the parameters move little: delay 0.24 s, scales 0.889 and 0.934, range spread
3.7% of the range plus 2 cm, correlation time 4.4 s (``bench/bench_mrclam.py`` prints both).
"""

STRAIGHTFORWARD = replace(
    NOISE,
    odometry_delay=0.0,
    v_scale=1.0,
    omega_scale=1.0,
    v_noise=0.04663,
    omega_noise=0.09395,
    omega_drift=0.01071,
    correlation_time=0.0,
    inflation=1.0,
    fitted_on="MRCLAM_Dataset7 600-900 s as white noise: odometry horizon 1 s, no delay, no scale, no correlation",
)
"""The "before" model: the same fitted spreads, as a straightforward EKF would take them (independent
white noise, odometry as logged, odometry noise fitted over 1 s). Overconfident: with the joint filter
and all measurements ANEES 12 on the fit window and 19 on the scored one (``bench/bench_mrclam.py``)."""


def _zoh(times: NDArray[np.float64], values: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Values held from each time stamp to the next, zero before the first."""
    j = np.searchsorted(times, t, side="right") - 1
    return np.where(j >= 0, values[np.clip(j, 0, None)], 0.0)


def _robust_std(x: NDArray[np.float64]) -> float:
    """Scaled median absolute deviation: the standard deviation of the bulk, blind to the heavy tails."""
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def _gated_std(x: NDArray[np.float64], k: float = 3.7) -> float:
    """Standard deviation of what a ``k``-sigma gate keeps, by fixed-point iteration from the robust one.

    The tails are heavy: the MAD describes the bulk only, the plain standard deviation is dominated by
    misreads the filter's gate rejects anyway (k = 3.7 is the 0.999 chi-square(2) gate's radius).
    """
    centre, s = float(np.median(x)), _robust_std(x)
    for _ in range(100):
        s_new = float(np.std(x[np.abs(x - centre) < k * s]))
        if abs(s_new - s) < 1e-9:
            break
        s = s_new
    return s


def odometry_windows(
    data: Dataset, window: tuple[float, float], delay: float, horizon: float, step: float = 0.01
) -> dict[str, NDArray[np.float64]]:
    """Ground-truth motion against integrated odometry over consecutive intervals of ``horizon`` seconds.

    Returns arrays (one row per interval, all robots concatenated): ``ds_true``, ``dtheta_true`` (distance
    along the heading [m] and heading change [rad] from ground truth), ``ds_odo``, ``dtheta_odo`` (the
    integrated commands delayed by ``delay``), ``turned`` (∫|ω| dt [rad]), ``moving`` (time with nonzero
    commands [s]), ``robot`` (id).
    """
    g = np.arange(window[0], window[1], step)
    n = int(round(horizon / step))
    out: dict[str, list[NDArray[np.float64]]] = {}
    for r in data.robots:
        p = r.pose_at(g)
        th = np.unwrap(p[:, 2])
        v = _zoh(r.odometry[:, 0], r.odometry[:, 1], g - delay)[:-1]
        w = _zoh(r.odometry[:, 0], r.odometry[:, 2], g - delay)[:-1]
        along = np.diff(p[:, 0]) * np.cos(th[:-1]) + np.diff(p[:, 1]) * np.sin(th[:-1])
        W = (g.size - 1) // n

        def per_interval(a: NDArray[np.float64], W: int = W) -> NDArray[np.float64]:
            return a[: W * n].reshape(W, n).sum(axis=1)

        cols = {
            "ds_true": per_interval(along),
            "dtheta_true": per_interval(np.diff(th)),
            "ds_odo": per_interval(v * step),
            "dtheta_odo": per_interval(w * step),
            "turned": per_interval(np.abs(w) * step),
            "moving": per_interval(((v != 0) | (w != 0)) * step),
            "robot": np.full(W, float(r.id)),
        }
        for k, a in cols.items():
            out.setdefault(k, []).append(a)
    return {k: np.concatenate(a) for k, a in out.items()}


def measurement_residuals(data: Dataset, window: tuple[float, float]) -> NDArray[np.float64]:
    """Range and bearing residuals of every measurement against interpolated ground truth.

    Returns
    -------
    (M, 6) float
        Columns time [s], observer id, subject, range residual [m], bearing residual [rad], true range [m].
    """
    rows = []
    for r in data.robots:
        m = r.measurements
        m = m[(m[:, 0] >= window[0]) & (m[:, 0] < window[1])]
        p = r.pose_at(m[:, 0])
        subject = m[:, 1].astype(np.int64)
        target = np.full((m.shape[0], 2), np.nan)
        for s in np.unique(subject):
            k = subject == s
            if s in ROBOT_IDS:
                target[k] = data.robot(s).pose_at(m[k, 0])[:, :2]
            elif s in data.landmark_ids:
                target[k] = data.landmark(s)
        d = target - p[:, :2]
        rho = np.hypot(d[:, 0], d[:, 1])
        bearing = _wrap(np.arctan2(d[:, 1], d[:, 0]) - p[:, 2])
        rows.append(np.column_stack([m[:, 0], np.full(m.shape[0], r.id), subject, m[:, 2] - rho,
                                     _wrap(m[:, 3] - bearing), rho]))  # fmt: skip
    out = np.concatenate(rows)
    return out[np.isfinite(out).all(axis=1)]


def residual_correlation(
    res: NDArray[np.float64], noise: NoiseModel, lags: ArrayLike = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Autocorrelation over time of the normalized residuals of repeated measurements of the same pair.

    Each residual is divided by its modelled standard deviation;
    residuals beyond the 0.999 gate (3.7 σ) are left out. For every observer-subject pair, the products of
    all residual pairs are binned by their time difference; a bin's correlation is its mean product over
    the variance of all residuals (no per-pair mean is removed: a pair's persistent bias is exactly the
    correlation looked for).

    Parameters
    ----------
    res : (M, 6) float
        From :func:`measurement_residuals`.
    noise : NoiseModel
        Supplies the standard deviations.
    lags : (B+1,) float, [s]
        Bin edges of the time difference.

    Returns
    -------
    centres : (B,) float, [s]
        Mean time difference in each bin.
    range_corr, bearing_corr : (B,) float
    """
    edges = np.asarray(lags, dtype=np.float64)
    observer = res[:, 1].astype(np.int64) - 1
    e_r = res[:, 3] / (noise.range_std + noise.range_std_per_m * res[:, 5])
    e_b = res[:, 4] / np.asarray(noise.bearing_std)[observer]
    keep = (np.abs(e_r) < 3.7) & (np.abs(e_b) < 3.7)
    res, e = res[keep], np.column_stack([e_r[keep], e_b[keep]])
    e = e - e.mean(axis=0)
    var = e.var(axis=0)
    B = edges.size - 1
    sums, lag_sum, counts = np.zeros((B, 2)), np.zeros(B), np.zeros(B)
    pair = res[:, 1] * 100 + res[:, 2]
    for p in np.unique(pair):
        k = np.flatnonzero(pair == p)
        if k.size < 2:
            continue
        i, j = np.triu_indices(k.size, 1)
        dt = np.abs(res[k[j], 0] - res[k[i], 0])
        b = np.searchsorted(edges, dt, side="right") - 1
        ok = (b >= 0) & (b < B)
        np.add.at(sums, b[ok], e[k[i[ok]]] * e[k[j[ok]]])
        np.add.at(lag_sum, b[ok], dt[ok])
        np.add.at(counts, b[ok], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = sums / counts[:, None] / var
        centres = lag_sum / counts
    return centres, corr[:, 0], corr[:, 1]


def calibrate(
    data: Dataset,
    window: tuple[float, float] = FIT_WINDOW,
    horizon: float = FIT_HORIZON,
    inflation: float = FIT_INFLATION,
) -> NoiseModel:
    """Fit the noise model to a time window of a dataset against its ground truth.

    Odometry (:func:`odometry_windows`): the delay is the one (0 to 0.5 s, step 0.01 s) whose delayed
    commands best explain the ground-truth heading changes over 0.5 s intervals; the team's speed and
    yaw-rate scales are least-squares ratios of true to commanded motion over 1 s intervals (per-robot
    scales and yaw-rate biases were tried: they change between time windows, sign included, so they are not
    fitted); the noise rates are fitted to the residual growth over ``horizon``-second intervals:
    ``v_noise² = Σ e_s² / Σ |Δs|``, and ``omega_noise², omega_drift²`` by nonnegative least squares of
    ``e_θ²`` on (∫|ω| dt, moving time). The errors are correlated in time, so the fitted rates grow with the
    horizon; a long horizon fits the long stretches without measurements.

    Measurements (:func:`measurement_residuals`): spreads are standard deviations of what a 3.7-sigma gate
    keeps (:func:`_gated_std`; the 0.999 chi-square(2) gate of the filter), since the tails are heavy. The
    range spread grows with the range: a line through the spreads of 1 m range bins, weighted by the square
    root of their counts.
    The correlation time is where the mean of the range and bearing autocorrelations of repeated
    measurements (:func:`residual_correlation`) falls to 1/e, linearly interpolated between lag bins.

    Parameters
    ----------
    data : Dataset
    window : (float, float)
        Fitting window [s] on the dataset clock.
    horizon : float
        Interval [s] of the odometry noise fit.
    inflation : float
        Stored in the model (it multiplies the measurement variances); a choice, not fitted here.

    Returns
    -------
    NoiseModel
    """
    from scipy.optimize import nnls

    best = None
    for delay in np.arange(0.0, 0.501, 0.01):
        o = odometry_windows(data, window, delay, 0.5)
        cost = float(np.sum((o["dtheta_true"] - o["dtheta_odo"] * (o["dtheta_odo"] @ o["dtheta_true"])
                             / (o["dtheta_odo"] @ o["dtheta_odo"])) ** 2))  # fmt: skip
        if best is None or cost < best[1]:
            best = (round(float(delay), 2), cost)
    delay = best[0]
    o = odometry_windows(data, window, delay, 1.0)
    v_scale = float(o["ds_odo"] @ o["ds_true"] / (o["ds_odo"] @ o["ds_odo"]))
    omega_scale = float(o["dtheta_odo"] @ o["dtheta_true"] / (o["dtheta_odo"] @ o["dtheta_odo"]))
    o = odometry_windows(data, window, delay, horizon)
    e_s = o["ds_true"] - v_scale * o["ds_odo"]
    e_t = o["dtheta_true"] - omega_scale * o["dtheta_odo"]
    v_noise = float(np.sqrt(np.sum(e_s**2) / np.sum(np.abs(v_scale * o["ds_odo"]))))
    coef, _ = nnls(np.column_stack([omega_scale * o["turned"], o["moving"]]), e_t**2)

    res = measurement_residuals(data, window)
    e_r, rho = res[:, 3], res[:, 5]
    centres, spreads, counts = [], [], []
    for lo in np.arange(np.floor(rho.min()), np.ceil(rho.max()), 1.0):
        k = (rho >= lo) & (rho < lo + 1.0)
        if k.sum() >= 30:
            centres.append(np.median(rho[k]))
            spreads.append(_gated_std(e_r[k]))
            counts.append(k.sum())
    wts = np.sqrt(np.asarray(counts, dtype=np.float64))
    (a, b), *_ = np.linalg.lstsq(np.column_stack([np.ones(len(centres)), centres]) * wts[:, None],
                                 np.asarray(spreads) * wts, rcond=None)  # fmt: skip
    bearing_std = tuple(_gated_std(res[res[:, 1] == rid, 4]) for rid in ROBOT_IDS)
    model = NoiseModel(
        odometry_delay=delay,
        v_scale=v_scale,
        omega_scale=omega_scale,
        v_noise=v_noise,
        omega_noise=float(np.sqrt(coef[0])),
        omega_drift=float(np.sqrt(coef[1])),
        range_std=float(max(a, 0.0)),
        range_std_per_m=float(b),
        bearing_std=bearing_std,
        inflation=inflation,
        fitted_on=f"{data.name} {window[0]:g}-{window[1]:g} s, odometry horizon {horizon:g} s, inflation {inflation:g}",
    )
    # Correlation time: where the mean of the range and bearing autocorrelations falls to 1/e.
    centres, rc, bc = residual_correlation(res, model)
    mean_corr = 0.5 * (rc + bc)
    below = np.flatnonzero(mean_corr < np.exp(-1.0))
    if below.size == 0 or below[0] == 0:
        tau = float(centres[-1] if below.size == 0 else centres[0])
    else:
        k = below[0]
        x0, x1, y0, y1 = centres[k - 1], centres[k], mean_corr[k - 1], mean_corr[k]
        tau = float(x0 + (y0 - np.exp(-1.0)) * (x1 - x0) / (y0 - y1))
    return replace(model, correlation_time=tau)


# ----------------------------------------------------------------------------------------------------------
# replay

MEASUREMENT_SETS = ("landmarks", "robots", "all")
ESTIMATORS = ("joint", "decentralized", "naive", "odometry")
GPS_STD = 0.05  # [m] on each axis: the anchor's GPS (simulated from its ground truth)
GPS_PERIOD = 1.0  # [s]


def _repeats(t: NDArray[np.float64], pair: NDArray[np.int64], window: float) -> NDArray[np.float64]:
    """Number of measurements of the same pair in ``(t - window, t]``, for each measurement (itself included).

    Parameters
    ----------
    t : (M,) float, [s]
    pair : (M,) int
        A label of each measurement's observer-subject pair.
    window : float, [s]
        All ones when ``<= 0``.
    """
    if window <= 0 or t.size == 0:
        return np.ones(t.size)
    _, label = np.unique(pair, return_inverse=True)
    # One sorted key: pairs are separated by more than the span of the times plus the window, so a search
    # for (t - window) never lands in another pair's run.
    span = float(t.max() - t.min()) + 2.0 * window + 1.0
    key = label * span + (t - t.min())
    order = np.argsort(key, kind="stable")
    k = key[order]
    count = np.arange(k.size) - np.searchsorted(k, k - window, side="right") + 1
    out = np.empty(t.size)
    out[order] = count
    return out


@dataclass(frozen=True)
class _Replay:
    """The replay's measurements and event schedule on ``(t_start, t_end]``."""

    times: NDArray[np.float64]  # (E,) event times
    meas: NDArray[np.float64]  # (M, 5) time, observer row, subject row, range, bearing
    subject_id: NDArray[np.int64]  # (M,) subject number of each measurement
    R: NDArray[np.float64]  # (M, 2, 2)
    m_slices: NDArray[np.int64]  # (E, 2) measurement rows [begin, end) of each event
    gps_event: NDArray[np.int64]  # (E,) GPS fix index or -1
    sample_event: NDArray[np.int64]  # (E,) sample index or -1
    samples: NDArray[np.float64]  # (K,) sample times
    gps_t: NDArray[np.float64]  # (G,) fix times


def _schedule(
    data: Dataset, measurements: str, noise: NoiseModel, t_start: float, t_end: float, sample_period: float,
    gps_period: float | None,
) -> _Replay:  # fmt: skip
    N = len(data.robots)
    lm_row = {int(s): N + k for k, s in enumerate(data.landmark_ids)}
    tables, subjects = [], []
    for row, r in enumerate(data.robots):
        m = r.measurements
        m = m[(m[:, 0] > t_start) & (m[:, 0] <= t_end)]
        subject = m[:, 1].astype(np.int64)
        is_robot = np.isin(subject, [x.id for x in data.robots])
        want = {"landmarks": ~is_robot, "robots": is_robot, "all": np.ones_like(is_robot)}[measurements]
        want &= is_robot | np.isin(subject, data.landmark_ids)
        m, subject, is_robot = m[want], subject[want], is_robot[want]
        target = np.array([s - 1 if rob else lm_row[int(s)] for s, rob in zip(subject, is_robot, strict=True)])
        tables.append(np.column_stack([m[:, 0], np.full(len(m), row), target.reshape(-1), m[:, 2], m[:, 3]]))
        subjects.append(subject)
    meas = np.concatenate(tables)
    subject_id = np.concatenate(subjects)
    order = np.argsort(meas[:, 0], kind="stable")
    meas, subject_id = meas[order], subject_id[order]
    repeats = _repeats(meas[:, 0], (meas[:, 1] * 1000 + meas[:, 2]).astype(np.int64), noise.correlation_time)
    sigma_r = noise.range_std + noise.range_std_per_m * meas[:, 3]
    sigma_b = np.asarray(noise.bearing_std)[meas[:, 1].astype(np.int64)]
    R = np.zeros((len(meas), 2, 2))
    R[:, 0, 0] = noise.inflation * repeats * sigma_r**2
    R[:, 1, 1] = noise.inflation * repeats * sigma_b**2

    def grid(period: float) -> NDArray[np.float64]:
        return t_start + period * np.arange(1, int(np.floor((t_end - t_start) / period + 1e-9)) + 1)

    samples = grid(sample_period)
    gps_t = np.empty(0) if gps_period is None else grid(gps_period)
    times, inverse = np.unique(np.concatenate([meas[:, 0], gps_t, samples]), return_inverse=True)
    n_m, n_g = len(meas), gps_t.size
    events = np.arange(times.size)
    meas_event = inverse[:n_m]
    m_slices = np.column_stack(
        [np.searchsorted(meas_event, events, "left"), np.searchsorted(meas_event, events, "right")]
    )
    gps_event = np.full(times.size, -1)
    gps_event[inverse[n_m : n_m + n_g]] = np.arange(n_g)
    sample_event = np.full(times.size, -1)
    sample_event[inverse[n_m + n_g :]] = np.arange(samples.size)
    return _Replay(times, meas, subject_id, R, m_slices, gps_event, sample_event, samples, gps_t)


def odometry_increments_of(
    robot: Robot, noise: NoiseModel, query: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A robot's corrected odometry integrated between consecutive query times (the noise model's motion).

    Returns ``delta`` (E-1, 3) and ``cov`` (E-1, 3, 3) of :func:`estimator.unicycle.odometry_increments`.
    """
    o = robot.odometry
    v = noise.v_scale * o[:, 1]
    w = noise.omega_scale * o[:, 2]
    moving = ((o[:, 1] != 0) | (o[:, 2] != 0)).astype(np.float64)
    qv = noise.v_noise**2 * np.abs(v)
    qw = noise.omega_noise**2 * np.abs(w) + noise.omega_drift**2 * moving
    return odometry_increments(o[:, 0] + noise.odometry_delay, v, w, qv, qw, query)


def run_mrclam(
    dataset: str | Path | Dataset,
    estimator: str = "joint",
    measurements: str = "all",
    anchor: int | None = None,
    duration: float | None = None,
    *,
    start: float = 0.0,
    noise: NoiseModel | None = None,
    gps_std: float = GPS_STD,
    gps_period: float = GPS_PERIOD,
    sample_period: float = 0.1,
    initial_position_std: float = 0.02,
    initial_heading_std: float = 0.02,
    gate_probability: float | None = 0.999,
    neighbors: dict[int, list[int]] | None = None,
    seed: int = 0,
    keep_arrays: bool = True,
) -> dict[str, Any]:
    """Replay an MRCLAM dataset through a cooperative-localization filter and score it against ground truth.

    Every robot's odometry is integrated between consecutive events (measurement times, GPS fixes, samples)
    in one vectorised pass (:func:`odometry_increments_of`); then one loop over the events predicts all
    robots to the event's time and folds in what happened then, all measurements of one time in one update.

    Parameters
    ----------
    dataset : str, Path or Dataset
        A dataset folder (read with :func:`load_dataset`) or a loaded dataset.
    estimator : {"joint", "decentralized", "naive", "odometry"}
        The filter kind (:mod:`estimator.unicycle`).
    measurements : {"landmarks", "robots", "all"}
        Which range/bearing measurements are used: of landmarks, of other robots, or both.
    anchor : int, optional
        Robot id fed with GPS fixes: its ground-truth position plus white noise of ``gps_std`` [m] on each
        axis, every ``gps_period`` [s], drawn from ``numpy.random.default_rng(seed)``.
    duration : float, optional
        Seconds replayed from ``start`` (default: to the end of the dataset).
    start : float
        Start of the replay [s] after the start of the dataset's common ground-truth span. The filter
        starts at the ground-truth poses there, with standard deviations ``initial_position_std`` [m] and
        ``initial_heading_std`` [rad].
    noise : NoiseModel, optional
        Default :data:`NOISE`.
    sample_period : float
        Period [s] at which the estimate is recorded and scored against interpolated ground truth.
    gate_probability : float or None
        NIS gate (chi-square, 2 dof) on each measurement.
    neighbors : dict, optional
        Robot id -> robot ids whose cross-covariances ``decentralized`` keeps (default: none).
    keep_arrays : bool
        Return the recorded arrays under ``"arrays"`` (what :func:`write_outputs` saves).

    Returns
    -------
    dict
        The ``cdcl mrclam`` record (DESIGN.md section 6): ``dataset``, ``duration_s``, ``estimator``,
        ``rmse_m`` (robot id -> m), ``mean_rmse_m``, ``heading_error_rad`` (mean absolute), ``anees``
        (NEES of the position block over robots and samples, divided by 2), ``measurements`` (``used``,
        ``gated``: range/bearing pairs and GPS fixes), ``wall_time_s`` (the replay, loading excluded);
        extras (see the code); and ``arrays`` when ``keep_arrays``.

    Raises
    ------
    MrclamError
        For a bad argument or dataset (the message says which).
    """
    if estimator not in ESTIMATORS:
        raise MrclamError(f"unknown estimator {estimator!r}; valid: {', '.join(ESTIMATORS)}")
    if measurements not in MEASUREMENT_SETS:
        raise MrclamError(f"unknown measurement set {measurements!r}; valid: {', '.join(MEASUREMENT_SETS)}")
    data = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    noise = NOISE if noise is None else noise
    ids = np.array([r.id for r in data.robots])
    N = ids.size
    if anchor is not None and int(anchor) not in ids:
        raise MrclamError(f"{data.name}: anchor: expected a robot id in {ids.tolist()}, got {anchor!r}")
    if duration is not None and not float(duration) > 0:
        raise MrclamError(f"duration must be > 0 s, got {duration!r}")
    if not 0.0 <= float(start) < data.duration:
        raise MrclamError(f"start must be in [0, {data.duration:.1f}) s, got {start!r}")
    for name, value in (("sample_period", sample_period), ("gps_period", gps_period), ("gps_std", gps_std)):
        if not float(value) > 0:
            raise MrclamError(f"{name} must be > 0, got {value!r}")
    t_start = data.start + float(start)
    t_end = data.end if duration is None else min(data.end, t_start + float(duration))

    wall = time.perf_counter()
    plan = _schedule(
        data, measurements, noise, t_start, t_end, sample_period, gps_period if anchor is not None else None
    )
    if plan.samples.size == 0:
        raise MrclamError(f"the replay ({t_end - t_start:g} s) is shorter than one sample period ({sample_period:g} s)")
    query = np.concatenate([[t_start], plan.times])
    E = plan.times.size
    deltas, covs = np.empty((E, N, 3)), np.empty((E, N, 3, 3))
    for row, r in enumerate(data.robots):
        deltas[:, row], covs[:, row] = odometry_increments_of(r, noise, query)

    gps_row = -1 if anchor is None else int(np.flatnonzero(ids == int(anchor))[0])
    gps_z = np.empty((0, 2))
    if anchor is not None:
        rng = np.random.default_rng(seed)
        gps_z = data.robot(int(anchor)).pose_at(plan.gps_t)[:, :2] + gps_std * rng.standard_normal((plan.gps_t.size, 2))
    R_gps = gps_std**2 * np.eye(2)

    filt = UnicycleCL(
        estimator,
        n_robots=N,
        landmarks=data.landmarks,
        landmark_cov=np.stack([np.diag(s**2) for s in data.landmark_std]),
        gate_probability=gate_probability,
        neighbors=None if not neighbors else {int(i) - 1: [int(j) - 1 for j in js] for i, js in neighbors.items()},
    )
    x0 = np.stack([r.pose_at(t_start)[0] for r in data.robots])
    filt.reset(x0, np.diag([initial_position_std**2, initial_position_std**2, initial_heading_std**2]))

    K = plan.samples.size
    est, P_rec = np.empty((K, N, 3)), np.empty((K, N, 2, 2))
    meas = plan.meas
    observer, target, z = meas[:, 1].astype(np.int64), meas[:, 2].astype(np.int64), meas[:, 3:5]
    accepted = np.zeros(len(meas), dtype=bool)
    gps_accepted = np.zeros(plan.gps_t.size, dtype=bool)
    for e in range(E):
        filt.predict_increment(deltas[e], covs[e])
        a, b = plan.m_slices[e]
        if b > a:
            accepted[a:b] = filt.update(observer[a:b], target[a:b], z[a:b], plan.R[a:b])
        g = plan.gps_event[e]
        if g >= 0:
            gps_accepted[g] = filt.update_position([gps_row], gps_z[g : g + 1], R_gps)[0]
        s = plan.sample_event[e]
        if s >= 0:
            est[s] = filt.x.reshape(N, 3)
            P_rec[s] = filt.position_covariances()
    wall = time.perf_counter() - wall

    truth = np.stack([r.pose_at(plan.samples) for r in data.robots], axis=1)  # (K, N, 3)
    err = est[:, :, :2] - truth[:, :, :2]
    dist = np.linalg.norm(err, axis=-1)
    rmse = np.sqrt(np.mean(dist**2, axis=0))
    heading = np.abs(_wrap(est[:, :, 2] - truth[:, :, 2]))
    e_nees = nees(err, P_rec)  # (K, N)
    low, high = average_bounds(N, dof=2)
    per_sample = e_nees.mean(axis=1)
    summary: dict[str, Any] = {
        "dataset": data.name,
        "duration_s": float(t_end - t_start),
        "estimator": estimator,
        "rmse_m": {int(i): float(x) for i, x in zip(ids, rmse, strict=True)},
        "mean_rmse_m": float(rmse.mean()),
        "heading_error_rad": float(heading.mean()),
        "anees": float(per_sample.mean() / 2.0),
        "measurements": {"used": filt.used, "gated": filt.gated},
        "wall_time_s": wall,
        # extras
        "measurement_set": measurements,
        "anchor": None if anchor is None else int(anchor),
        "gps": None if anchor is None else {"std_m": gps_std, "period_s": gps_period, "fixes": int(plan.gps_t.size)},
        "start_s": float(start),
        "samples": int(K),
        "sample_period_s": sample_period,
        "anees_per_robot": {int(i): float(x) for i, x in zip(ids, e_nees.mean(axis=0) / 2.0, strict=True)},
        # The 95% interval of one sample's NEES averaged over the N robots (chi-square with 2N dof, divided
        # by 2 like anees) and the fraction of samples inside it. Samples are correlated in time: this says
        # how often the filter is out, it is not an interval for anees.
        "nees_bounds": [low / 2.0, high / 2.0],
        "nees_in_bounds_fraction": float(np.mean((per_sample >= low) & (per_sample <= high))),
        "heading_rmse_rad": float(np.sqrt(np.mean(heading**2))),
        "max_error_m": float(dist.max()),
        "noise": noise.as_dict(),
    }
    if keep_arrays:
        summary["arrays"] = {
            "t": plan.samples,
            "ids": ids,
            "r": truth[:, :, :2],
            "theta": truth[:, :, 2],
            "r_hat": est[:, :, :2],
            "theta_hat": est[:, :, 2],
            "P": P_rec,
            "nees": e_nees,
            "meas_t": meas[:, 0],
            "meas_observer": ids[observer],
            "meas_subject": plan.subject_id,
            "meas_z": z,
            "meas_accepted": accepted,
            "landmark_ids": data.landmark_ids,
            "landmarks": data.landmarks,
            "gps_t": plan.gps_t,
            "gps_z": gps_z,
            "gps_accepted": gps_accepted,
        }
    return summary


def write_outputs(summary: dict[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """Write ``summary.json`` (the record without its arrays) and ``trajectory.npz`` (the arrays), atomically.

    ``trajectory.npz``: ``t (K,)`` [s] sample times on the dataset clock, ``ids (N,)``, ``r``, ``r_hat
    (K, N, 2)`` true and estimated positions [m], ``theta``, ``theta_hat (K, N)`` headings [rad], ``P (K, N,
    2, 2)`` position covariances [m²], ``nees (K, N)``; the measurements replayed, ``meas_t (M,)``,
    ``meas_observer``, ``meas_subject (M,)`` (ids), ``meas_z (M, 2)`` (range [m], bearing [rad]),
    ``meas_accepted (M,)``; ``landmark_ids (L,)``, ``landmarks (L, 2)``;
    the anchor's GPS fixes ``gps_t (G,)``, ``gps_z (G, 2)``, ``gps_accepted (G,)``.

    Returns
    -------
    dict
        ``{"summary": path, "trajectory": path}`` (no trajectory without arrays).
    """
    from sim.outputs import atomic_write, write_json

    out = Path(out_dir)
    record = {k: v for k, v in summary.items() if k != "arrays"}
    paths = {"summary": write_json(out / "summary.json", record)}
    arrays = summary.get("arrays")
    if arrays is not None:
        paths["trajectory"] = atomic_write(out / "trajectory.npz", lambda f: np.savez_compressed(f, **arrays))
    return paths


TRAJECTORY_KEYS = ("t", "ids", "r", "r_hat", "theta", "theta_hat", "P", "nees", "meas_t", "meas_observer",
                   "meas_subject", "meas_z", "meas_accepted", "landmark_ids", "landmarks", "gps_t", "gps_z",
                   "gps_accepted")  # fmt: skip


def is_output_folder(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds the outputs of ``cdcl mrclam`` (its ``summary.json`` names a ``dataset``).

    ``cdcl run`` summaries name a ``scenario`` instead; ``dataset`` is a contract key of the mrclam record.
    """
    path = Path(run_dir) / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and "dataset" in summary and "scenario" not in summary


def read_outputs(run_dir: str | Path) -> dict[str, Any]:
    """The record :func:`write_outputs` wrote into ``run_dir``, with its arrays back under ``"arrays"``.

    The inverse of :func:`write_outputs` (JSON turns the robot-id keys of ``rmse_m`` into strings), so a
    recording or the figures can be made again from the folder alone.

    Raises
    ------
    MrclamError
        When ``summary.json`` or ``trajectory.npz`` is missing, unreadable or lacks an array.
    """
    run_dir = Path(run_dir)
    try:
        summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        with np.load(run_dir / "trajectory.npz") as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise MrclamError(f"{run_dir}: not the output folder of `cdcl mrclam` ({err})") from None
    missing = sorted(set(TRAJECTORY_KEYS) - set(arrays))
    if missing:
        raise MrclamError(f"{run_dir / 'trajectory.npz'}: not an MRCLAM trajectory (no {', '.join(missing)})")
    summary["arrays"] = arrays
    return summary


def describe(summary: dict[str, Any]) -> str:
    """One line for people: what ran and how well."""
    anchor = f", anchor {summary['anchor']}" if summary.get("anchor") is not None else ""
    per_robot = " ".join(f"{k}:{v:.3f}" for k, v in summary["rmse_m"].items())
    m = summary["measurements"]
    return (
        f"{summary['dataset']}: {summary['duration_s']:.0f} s, {summary['estimator']} filter, "
        f"{summary.get('measurement_set', '?')} measurements{anchor}: mean RMSE {summary['mean_rmse_m']:.3f} m "
        f"({per_robot}), heading {summary['heading_error_rad']:.3f} rad, ANEES {summary['anees']:.2f}, "
        f"{m['used']} used / {m['gated']} gated, {summary['wall_time_s']:.1f} s"
    )
