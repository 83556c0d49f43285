"""Synthetic sensors of the ideal plant: leaders' GPS and the followers' range/azimuth of their neighbours.

The localization graph (each follower's ``measures``) fixes which pairs are measured; every
``measurement_period`` the sensor returns, for each pair whose line of sight is clear and within range,
``z = [|Δ|, atan2(Δy, Δx)] + ν`` with ``Δ = p_target - p_observer`` in the world frame and
``ν ~ N(0, diag(σ_ρ², σ_θ²))``, the azimuth wrapped to [-π, π). Everything is vectorised over pairs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimator.measurements import Measurements, RangeAzimuth


def wrap_angle(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angles wrapped to [-π, π) [rad]."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def segment_blocked(
    p_a: NDArray[np.float64], p_b: NDArray[np.float64], centres: NDArray[np.float64], radius: float
) -> NDArray[np.bool_]:
    """Which segments ``p_a -> p_b`` pass through any disk of ``radius`` around ``centres``.

    Parameters
    ----------
    p_a, p_b : (M, 2) float, [m]
        Segment ends.
    centres : (M, C, 2) float, [m]
        For each segment, the disks that may block it (the segment's own ends excluded by the caller).
    radius : float, [m]

    Returns
    -------
    (M,) bool
    """
    d = p_b - p_a  # (M, 2)
    length2 = np.maximum(np.sum(d * d, axis=-1), 1e-300)
    s = np.clip(np.einsum("mcj,mj->mc", centres - p_a[:, None, :], d) / length2[:, None], 0.0, 1.0)
    closest = p_a[:, None, :] + s[..., None] * d[:, None, :]
    return np.any(np.sum((centres - closest) ** 2, axis=-1) < radius**2, axis=-1)


class RangeAzimuthSensor:
    """Leaders' GPS every step; followers' lidar range/azimuth of their localization-graph neighbours.

    Parameters
    ----------
    pairs : (M, 2) int
        ``(observer row, target row)`` of every edge of the localization graph, rows in id order.
    leader_index : (3,) int
        Rows of the leaders, in ``leader_ids`` order (the order of the GPS fixes).
    range_std, azimuth_std : float
        Measurement noise σ_ρ [m] and σ_θ [rad].
    period_steps : int
        Measurements arrive every ``period_steps`` control steps (from step 0).
    rng : numpy.random.Generator
        Used for all noise of this sensor.
    gps_std : float
        σ of the leaders' GPS position on each axis [m]; 0 gives exact fixes.
    max_range : float or None
        Pairs farther apart than this [m] give no measurement.
    occlusion_radius : float or None
        When set, a pair whose line of sight passes within this distance [m] of a third agent's centre (the
        agents' ε-disks) gives no measurement.
    outlier_fraction : float
        Fault injection: each range is, with this probability, off by ``outlier_range`` [m].
    outlier_range : float
        Size of an injected range outlier [m].
    outlier_start_step : int
        First step at which outliers are injected.
    """

    def __init__(
        self,
        pairs: NDArray[np.int64],
        leader_index: NDArray[np.int64],
        range_std: float,
        azimuth_std: float,
        period_steps: int,
        rng: np.random.Generator,
        gps_std: float = 0.0,
        max_range: float | None = None,
        occlusion_radius: float | None = None,
        outlier_fraction: float = 0.0,
        outlier_range: float = 2.0,
        outlier_start_step: int = 0,
    ) -> None:
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if period_steps < 1:
            raise ValueError(f"period_steps must be >= 1, got {period_steps}")
        self.observer, self.target = pairs[:, 0].copy(), pairs[:, 1].copy()
        self.leader_index = np.asarray(leader_index, dtype=np.int64)
        self.std = np.array([range_std, azimuth_std], dtype=np.float64)
        self.gps_std = float(gps_std)
        self.period_steps = int(period_steps)
        self.max_range = max_range
        self.occlusion_radius = occlusion_radius
        self.outlier_fraction = float(outlier_fraction)
        self.outlier_range = float(outlier_range)
        self.outlier_start_step = int(outlier_start_step)
        self._rng = rng
        self._others: NDArray[np.int64] | None = None

    def _blockers(self, n_agents: int) -> NDArray[np.int64]:
        # for each pair, the rows of every agent but its observer and target: (M, N-2)
        if self._others is None or self._others.shape[1] != n_agents - 2:
            rows = np.broadcast_to(np.arange(n_agents), (self.observer.size, n_agents))
            keep = (rows != self.observer[:, None]) & (rows != self.target[:, None])
            self._others = rows[keep].reshape(self.observer.size, n_agents - 2)
        return self._others

    def relative(self, r: NDArray[np.float64], k: int = 0) -> RangeAzimuth:
        """Range/azimuth of every visible pair at positions ``r`` (N, 2) [m] at step ``k``, with noise."""
        p_a, p_b = r[self.observer], r[self.target]
        delta = p_b - p_a
        z = np.column_stack([np.hypot(delta[:, 0], delta[:, 1]), np.arctan2(delta[:, 1], delta[:, 0])])
        visible = np.ones(z.shape[0], dtype=bool)
        if self.max_range is not None:
            visible &= z[:, 0] <= self.max_range
        if self.occlusion_radius is not None and r.shape[0] > 2:
            visible &= ~segment_blocked(p_a, p_b, r[self._blockers(r.shape[0])], self.occlusion_radius)
        z = z + self._rng.normal(size=z.shape) * self.std  # drawn for every pair: the stream stays aligned
        if self.outlier_fraction > 0 and k >= self.outlier_start_step:
            z[:, 0] += self.outlier_range * (self._rng.random(z.shape[0]) < self.outlier_fraction)
        z[:, 1] = wrap_angle(z[:, 1])
        return RangeAzimuth(self.observer[visible], self.target[visible], z[visible])

    def measure(self, k: int, r: NDArray[np.float64], v: NDArray[np.float64]) -> Measurements:
        """What the estimator receives at step ``k`` given the true positions and velocities (N, 2)."""
        gps_r = r[self.leader_index]
        if self.gps_std > 0:
            gps_r = gps_r + self._rng.normal(0.0, self.gps_std, gps_r.shape)
        relative = self.relative(r, k) if k % self.period_steps == 0 and self.observer.size else None
        return Measurements(gps_r=gps_r, gps_v=v[self.leader_index], relative=relative)
