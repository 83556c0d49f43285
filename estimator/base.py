"""The estimator interface the episode loop drives (DESIGN.md section 2).

Each control step the loop calls ``update`` with what the sensors delivered at that step, reads
``estimate()`` for the control laws, then ``predict`` with the inputs it applied. Estimators differ in what
they keep (none, per-follower blocks, the joint covariance); the loop does not care.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Estimate:
    """Estimated states of all agents at one step.

    Attributes
    ----------
    r : (N, 2) float, [m]
        Estimated positions, rows in id order (leaders: their GPS fix).
    v : (N, 2) float, [m/s]
        Estimated velocities.
    P : (N, 2, 2) float, [m^2]
        Position covariance of each agent; NaN where the estimator keeps none (truth, leaders).
    """

    r: NDArray[np.float64]
    v: NDArray[np.float64]
    P: NDArray[np.float64]


@dataclass(frozen=True)
class FullState:
    """Exact positions and velocities of all agents: the sensor of the full-state-feedback case.

    Attributes
    ----------
    r : (N, 2) float, [m]
    v : (N, 2) float, [m/s]
    """

    r: NDArray[np.float64]
    v: NDArray[np.float64]


class Estimator(Protocol):
    """What the episode loop needs of an estimator."""

    name: str

    def reset(self, r0: NDArray[np.float64], v0: NDArray[np.float64], rng: np.random.Generator) -> None:
        """Start an episode whose true initial state is ``r0`` (N, 2) [m], ``v0`` (N, 2) [m/s].

        A stochastic estimator draws its initial estimate from its initial covariance with ``rng``.
        """

    def update(self, measurements: Any) -> None:
        """Fold in the measurements of the current step (whatever its sensor suite delivers)."""

    def estimate(self) -> Estimate:
        """The current (posterior) estimate."""

    def predict(self, u: NDArray[np.float64], dt: float) -> None:
        """Propagate over one sample time ``dt`` [s] with the applied inputs ``u`` (N, 2) [m/s^2]."""
