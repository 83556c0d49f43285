"""Failed robots in the episode loop: when they fail, how the failure is detected, and the reconfiguration.

:class:`FailureSchedule` is what the loop (``sim/episode.py``) calls around each step:

- :meth:`~FailureSchedule.before_measure` fails the agents whose time has come: mode ``"stop"`` halts the
  robot in the plant (``Plant.halt``: zero motion on the point plant, wheels locked or base braked on
  MuJoCo); mode ``"freeze_sensor"`` is the fault channel's (``sim/faults/channels.py``).
- :meth:`~FailureSchedule.after_update` feeds the filter's innovations of the step (``innovations()``:
  observer, target and NIS of every relative measurement) to the NIS detector, and the readings themselves
  to the repeat detector, which names a frozen sensor (``estimator/fault_detection.py``). They see only
  what the filter sees. With ``reconfigure = true`` a
  detected follower is excluded: followers that listened to it take new in-neighbour triples from their
  Delaunay link and, where their chain of measurements to a leader ran through it, new measurements
  (``sim/faults/reconfigure.py``, checked by ``cdcl check``'s rules); the sensors stop delivering
  measurements of or by it, the loop's control laws use the new formation from this step on, and the
  excluded robot is told to stop where it is (``Plant.halt``), so that it stays put as an obstacle.
- :meth:`~FailureSchedule.exempt_from` tells the safety monitors from which step a halted agent (stopped,
  or excluded) is an obstacle only (it still counts for collisions, no longer for boundedness and
  containment).

The summary (:meth:`~FailureSchedule.stats`) lists every failure, detection (with its delay from the
failure, or marked a false alarm) and reconfiguration (the new triples).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.formation import Formation
from sim.faults.channels import steps_of
from sim.scenario.config import AgentSpec, FaultsConfig


@dataclass
class Event:
    """One thing that happened to the formation: a failure, a detection or a reconfiguration."""

    kind: str  # "failure", "detection" or "reconfiguration"
    step: int
    time_s: float
    agent: int  # id
    detail: dict[str, Any] = field(default_factory=dict)

    def record(self) -> dict[str, Any]:
        return {"kind": self.kind, "time_s": self.time_s, "step": self.step, "agent": self.agent, **self.detail}


class FailureSchedule:
    """Failures, their detection and the reconfiguration of one run (module docstring).

    Parameters
    ----------
    faults : FaultsConfig
    agents : tuple of AgentSpec
        The scenario's agents (their graphs are what reconfiguration changes).
    formation : Formation
    kind : str
        The estimator kind (which measurement chains localise, ``sim.scenario.rules.localizable``).
    dt : float
        Control step [s].
    plant, sensors
        The run's plant (``halt``) and sensor suite (its relative sensor's ``set_pairs`` and fault channel).
    detector : object or None
        ``observe(observer, target, nis, time_s) -> rows`` of newly detected agents and ``exclude(rows)``
        (``estimator.fault_detection.NisDetector``); None: no NIS detection.
    repeats : object or None
        ``observe(observer, target, z, time_s) -> rows`` of observers whose readings repeat bit for bit
        (``estimator.fault_detection.RepeatDetector``: frozen sensors); None: off (exact sensors).
    source : str
        What a reconfiguration error starts with (the scenario file's name).
    """

    def __init__(
        self,
        faults: FaultsConfig,
        *,
        agents: tuple[AgentSpec, ...],
        formation: Formation,
        kind: str,
        dt: float,
        plant: Any,
        sensors: Any,
        detector: Any,
        repeats: Any = None,
        source: str = "reconfiguration",
    ) -> None:
        self.faults, self.agents, self.formation, self.kind = faults, agents, formation, kind
        self.source = source
        self.dt, self.plant, self.sensors, self.detector = float(dt), plant, sensors, detector
        self.repeats = repeats
        self.ids = np.asarray(formation.ids, dtype=np.int64)
        self._row = {int(i): k for k, i in enumerate(self.ids)}
        self._due = sorted((steps_of(f.time_s, self.dt), self._row[f.agent], f.mode) for f in faults.failures)
        self.failed_at: dict[int, tuple[int, str]] = {}  # row -> (step it failed, mode)
        self.excluded_at: dict[int, int] = {}  # row -> step it was excluded
        self.events: list[Event] = []

    def before_measure(self, k: int) -> None:
        """Fail the agents due at step ``k``."""
        while self._due and self._due[0][0] <= k:
            _, row, mode = self._due.pop(0)
            if mode == "stop":
                self.plant.halt(np.array([row]))
            self.failed_at[row] = (k, mode)
            self.events.append(Event("failure", k, k * self.dt, int(self.ids[row]), {"mode": mode}))

    def after_update(self, k: int, estimator: Any, measurements: Any) -> Formation | None:
        """Detection on what step ``k`` delivered (``measurements``) and the filter made of it; the new
        formation when a detected follower was excluded, else None."""
        relative = getattr(measurements, "relative", None)
        if relative is None or not len(relative):
            return None
        named: dict[int, str] = {}
        if self.detector is not None:  # made only for a filter that exposes innovations (sim/compose/)
            observer, target, nis = estimator.innovations()
            for row in self.detector.observe(observer, target, nis, k * self.dt).tolist():
                named.setdefault(row, "nis")
        if self.repeats is not None:
            for row in self.repeats.observe(relative.observer, relative.target, relative.z, k * self.dt).tolist():
                named.setdefault(row, "repeated readings")
        changed = None
        for row, by in sorted(named.items()):
            failed = self.failed_at.get(row)
            detail: dict[str, Any] = {"by": by, "false_alarm": failed is None}
            if failed is not None:
                detail["delay_s"] = (k - failed[0]) * self.dt
            self.events.append(Event("detection", k, k * self.dt, int(self.ids[row]), detail))
            for other in (self.detector, self.repeats):  # named once, by the first test that did
                if other is not None:
                    other.exclude(np.array([row]))
            if self.faults.reconfigure and row not in self.excluded_at and row in self.formation.follower_index:
                changed = self._exclude(k, row)
        return changed

    def _exclude(self, k: int, row: int) -> Formation:
        from sim.faults.reconfigure import reconfigure

        excluded = [int(self.ids[r]) for r in (*self.excluded_at, row)]
        agents, formation, changes = reconfigure(self.agents, excluded, self.kind, self.source)
        self.agents, self.formation = agents, formation
        self.excluded_at[row] = k  # the loop uses the new formation for this step's control already
        self.plant.halt(np.array([row]))  # told to stop where it is: an obstacle (a frozen sensor's robot moved on)
        channel = getattr(self.sensors, "faults", None)
        if channel is not None:
            channel.exclude(np.array([row]))
        relative = getattr(self.sensors, "relative", None)
        if relative is not None and hasattr(relative, "set_pairs"):
            pairs = [(self._row[a.id], self._row[j]) for a in agents for j in a.measures]
            relative.set_pairs(np.array(pairs, dtype=np.int64).reshape(-1, 2))
        self.events.append(Event("reconfiguration", k, k * self.dt, int(self.ids[row]), changes))
        return formation

    def hold(self, u: NDArray[np.float64]) -> None:
        """Zero the commands of the excluded robots in ``u`` (N, 2), in place: they were told to stop, and the
        filter, which predicts with the commands, then keeps their estimates where they stopped."""
        if self.excluded_at:
            u[list(self.excluded_at)] = 0.0

    def exempt_from(self, n_steps: int) -> NDArray[np.int64] | None:
        """(N,) step from which each agent counts for collisions only (``n_steps``: never); None when none does.

        A halted agent, from the step it halted: a robot that failed with mode ``"stop"`` from its failure,
        any excluded one from its exclusion (it is then told to stop). It can no longer act, so its own
        deviation and containment are not the formation's violations; it stays a body the others must not
        hit. A robot whose sensor froze keeps moving and counts in full until it is excluded. What a failure
        does to the healthy agents (through their consensus and their filter) counts, before and after.
        """
        halted = dict(self.excluded_at)
        halted.update({row: k for row, (k, mode) in self.failed_at.items() if mode == "stop"})
        if not halted:
            return None
        out = np.full(self.ids.size, n_steps, dtype=np.int64)
        for row, k in halted.items():
            out[row] = min(k, out[row])
        return out

    def stats(self) -> dict[str, Any]:
        """The summary's record: events in time order, and the detector's own counters."""
        out: dict[str, Any] = {"events": [e.record() for e in self.events]}
        if self.detector is not None and hasattr(self.detector, "stats"):
            out["detector"] = self.detector.stats()
        else:  # said, not left to guess: nothing could have been detected from the innovations
            out["detector"] = "none: the estimator reports no innovations (truth, unicycle filters)"
        out["repeat_detector"] = (
            self.repeats.stats() if self.repeats is not None else "off: exact sensors repeat readings (--noise off)"
        )
        return out
