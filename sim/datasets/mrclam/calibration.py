"""The MRCLAM replay's noise model (:data:`NOISE`) and how it was fitted (:func:`calibrate`).

Fitted on 600-900 s of Dataset 7; the acceptance runs score 0-600 s, so the fit and the test do not share
data. Odometry noise is fitted from windowed ground-truth increments, measurement noise from residuals
against ground truth (robust spreads, since the tails are heavy).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator.models import wrap_angle
from sim.datasets.mrclam.loader import ROBOT_IDS, Dataset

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
FIT_HORIZON = 32.0  # [s] odometry noise fit horizon (see NOISE)
FIT_INFLATION = 4.0  # measurement variance inflation (see NOISE)

NOISE = NoiseModel(
    odometry_delay=0.22,
    v_scale=0.9194,
    omega_scale=0.9275,
    v_noise=0.1152,
    omega_noise=0.1934,
    omega_drift=0.0,
    range_std=0.0,
    range_std_per_m=0.04236,
    bearing_std=(0.02500, 0.008990, 0.008410, 0.01162, 0.005353),
    correlation_time=5.073,
    inflation=FIT_INFLATION,
    fitted_on="MRCLAM_Dataset7 600-900 s, odometry horizon 32 s, inflation 4",
)
"""The default noise model: ``calibrate(Dataset 7, FIT_WINDOW, FIT_HORIZON, FIT_INFLATION)``, rounded.

Everything is fitted on 600-900 s of Dataset 7 against its ground truth (:func:`calibrate` says how); the
acceptance figures are scored on 0-600 s, which no fitted parameter saw. Two settings are choices, made on
the fit window from the grid horizon {16, 32, 60} s x inflation {2, 3, 4} by one rule: the joint filter with
all measurements has at most 10% of its (sample, robot) NEES values above the chi-square(2) 95% quantile,
then the smallest mean RMSE. Only horizon 32 s with inflation 4 passes (9.1%; 16 s: 12.5%, 60 s: 10.5% at
inflation 4; every inflation below 4 fails); mean RMSE 0.089 m, ANEES 1.26. The odometry errors are correlated
in time, so rates fitted over short intervals understate the long stretches without measurements (dead
reckoning over the fit window: ANEES 4.5 with 1-s rates, 1.6 with 16 s); the inflation stands for what the
per-pair correlation time does not capture of repeated measurements' shared errors. The previous rule
(ANEES at most 2.5, then the smallest error: 16 s, inflation 2) left 18% of the NEES values above the
95% quantile: its ANEES hid a heavy tail. The correlation time is where the residuals' autocorrelation falls
to 1/e. Fitted on 0-600 s instead, the parameters move little: delay 0.24 s, scales 0.889 and 0.934, range
spread 3.7% of the range plus 2 cm, correlation time 4.4 s (``bench/bench_mrclam.py`` prints both).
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
        bearing = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - p[:, 2])
        rows.append(np.column_stack([m[:, 0], np.full(m.shape[0], r.id), subject, m[:, 2] - rho,
                                     wrap_angle(m[:, 3] - bearing), rho]))  # fmt: skip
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


def fit_noise(data: Dataset, window: tuple[float, float]) -> NoiseModel:
    """:func:`calibrate` on ``window`` [s from the start of the common ground-truth span; an end past the
    dataset's is its end] of ``data``, with the
    default model's horizon and inflation (the rule of :data:`NOISE`): how a dataset no one has tuned on is
    calibrated from its own ground truth.

    Raises
    ------
    MrclamError
        When the window is not inside the dataset or too short to fit (under 60 s).
    """
    from sim.datasets.mrclam.loader import MrclamError

    a, b = float(window[0]), float(window[1])
    if not (0.0 <= a < min(b, data.duration)):
        raise MrclamError(f"{data.name}: fit window {a:g}-{b:g} s: expected 0 <= A < B, A < {data.duration:.1f} s "
                          "(the dataset's length; B beyond it means its end)")  # fmt: skip
    b = min(b, data.duration)
    if b - a < 60.0:
        raise MrclamError(f"{data.name}: fit window {a:g}-{b:g} s: expected at least 60 s of data to fit on")
    return calibrate(data, (data.start + a, data.start + b), FIT_HORIZON, FIT_INFLATION)
