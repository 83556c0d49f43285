"""The ``truth`` estimator: followers use true states (the paper's full-state-feedback case)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimator.base import Estimate, FullState


class TruthEstimator:
    """Passes the true state through; keeps no covariance (``P`` is NaN)."""

    name = "truth"

    def __init__(self) -> None:
        self._estimate: Estimate | None = None
        self._nan: NDArray[np.float64] | None = None

    def reset(self, r0: NDArray[np.float64], v0: NDArray[np.float64], rng: np.random.Generator) -> None:
        self._nan = np.full((r0.shape[0], 2, 2), np.nan)
        self._estimate = Estimate(r0.copy(), v0.copy(), self._nan)

    def update(self, measurements: FullState) -> None:
        if not isinstance(measurements, FullState):
            raise TypeError(f"the truth estimator needs FullState measurements, got {type(measurements)}")
        self._estimate = Estimate(measurements.r, measurements.v, self._nan)

    def estimate(self) -> Estimate:
        if self._estimate is None:
            raise RuntimeError("reset() the estimator before using it")
        return self._estimate

    def predict(self, u: NDArray[np.float64], dt: float) -> None:
        # Nothing to propagate: the next update brings the true state.
        pass
