"""Safety monitors (collision, boundedness, containment) and the a-priori certificate (DESIGN.md section 3).

Monitors run on whole trajectories at once: a trajectory is ``(K, N, 2)`` true positions over ``K``
steps. The conditions are the paper's: collision avoided when every pair is farther apart than ``2ε``,
boundedness when every agent stays within ``δ`` of ``r_HT``, containment when every follower's
barycentric coordinates in the actual leading triangle are non-negative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from control.formation import Formation
from control.geometry import deformation_eigenvalues


def pairwise_distances(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distances of all unordered agent pairs.

    Parameters
    ----------
    r : (..., N, 2) float, [m]

    Returns
    -------
    (..., N(N-1)/2) float, [m]
        In the order of ``numpy.triu_indices(N, 1)``.
    """
    i, j = np.triu_indices(r.shape[-2], 1)
    return np.linalg.norm(r[..., i, :] - r[..., j, :], axis=-1)


@dataclass(frozen=True)
class SafetyReport:
    """Per-step margins of a trajectory and the verdict on each condition.

    Attributes
    ----------
    min_separation : (K,) float, [m]
        Smallest inter-agent distance at each step.
    max_deviation : (K,) float, [m]
        Largest ``|r_i - r_i,HT|`` at each step.
    min_containment : (K,) float
        Smallest barycentric coordinate of any follower in the actual leading triangle.
    epsilon, delta : float, [m]
    """

    min_separation: NDArray[np.float64]
    max_deviation: NDArray[np.float64]
    min_containment: NDArray[np.float64]
    epsilon: float
    delta: float

    @property
    def collision(self) -> bool:
        """True when collision is avoided at every step (``|r_i - r_j| > 2ε``)."""
        return bool(np.all(self.min_separation > 2.0 * self.epsilon))

    @property
    def boundedness(self) -> bool:
        """True when every agent stays within ``δ`` of its desired position at every step."""
        return bool(np.all(self.max_deviation <= self.delta))

    @property
    def containment(self) -> bool:
        """True when every follower stays inside the actual leading triangle at every step."""
        return bool(np.all(self.min_containment >= 0.0))

    @property
    def safe(self) -> bool:
        return self.collision and self.boundedness and self.containment

    def verdict(self) -> dict[str, bool]:
        """The ``safe`` record of ``summary.json``."""
        return {
            "collision": self.collision,
            "boundedness": self.boundedness,
            "containment": self.containment,
            "all": self.safe,
        }

    def first_violation(self, t: NDArray[np.float64]) -> dict | None:
        """The earliest violated condition, ``{"condition", "time_s", "step", "value", "threshold"}``.

        Parameters
        ----------
        t : (K,) float, [s]
            Times of the steps.
        """
        candidates = []
        for name, bad, values, threshold in [
            ("collision", self.min_separation <= 2.0 * self.epsilon, self.min_separation, 2.0 * self.epsilon),
            ("boundedness", self.max_deviation > self.delta, self.max_deviation, self.delta),
            ("containment", self.min_containment < 0.0, self.min_containment, 0.0),
        ]:
            hits = np.flatnonzero(bad)
            if hits.size:
                k = int(hits[0])
                candidates.append((k, name, float(values[k]), threshold))
        if not candidates:
            return None
        k, name, value, threshold = min(candidates)
        return {"condition": name, "time_s": float(t[k]), "step": k, "value": value, "threshold": threshold}


def monitor(
    formation: Formation,
    r: NDArray[np.float64],
    r_ht: NDArray[np.float64],
    epsilon: float,
    delta: float,
) -> SafetyReport:
    """Evaluate the three safety conditions along a trajectory.

    Parameters
    ----------
    formation : Formation
    r : (K, N, 2) float, [m]
        True positions, rows in id order.
    r_ht : (K, N, 2) float, [m]
        Desired positions.
    epsilon : float
        Radius of the ball enclosing one agent [m].
    delta : float
        Allowed deviation from the desired position [m].
    """
    if r.ndim != 3 or r.shape != r_ht.shape or r.shape[1:] != (formation.n_agents, 2):
        raise ValueError(f"r and r_ht: expected (K, {formation.n_agents}, 2), got {r.shape} and {r_ht.shape}")
    return SafetyReport(
        min_separation=np.min(pairwise_distances(r), axis=-1),
        max_deviation=np.max(np.linalg.norm(r - r_ht, axis=-1), axis=-1),
        min_containment=np.min(formation.containment(r), axis=-1),
        epsilon=float(epsilon),
        delta=float(delta),
    )


def _point_line_distance(p: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray:
    # distance from points p (M, 2) to the line through a and b
    e = b - a
    cross = e[0] * (p[:, 1] - a[1]) - e[1] * (p[:, 0] - a[0])
    return np.abs(cross) / np.linalg.norm(e)


@dataclass(frozen=True)
class Certificate:
    """A-priori safety certificate of a plan (DESIGN.md section 3), valid while boundedness holds.

    Under ``Q = R_D U_D`` every segment is scaled by at least ``λ_min(U_D)``, and so is every distance
    from a follower to a side of the leading triangle. Two agents each within ``δ`` of their desired
    positions are then at least ``λ_min d_min - 2δ`` apart, and a follower stays inside while
    ``λ_min h_min ≥ 2δ`` (a conservative margin: the follower and the side's leaders each move by δ).

    Attributes
    ----------
    lambda_min : float
        Smallest eigenvalue of ``U_D`` over the plan.
    d_min : float, [m]
        Smallest reference inter-agent distance.
    h_min : float, [m]
        Smallest reference distance from a follower to a side of the leading triangle.
    """

    lambda_min: float
    d_min: float
    h_min: float
    epsilon: float
    delta: float

    @property
    def collision(self) -> bool:
        return self.lambda_min * self.d_min >= 2.0 * (self.delta + self.epsilon)

    @property
    def containment(self) -> bool:
        return self.lambda_min * self.h_min >= 2.0 * self.delta


def certificate(formation: Formation, Q: NDArray[np.float64], epsilon: float, delta: float) -> Certificate:
    """Certificate of a plan from its deformation gradients.

    Parameters
    ----------
    formation : Formation
    Q : (K, 2, 2) float
        ``Q(t)`` sampled densely along the plan.
    epsilon, delta : float, [m]
    """
    ref = formation.reference
    tri = ref[formation.leader_index]
    followers = ref[formation.follower_index]
    h = np.min([_point_line_distance(followers, tri[a], tri[(a + 1) % 3]) for a in range(3)])
    return Certificate(
        lambda_min=float(np.min(deformation_eigenvalues(Q)[..., 0])),
        d_min=float(np.min(pairwise_distances(ref))),
        h_min=float(h),
        epsilon=float(epsilon),
        delta=float(delta),
    )
