"""The ``truth`` estimator: followers use true states (the paper's full-state-feedback case)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimator.base import Estimate, FullState, InitialState, Motion


class TruthEstimator:
    """Passes the full-state sensor's reading through; keeps no covariance (``P`` is NaN)."""

    name = "truth"

    def __init__(self) -> None:
        self._estimate: Estimate | None = None
        self._nan: NDArray[np.float64] | None = None

    def reset(self, initial: InitialState, rng: np.random.Generator) -> None:
        self._nan = np.full((initial.r.shape[0], 2, 2), np.nan)
        self._estimate = Estimate(initial.r.copy(), initial.v.copy(), self._nan)

    def update(self, measurements: FullState) -> None:
        if not isinstance(measurements, FullState):
            raise TypeError(f"the truth estimator needs FullState measurements, got {type(measurements)}")
        self._estimate = Estimate(measurements.r, measurements.v, self._nan)

    def estimate(self) -> Estimate:
        if self._estimate is None:
            raise RuntimeError("reset() the estimator before using it")
        return self._estimate

    def predict(self, motion: Motion) -> None:
        # Nothing to propagate: the next update brings the true state.
        pass

    def stats(self) -> dict[str, Any]:
        return {}
