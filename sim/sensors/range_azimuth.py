"""The synthetic relative sensor of the ideal plant: the followers' range/azimuth of their neighbours.

The localization graph (each follower's ``measures``) fixes which pairs are measured; at each measurement
time (the sensor suite's period, ``sim/sensors/suite.py``) the sensor returns, for each pair whose line of
sight is clear and within range,
``z = [|Δ|, atan2(Δy, Δx)] + ν`` with ``Δ = p_target - p_observer`` in the world frame and
``ν ~ N(0, diag(σ_ρ², σ_θ²))``, the azimuth wrapped to [-π, π). Everything is vectorised over pairs.

With ``association="gated"`` the same measurements are delivered without saying whom they are of
(``target = -1``, each numbered in ``tag``): the estimator associates them (``estimator/association.py``),
and what each really was is kept aside in :attr:`RangeAzimuthSensor.truth_log` for scoring after the run
(``sim/sensors/association_score.py``), never read by the estimator.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimator.measurements import RangeAzimuth
from estimator.models import wrap_angle
from sim.sensors.association_score import TruthLog

ASSOCIATIONS = ("oracle", "gated")  # who labels a return: the sensor (the simulator's knowledge), or the estimator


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
    """Followers' range/azimuth of their localization-graph neighbours, from the true positions.

    Parameters
    ----------
    pairs : (M, 2) int
        ``(observer row, target row)`` of every edge of the localization graph, rows in id order.
    range_std, azimuth_std : float
        Measurement noise σ_ρ [m] and σ_θ [rad].
    rng : numpy.random.Generator
        Used for all noise of this sensor.
    max_range : float or None
        Pairs farther apart than this [m] give no measurement; None: unlimited.
    occlusion_radius : float or None
        When set, a pair whose line of sight passes within this distance [m] of a third agent's centre (the
        agents' ε-disks) gives no measurement.
    outlier_fraction : float
        Fault injection: each range is, with this probability, off by ``outlier_range`` [m].
    outlier_range : float
        Size of an injected range outlier [m].
    outlier_start_step : int
        First step at which outliers are injected.
    association : {"oracle", "gated"}
        ``"oracle"``: each measurement names its target; ``"gated"``: ``target = -1``, the truth kept in
        ``truth_log`` (module docstring).

    Attributes
    ----------
    truth_log : TruthLog or None
        With ``association="gated"``, what each delivered measurement was (the simulator's, for scoring).
    last_truth : (M,) int or None
        The true target rows of the last batch (gated).
    """

    def __init__(
        self,
        pairs: NDArray[np.int64],
        *,
        range_std: float,
        azimuth_std: float,
        rng: np.random.Generator,
        max_range: float | None,
        occlusion_radius: float | None,
        outlier_fraction: float,
        outlier_range: float,
        outlier_start_step: int,
        association: str = "oracle",
    ) -> None:
        if association not in ASSOCIATIONS:
            raise ValueError(f"association: expected one of {', '.join(ASSOCIATIONS)}, got {association!r}")
        self.association = association
        self.truth_log = TruthLog() if association == "gated" else None
        self.last_truth: NDArray[np.int64] | None = None
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self.observer, self.target = pairs[:, 0].copy(), pairs[:, 1].copy()
        self.std = np.array([range_std, azimuth_std], dtype=np.float64)
        self.max_range = max_range
        self.occlusion_radius = occlusion_radius
        self.outlier_fraction = float(outlier_fraction)
        self.outlier_range = float(outlier_range)
        self.outlier_start_step = int(outlier_start_step)
        self._rng = rng
        self._others: NDArray[np.int64] | None = None

    rays = 0  # it computes from the true positions: no rays, no hit points

    def set_pairs(self, pairs: NDArray[np.int64]) -> None:
        """Measure the ``(observer, target)`` rows of ``pairs`` (M, 2) from now on (a reconfigured graph)."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self.observer, self.target = pairs[:, 0].copy(), pairs[:, 1].copy()
        self._others = None

    @property
    def n_pairs(self) -> int:
        """Pairs of the localization graph (0: the sensor never measures)."""
        return int(self.observer.size)

    def _blockers(self, n_agents: int) -> NDArray[np.int64]:
        # for each pair, the rows of every agent but its observer and target: (M, N-2)
        if self._others is None or self._others.shape[1] != n_agents - 2:
            rows = np.broadcast_to(np.arange(n_agents), (self.observer.size, n_agents))
            keep = (rows != self.observer[:, None]) & (rows != self.target[:, None])
            self._others = rows[keep].reshape(self.observer.size, n_agents - 2)
        return self._others

    def relative(self, r: NDArray[np.float64], k: int = 0) -> RangeAzimuth | None:
        """Range/azimuth of every visible pair at positions ``r`` (N, 2) [m] at step ``k``, with noise.

        None when the localization graph has no pair (nothing is ever measured).
        """
        if not self.observer.size:
            return None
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
        if self.truth_log is None:
            return RangeAzimuth(self.observer[visible], self.target[visible], z[visible])
        observer, truth = self.observer[visible], self.target[visible]
        tag = self.truth_log.issue(k, observer, truth, np.ones(truth.size, dtype=bool))  # only graph pairs
        self.last_truth = truth
        return RangeAzimuth(observer, np.full(truth.size, -1, dtype=np.int64), z[visible], tag=tag)

    def world_hits(self) -> NDArray[np.float32]:
        raise RuntimeError("the range/azimuth sensor casts no rays")

    def stats(self) -> dict[str, Any]:
        """Nothing to report: every visible pair is measured."""
        return {}
