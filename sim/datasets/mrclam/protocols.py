"""Benchmark protocols of an MRCLAM replay (``cdcl mrclam --protocol``): where it starts, how long it runs,
which robots may not use landmarks. A light module, so that the command line can list them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Protocol:
    """A benchmark protocol of a replay: where it starts, how long it runs, which robots see no landmark."""

    start: float  # [s] after the common ground-truth start
    duration: float | None  # [s]; None: to the end
    landmark_blind: tuple[int, ...]  # robot ids


PROTOCOLS = {
    # CoLo (Chen & Mehta, ICRA 2019; CoLo-AT's dataset manager): 5 s after the last robot's ground truth
    # starts, 600 s, robots 4 and 5 not allowed to use landmarks
    "colo": Protocol(start=5.0, duration=600.0, landmark_blind=(4, 5)),
}
