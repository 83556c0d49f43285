"""The leaders' GPS: a position fix of each leader every control step (position only, as GPS gives)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


class LeaderGps:
    """GPS receivers on the leaders: the true position plus white noise ``N(0, gps_std² I)`` per fix.

    Parameters
    ----------
    leader_index : (L,) int
        Rows of the agents with GPS, the order of the fixes: the leaders in ``leader_ids`` order, then the
        anchors (``Formation.gps_index``).
    gps_std : float
        σ of each fix on each axis, in metres; 0 gives exact fixes.
    rng : numpy.random.Generator
        Used for all noise of the fixes (shared with the suite's relative sensor, drawn first at each step).
    """

    def __init__(self, leader_index: NDArray[np.int64], *, gps_std: float, rng: np.random.Generator) -> None:
        self.leader_index = np.asarray(leader_index, dtype=np.int64)
        self.gps_std = float(gps_std)
        self._rng = rng

    def fix(self, r: NDArray[np.float64]) -> NDArray[np.float64]:
        """Position fixes (L, 2) [m] of the GPS agents at the true positions ``r`` (N, 2) [m]; no velocity."""
        gps_r = r[self.leader_index]
        if self.gps_std > 0:
            gps_r = gps_r + self._rng.normal(0.0, self.gps_std, gps_r.shape)
        return gps_r
