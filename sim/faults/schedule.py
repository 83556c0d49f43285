"""Failed robots in the episode loop: when they fail, how a failure is detected, and the reconfiguration.

:class:`FailureSchedule` is what the loop (``sim/episode.py``) calls around each step. It is made whenever
``[faults]`` schedules a failure or turns detection on (``FaultsConfig.detects``): with ``detection = true``
and no failure it runs the detector on a fault-free run, whose every alarm is then a false one.

- :meth:`~FailureSchedule.before_measure` fails the agents whose time has come: mode ``"stop"`` halts the
  robot in the plant (``Plant.halt``: zero motion on the point plant, wheels locked or base braked on
  MuJoCo); mode ``"freeze_sensor"`` is the fault channel's (``sim/faults/channels.py``: the observer's
  stale readings with fresh noise, a leader's stale fix).
- :meth:`~FailureSchedule.after_update` feeds the filter's innovations of the step (``innovations()``:
  observer, target and NIS of every relative measurement) to the NIS detector
  (``estimator/fault_detection.py``), which names a robot whose every pair, or a sensor whose every observed
  pair, turned anomalous. It sees only what the filter sees, never the schedule. With ``reconfigure = true``
  a named follower is excluded, whether it failed or not (a real team cannot tell; an exclusion on a false
  alarm is marked ``on_false_alarm`` and counted): followers that listened to it take new in-neighbour
  triples from their Delaunay link and, where their chain of measurements to a leader ran through it, new
  measurements (``sim/faults/reconfigure.py``, checked by ``cdcl check``'s rules); the sensors stop
  delivering measurements of or by it, the loop's control laws use the new formation from this step on, and
  the excluded robot is told to stop where it is (``Plant.halt``), so that it stays put as an obstacle.
- :meth:`~FailureSchedule.exempt_from` tells the safety monitors from which step a halted agent (stopped,
  or excluded) is an obstacle only (it still counts for collisions, no longer for boundedness and
  containment).

Scoring (:meth:`~FailureSchedule.stats`, the summary's ``faults`` record) is the simulator's, after the
fact: an alarm is a detection when its agent had failed by then (with the delay from the failure) and a
false alarm otherwise; a failure never alarmed on is missed. ``detection`` compares the false alarms with
the detector's design rate: at most ``false_alarm`` per test (one agent tested at one update), so at most
``false_alarm`` times the tests expected (``estimator/fault_detection.py``), over the whole run and over its
fault-free part (before the first failure), where a false alarm is the detector's own error and not a
failure's blame spread onto a neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.formation import Formation
from sim.faults.channels import steps_of
from sim.scenario.config import AgentSpec, FaultsConfig

NO_INNOVATIONS = "none: the estimator reports no innovations (truth, unicycle filters): detection is unavailable"
DETECTION_OFF = "off: [faults] detection = false"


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
    """Failures (none or more), their detection and the reconfiguration of one run (module docstring).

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
        ``observe(observer, target, nis, time_s) -> rows`` of newly named agents, ``agent_tests``,
        ``design_false_alarm_rate`` and ``stats()`` (``estimator.fault_detection.NisDetector``); it stops
        testing an agent it named. None: no detection (``unavailable`` says why).
    unavailable : str
        What the summary says when there is no detector.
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
        unavailable: str = NO_INNOVATIONS,
        source: str = "reconfiguration",
    ) -> None:
        self.faults, self.agents, self.formation, self.kind = faults, agents, formation, kind
        self.source, self.unavailable = source, unavailable
        self.dt, self.plant, self.sensors, self.detector = float(dt), plant, sensors, detector
        self.ids = np.asarray(formation.ids, dtype=np.int64)
        self._row = {int(i): k for k, i in enumerate(self.ids)}
        self._due = sorted((steps_of(f.time_s, self.dt), self._row[f.agent], f.mode) for f in faults.failures)
        self.failed_at: dict[int, tuple[int, str]] = {}  # row -> (step it failed, mode)
        self.excluded_at: dict[int, int] = {}  # row -> step it was excluded
        self.events: list[Event] = []
        self._fault_free_tests: int | None = None  # the detector's tests before the first failure

    def before_measure(self, k: int) -> None:
        """Fail the agents due at step ``k``."""
        while self._due and self._due[0][0] <= k:
            _, row, mode = self._due.pop(0)
            if mode == "stop":
                self.plant.halt(np.array([row]))
            if self._fault_free_tests is None and self.detector is not None:
                self._fault_free_tests = int(self.detector.agent_tests)  # step k is not tested yet
            self.failed_at[row] = (k, mode)
            self.events.append(Event("failure", k, k * self.dt, int(self.ids[row]), {"mode": mode}))

    def after_update(self, k: int, estimator: Any, measurements: Any) -> Formation | None:
        """Detection on what step ``k`` delivered (``measurements``) and the filter made of it; the new
        formation when a named follower was excluded, else None."""
        if self.detector is None:
            return None
        relative = getattr(measurements, "relative", None)
        if relative is None or not len(relative):
            return None
        observer, target, nis = estimator.innovations()
        named = self.detector.observe(observer, target, nis, k * self.dt).tolist()
        hypotheses = {d[0]: d[3] for d in getattr(self.detector, "detections", ()) if len(d) > 3}
        changed = None
        for row in named:
            failed = self.failed_at.get(row)  # scored here, after the fact: the detector never sees this
            detail: dict[str, Any] = {"by": "nis", "false_alarm": failed is None}
            if row in hypotheses:
                detail["hypothesis"] = hypotheses[row]
            if failed is not None:
                detail["delay_s"] = (k - failed[0]) * self.dt
            self.events.append(Event("detection", k, k * self.dt, int(self.ids[row]), detail))
            if self.faults.reconfigure and row not in self.excluded_at and row in self.formation.follower_index:
                changed = self._exclude(k, row, on_false_alarm=failed is None)
        return changed

    def _exclude(self, k: int, row: int, on_false_alarm: bool) -> Formation:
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
        detail = {**changes, "on_false_alarm": on_false_alarm}
        self.events.append(Event("reconfiguration", k, k * self.dt, int(self.ids[row]), detail))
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

    def detection(self) -> dict[str, Any]:
        """The scoring of the alarms against the failures and the design rate (module docstring)."""
        if self.detector is None:
            return {"available": False, "reason": self.unavailable}
        alarms = [e for e in self.events if e.kind == "detection"]
        false = [e for e in alarms if e.detail["false_alarm"]]
        found = {e.agent for e in alarms if not e.detail["false_alarm"]}
        failed = [int(self.ids[row]) for row in self.failed_at]
        first = min((k for k, _ in self.failed_at.values()), default=None)
        rate = float(self.detector.design_false_alarm_rate)
        tests = int(self.detector.agent_tests)
        free_tests = tests if self._fault_free_tests is None else self._fault_free_tests
        free_false = [e for e in false if first is None or e.step < first]
        return {
            "available": True,
            "alarms": len(alarms),
            "false_alarms": len(false),
            "detected": sum(a in found for a in failed),
            "missed": sum(a not in found for a in failed),
            "delays_s": {str(e.agent): e.detail["delay_s"] for e in alarms if not e.detail["false_alarm"]},
            "reconfigurations_on_false_alarms": sum(
                1 for e in self.events if e.kind == "reconfiguration" and e.detail.get("on_false_alarm")
            ),
            "design_false_alarm_rate": rate,
            "tests": tests,
            "expected_false_alarms_at_most": tests * rate,
            "measured_false_alarm_rate": len(false) / tests if tests else None,
            "fault_free": {
                "tests": free_tests,
                "false_alarms": len(free_false),
                "expected_false_alarms_at_most": free_tests * rate,
                "measured_false_alarm_rate": len(free_false) / free_tests if free_tests else None,
            },
        }

    def stats(self) -> dict[str, Any]:
        """The summary's record: events in time order, their scoring, and the detector's own counters."""
        out: dict[str, Any] = {"events": [e.record() for e in self.events], "detection": self.detection()}
        out["detector"] = self.detector.stats() if self.detector is not None else self.unavailable
        return out
