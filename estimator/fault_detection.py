"""Naming a failed agent from the normalized innovations of the relative measurements (``[faults]``).

Each update delivers, for every relative measurement, its observer, its target and its NIS ``yᵀ S⁻¹ y``
computed with the prior P (before gating, so a gated outlier still shows its NIS; the filters'
``innovations()``). Under no fault a consistent filter's NIS is chi-square with 2 degrees of freedom and
its innovations are white, so the sum of the last ``c`` NIS of one observer/target pair is chi-square(2c).
The detector sees nothing else: not the schedule of failures, not the readings themselves.

The test, per pair and per agent:

- **Pair:** the sum ``s`` of the pair's last ``window_updates`` NIS (fewer, ``c``, until it has that many)
  is *anomalous* when it exceeds ``thresholds[c] = χ²₂c⁻¹(1 - false_alarm)``, the chi-square quantile
  exceeded with probability ``false_alarm`` under no fault.
- **Agent, two hypotheses:** a failed robot (mode ``stop``) spoils every measurement it takes part in, as
  observer or target; a frozen sensor (mode ``freeze_sensor``) spoils the measurements its robot takes: its
  innovations grow as the true relative positions move away from the stale ones. So an agent is a *robot
  suspect* when all of its recent pairs (measured within the last ``window_updates`` updates) are
  anomalous, and otherwise a *sensor suspect* when all the recent pairs it observes are. Its hypothesis
  *explains* those anomalous pairs (all of them, or the observed ones).
- **Naming:** a robot suspect is named at once, a sensor suspect once it has been a suspect for
  ``patience`` consecutive updates (a frozen sensor's innovations grow over a second or more, and a robot
  that stopped nearby meanwhile shows in all of its pairs); either only if it beats every agent it shares
  an explained pair with: that one has fewer anomalous pairs than it explains, or as many and is a suspect
  too with a weaker smallest ratio ``s / threshold``, or as many and is no suspect while the suspect has
  been one for ``patience`` updates. A healthy neighbour of a stopped robot spoils only the pair it shares
  with it, so when that is its only pair (or its only observed one) it is a suspect at once and ties with
  the failed agent, which wins as soon as its other pairs turn anomalous too (on paper10 within one update);
  a tie that lasts ``patience`` updates is read as the suspect's own fault (a frozen sensor spoils its
  observed pairs only). Paper10's graph: 4, 5, 6, 7, 8, 9 measure 1, 2, 3, 4, 9, 5 and 10 measures 6, 7, 8.
- **Exempt** rows (the leaders: GPS anchors whose relative measurements are anchored on their fixes) are
  never named; a pair with one counts against the other agent only, so a leader's fault (a frozen GPS) is
  blamed on the follower that measures it. Agents named, or excluded with :meth:`NisDetector.exclude`, are
  no longer tested and their pairs no longer count for anybody.

What it cannot tell apart: the filter corrects other estimates with a frozen sensor's readings (the joint
filter every agent's, through the cross-covariances), so the spoiled innovations need not stay on the frozen
agent's pairs. On paper10 under the joint filter a frozen 7, 8 or 9 first spoils a pair anchored on a
leader down its chain of measurements (4 measuring 1, 5 measuring 2), and the agent at that end is named
instead. The simulator scores that as a false alarm (:class:`sim.faults.schedule.FailureSchedule`).

False alarms, the design rate: an agent is named only if it is a suspect, so only if every pair it observes
(every pair, for an agent that observes none) is anomalous, in particular a given one: under no fault the
probability that a given agent is named at a given update is at most ``false_alarm``, whatever the
attribution rule and the dependence between pairs and updates. One *test* is one agent tested at one
update (``stats()["agent_tests"]``); over a run the expected number of false detections is at most
``false_alarm`` times the tests (union bound). The windows overlap, so successive tests are dependent: the
bound holds for the expectation, and for the probability of any false alarm at all, not as a binomial law.

A failure shows only in what the filter sees: a robot that stops while it is commanded to move departs from
the motion the filter predicts for it at once, one that stops at rest does not, until it is commanded to
move; a frozen sensor shows only as far as the pairs it measures move relative to each other after it froze
(a rigid translation of the formation leaves its stale readings true).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

WINDOW_UPDATES = 10  # NIS per pair in the window: 1 s at paper10's measurement period
FALSE_ALARM = 1e-6  # probability that a given agent is named at a given update under no fault
PATIENCE = 5  # updates a suspect waits when it is only a sensor suspect, or tied with a non-suspect


class NisDetector:
    """Windowed chi-square tests of every observer/target pair, and the attribution to one agent.

    Parameters
    ----------
    n_agents : int
        Agents, rows in id order.
    window_updates : int
        NIS of each pair in its window (one per update that measures the pair), >= 1.
    false_alarm : float
        Probability, in (0, 1), that a pair's window sum exceeds its threshold under no fault, and the bound
        on the probability that a given agent is named at a given update (module docstring).
    exempt : (E,) int, optional
        Rows never named (the leaders).
    patience : int, optional
        Consecutive updates a sensor suspect, or a suspect tied with a non-suspect neighbour, must stay a
        suspect to be named, >= 1 (default :data:`PATIENCE`).

    Attributes
    ----------
    thresholds : (window_updates + 1,) float
        ``thresholds[c]``: the chi-square(2c) quantile a window of ``c`` NIS must exceed (``inf`` for 0).
    detections : list of (int, float, float, str)
        ``(row, time_s, statistic, hypothesis)`` of each named agent, in order: the time [s] passed to
        :meth:`observe`, the smallest ``s / threshold`` over the pairs its hypothesis explains (> 1: all were
        anomalous), and ``"robot"`` (all its pairs) or ``"sensor"`` (the pairs it observes).
    """

    def __init__(
        self,
        n_agents: int,
        window_updates: int = WINDOW_UPDATES,
        false_alarm: float = FALSE_ALARM,
        exempt: ArrayLike = (),
        patience: int | None = None,
    ) -> None:
        if int(n_agents) < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}")
        if int(window_updates) < 1:
            raise ValueError(f"window_updates must be >= 1, got {window_updates}")
        if not 0.0 < float(false_alarm) < 1.0:
            raise ValueError(f"false_alarm must be in (0, 1), got {false_alarm}")
        patience = PATIENCE if patience is None else int(patience)
        if patience < 1:
            raise ValueError(f"patience must be >= 1, got {patience}")
        self.n_agents, self.window, self.false_alarm = int(n_agents), int(window_updates), float(false_alarm)
        self.patience = patience
        exempt = np.asarray(exempt, dtype=np.int64).ravel()
        self._check_rows(exempt, "exempt")
        self._exempt = np.zeros(self.n_agents, dtype=bool)
        self._exempt[exempt] = True
        self.thresholds = np.concatenate([[np.inf], chi2.isf(self.false_alarm, 2 * np.arange(1, self.window + 1))])
        self._ignored = np.zeros(self.n_agents, dtype=bool)  # named or excluded: not tested, pairs not counted
        self._streak = np.zeros(self.n_agents, dtype=np.int64)  # consecutive updates each agent was a suspect
        # one slot per observer/target pair seen, in order of first appearance; `_order` sorts their keys
        self._observer = np.empty(0, dtype=np.int64)
        self._target = np.empty(0, dtype=np.int64)
        self._keys = np.empty(0, dtype=np.int64)
        self._order = np.empty(0, dtype=np.int64)
        self._nis = np.zeros((0, self.window))  # ring buffer of each pair's last NIS (0 where unused)
        self._head = np.empty(0, dtype=np.int64)  # next slot to write
        self._count = np.empty(0, dtype=np.int64)  # NIS held, <= window
        self._last = np.empty(0, dtype=np.int64)  # the update that last measured the pair
        self.updates = 0
        self.pair_tests = 0
        self.pair_exceedances = 0
        self.agent_tests = 0
        self.detections: list[tuple[int, float, float, str]] = []

    def observe(self, observer: ArrayLike, target: ArrayLike, nis: ArrayLike, time_s: float) -> NDArray[np.int64]:
        """Take the relative measurements of one update and test every agent.

        Parameters
        ----------
        observer, target : (M,) int
            Rows of each measurement's observer and target.
        nis : (M,) float
            Its NIS; NaN (not computed) is ignored.
        time_s : float
            Time of the update [s], kept with a detection.

        Returns
        -------
        (D,) int
            Rows of the agents named at this update (ascending; usually empty).
        """
        o = np.asarray(observer, dtype=np.int64).ravel()
        t = np.asarray(target, dtype=np.int64).ravel()
        x = np.asarray(nis, dtype=np.float64).ravel()
        if not (o.size == t.size == x.size):
            raise ValueError(f"observer, target, nis: expected the same length, got {o.size}, {t.size}, {x.size}")
        self._check_rows(o, "observer")
        self._check_rows(t, "target")
        self.updates += 1
        use = np.isfinite(x) & ~self._ignored[o] & ~self._ignored[t]
        if use.any():
            self._push(self._slots(o[use], t[use]), x[use])
        return self._test(float(time_s))

    def exclude(self, rows: ArrayLike) -> None:
        """Stop testing the agents of ``rows`` and counting their pairs (they were reconfigured away)."""
        rows = np.asarray(rows, dtype=np.int64).ravel()
        self._check_rows(rows, "rows")
        self._ignored[rows] = True

    @property
    def design_false_alarm_rate(self) -> float:
        """The bound on the probability that one test (an agent at an update) names an agent under no fault."""
        return self.false_alarm

    def stats(self) -> dict[str, Any]:
        """Counters for a run's summary.

        ``agent_tests`` (agents tested, summed over updates) times ``false_alarm`` is the bound on the
        expected false detections (``false_alarm_bound``); ``pair_exceedances`` out of ``pair_tests`` is the
        pair-level rate, ``false_alarm`` under no fault for a consistent filter (a check of its calibration).
        """
        return {
            "window_updates": self.window,
            "false_alarm": self.false_alarm,
            "patience_updates": self.patience,
            "updates": self.updates,
            "pair_tests": self.pair_tests,
            "pair_exceedances": self.pair_exceedances,
            "agent_tests": self.agent_tests,
            "false_alarm_bound": self.agent_tests * self.false_alarm,
            "detections": [{"row": r, "time_s": t, "statistic": s, "hypothesis": h} for r, t, s, h in self.detections],
        }

    # ------------------------------------------------------------------------------------------------------

    def _check_rows(self, rows: NDArray[np.int64], name: str) -> None:
        if rows.size and (rows.min() < 0 or rows.max() >= self.n_agents):
            raise ValueError(f"{name}: rows must be in [0, {self.n_agents})")

    def _slots(self, o: NDArray[np.int64], t: NDArray[np.int64]) -> NDArray[np.int64]:
        """The slot of each pair, new slots appended for pairs not seen before."""
        keys = o * self.n_agents + t
        slot, found = self._find(keys)
        if not found.all():
            fresh, first = np.unique(keys[~found], return_index=True)
            self._observer = np.concatenate([self._observer, o[~found][first]])
            self._target = np.concatenate([self._target, t[~found][first]])
            self._keys = np.concatenate([self._keys, fresh])
            self._order = np.argsort(self._keys, kind="stable")
            n = fresh.size
            self._nis = np.vstack([self._nis, np.zeros((n, self.window))])
            self._head = np.concatenate([self._head, np.zeros(n, dtype=np.int64)])
            self._count = np.concatenate([self._count, np.zeros(n, dtype=np.int64)])
            self._last = np.concatenate([self._last, np.full(n, -self.window, dtype=np.int64)])
            slot, _ = self._find(keys)
        return slot

    def _find(self, keys: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        """The slot of each key, and whether it has one (keys are ``observer * n_agents + target``)."""
        if self._keys.size == 0:
            return np.zeros(keys.size, dtype=np.int64), np.zeros(keys.size, dtype=bool)
        sorted_keys = self._keys[self._order]
        at = np.minimum(np.searchsorted(sorted_keys, keys), sorted_keys.size - 1)
        return self._order[at], sorted_keys[at] == keys

    def _push(self, slot: NDArray[np.int64], x: NDArray[np.float64]) -> None:
        """Append NIS ``x`` to the windows of ``slot`` (a pair measured twice in one update takes both)."""
        order = np.argsort(slot, kind="stable")
        slot, x = slot[order], x[order]
        start = np.flatnonzero(np.r_[True, slot[1:] != slot[:-1]])
        rank = np.arange(slot.size) - np.repeat(start, np.diff(np.r_[start, slot.size]))
        self._nis[slot, (self._head[slot] + rank) % self.window] = x
        added = np.bincount(slot, minlength=self._keys.size)
        self._head = (self._head + added) % self.window
        self._count = np.minimum(self._count + added, self.window)
        self._last[added > 0] = self.updates

    def _test(self, time_s: float) -> NDArray[np.int64]:
        N = self.n_agents
        recent = (self._count > 0) & (self.updates - self._last < self.window)
        recent &= ~self._ignored[self._observer] & ~self._ignored[self._target]
        o, t = self._observer[recent], self._target[recent]
        ratio = self._nis[recent].sum(axis=1) / self.thresholds[self._count[recent]]
        anomalous = ratio > 1.0
        self.pair_tests += int(recent.sum())
        self.pair_exceedances += int(anomalous.sum())
        # every pair counts for both of its ends: `end` is the agent, `other` the one it shares the pair with
        end, other = np.concatenate([o, t]), np.concatenate([t, o])
        bad, r = np.concatenate([anomalous, anomalous]), np.concatenate([ratio, ratio])
        observes = np.r_[np.ones(o.size, dtype=bool), np.zeros(t.size, dtype=bool)]  # `end` is the observer
        pairs = np.bincount(end, minlength=N)
        anomalies = np.bincount(end, weights=bad, minlength=N).astype(np.int64)
        observed = np.bincount(o, minlength=N)
        observed_bad = np.bincount(o, weights=anomalous, minlength=N).astype(np.int64)
        tested = ~self._exempt & ~self._ignored & (pairs > 0)
        self.agent_tests += int(tested.sum())
        robot = tested & (anomalies == pairs)
        sensor = tested & ~robot & (observed > 0) & (observed_bad == observed)
        suspect = robot | sensor
        self._streak = np.where(suspect, self._streak + 1, 0)
        if not suspect.any():
            return np.empty(0, dtype=np.int64)
        explains = np.where(robot, anomalies, observed_bad)  # the anomalous pairs its hypothesis explains
        mine = bad & (robot[end] | (sensor[end] & observes))  # those pairs, at the suspect's end
        weakest = np.full(N, np.inf)
        np.minimum.at(weakest, end[mine], r[mine])
        strength = np.where(suspect, 1.0 - 1.0 / (1.0 + weakest), 0.0)  # in (1/2, 1] for a suspect: a tie-break
        shared = mine & ~self._exempt[other]
        a, b = end[shared], other[shared]
        tied = anomalies[b] == explains[a]
        beats = (
            (anomalies[b] < explains[a])
            | (tied & suspect[b] & (strength[a] > strength[b]))
            | (tied & ~suspect[b] & (self._streak[a] >= self.patience))
        )
        blocked = np.bincount(a[~beats], minlength=N) > 0
        ready = robot | (self._streak >= self.patience)  # a sensor suspect waits: its innovations grow slowly
        named = np.flatnonzero(suspect & ready & ~blocked)
        self._ignored[named] = True
        self.detections.extend((int(k), time_s, float(weakest[k]), "robot" if robot[k] else "sensor") for k in named)
        return named
