"""A user's follower law: the paper's consensus law with the commanded acceleration saturated.

Real drives have a largest acceleration. The paper's law ``u_i = Σ_j w_ij [g1 (v̂_j - v̂_i) + g2 (r̂_j - r̂_i)]``
(``control/laws.py``) can ask for more when an estimate jumps; this law keeps the direction of each follower's
command and clips its magnitude to ``A_MAX`` [m/s^2]. Below the limit it is the paper's law exactly.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from control.formation import Formation
from control.views import LocalView, local_consensus

A_MAX = 1.0  # [m/s^2] largest commanded acceleration of a follower


def make(formation: Formation, g1: float, g2: float, dt: float):
    """The saturated consensus law of one run (``control/registry.py``'s factory signature)."""

    def law(current: Formation, view: LocalView) -> NDArray[np.float64]:
        u = local_consensus(current, view, g1, g2)  # (N-3, 2) [m/s^2], on each follower's own copies
        norm = np.linalg.norm(u, axis=1, keepdims=True)
        return u * np.minimum(1.0, A_MAX / np.maximum(norm, 1e-300))

    return law
