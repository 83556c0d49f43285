"""Naming a failed agent from the normalized innovations of the relative measurements (``[faults] failures``).

Each update delivers, for every relative measurement, its observer, its target and its NIS ``yᵀ S⁻¹ y``
computed with the prior P (before gating, so a gated outlier still shows its NIS; the filters'
``innovations()``). Under no fault a consistent filter's NIS is chi-square with 2 degrees of freedom and
its innovations are white, so the sum of the last ``c`` NIS of one observer/target pair is chi-square(2c).

The test, per pair and per agent:

- **Pair:** the sum ``s`` of the pair's last ``window_updates`` NIS (fewer, ``c``, until it has that many)
  is *anomalous* when it exceeds ``thresholds[c] = χ²₂c⁻¹(1 - false_alarm)``, the chi-square quantile
  exceeded with probability ``false_alarm`` under no fault.
- **Agent:** a failed agent spoils every measurement it takes part in, as observer or target, while a
  healthy neighbour of it spoils only the one it shares with it. So an agent is *suspect* when all of its
  recent pairs (measured within the last ``window_updates`` updates) are anomalous, and it is *named* when
  it is suspect and beats every agent it shares an anomalous pair with: it has more anomalous pairs, or as
  many and that one is suspect too with a weaker smallest ratio ``s / threshold``. A tie with a
  non-suspect blocks: a follower whose only pair is with a failed agent is suspect at once, but the failed
  one has at least as many anomalous pairs, and wins when its others turn anomalous too (paper10's graph:
  4, 5, 6, 7, 8, 9 measure 1, 2, 3, 4, 9, 5 and 10 measures 6, 7, 8, so every follower is in two or three
  pairs). An agent in a single pair with another follower can therefore never be told from it.
- **Exempt** rows (the leaders: GPS anchors whose relative measurements are anchored on their fixes) are
  never named; a pair with one counts against the other agent only. Agents named, or excluded with
  :meth:`NisDetector.exclude`, are no longer tested and their pairs no longer count for anybody.

False alarms: an agent is named only if each of its recent pairs, in particular a given one, is anomalous,
so under no fault the probability that a given agent is named at a given update is at most
``false_alarm`` (``false_alarm`` to the power of its pairs were they independent); over a run the expected
number of false detections is at most ``false_alarm`` times ``stats()["agent_tests"]`` (union bound, any
dependence between updates). The windows overlap, one test per agent and update.

A failure shows only in what the filter sees: a robot that stops while it is commanded to move departs
from the motion the filter predicts for it at once; one that stops at rest does not, until it is commanded
to move.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

WINDOW_UPDATES = 10  # NIS per pair in the window: 1 s at paper10's measurement period
FALSE_ALARM = 1e-6  # probability that a given agent is named at a given update under no fault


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

    Attributes
    ----------
    thresholds : (window_updates + 1,) float
        ``thresholds[c]``: the chi-square(2c) quantile a window of ``c`` NIS must exceed (``inf`` for 0).
    detections : list of (int, float, float)
        ``(row, time_s, statistic)`` of each named agent, in order: the time [s] passed to :meth:`observe`,
        and the smallest ``s / threshold`` over its recent pairs (> 1: all were anomalous).
    """

    def __init__(
        self,
        n_agents: int,
        window_updates: int = WINDOW_UPDATES,
        false_alarm: float = FALSE_ALARM,
        exempt: ArrayLike = (),
    ) -> None:
        if int(n_agents) < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}")
        if int(window_updates) < 1:
            raise ValueError(f"window_updates must be >= 1, got {window_updates}")
        if not 0.0 < float(false_alarm) < 1.0:
            raise ValueError(f"false_alarm must be in (0, 1), got {false_alarm}")
        self.n_agents, self.window, self.false_alarm = int(n_agents), int(window_updates), float(false_alarm)
        exempt = np.asarray(exempt, dtype=np.int64).ravel()
        self._check_rows(exempt, "exempt")
        self._exempt = np.zeros(self.n_agents, dtype=bool)
        self._exempt[exempt] = True
        self.thresholds = np.concatenate([[np.inf], chi2.isf(self.false_alarm, 2 * np.arange(1, self.window + 1))])
        self._ignored = np.zeros(self.n_agents, dtype=bool)  # named or excluded: not tested, pairs not counted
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
        self.detections: list[tuple[int, float, float]] = []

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

    def stats(self) -> dict[str, Any]:
        """Counters for a run's summary.

        ``agent_tests`` (agents tested, summed over updates) times ``false_alarm`` is the bound on the
        expected false detections (``false_alarm_bound``); ``pair_exceedances`` out of ``pair_tests`` is the
        pair-level rate, ``false_alarm`` under no fault.
        """
        return {
            "window_updates": self.window,
            "false_alarm": self.false_alarm,
            "updates": self.updates,
            "pair_tests": self.pair_tests,
            "pair_exceedances": self.pair_exceedances,
            "agent_tests": self.agent_tests,
            "false_alarm_bound": self.agent_tests * self.false_alarm,
            "detections": [{"row": r, "time_s": t, "statistic": s} for r, t, s in self.detections],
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
        pairs = np.bincount(end, minlength=N)
        anomalies = np.bincount(end, weights=bad, minlength=N).astype(np.int64)
        tested = ~self._exempt & ~self._ignored & (pairs > 0)
        self.agent_tests += int(tested.sum())
        suspect = tested & (anomalies == pairs)
        if not suspect.any():
            return np.empty(0, dtype=np.int64)
        weakest = np.full(N, np.inf)
        np.minimum.at(weakest, end, r)
        strength = np.where(suspect, 1.0 - 1.0 / (1.0 + weakest), 0.0)  # in (1/2, 1] for a suspect: a tie-break
        a, b = end[bad & ~self._exempt[other]], other[bad & ~self._exempt[other]]
        beats = (anomalies[a] > anomalies[b]) | (
            (anomalies[a] == anomalies[b]) & suspect[b] & (strength[a] > strength[b])
        )
        blocked = np.bincount(a[~beats], minlength=N) > 0
        named = np.flatnonzero(suspect & ~blocked)
        self._ignored[named] = True
        self.detections.extend((int(k), time_s, float(weakest[k])) for k in named)
        return named


REPEATS = 2  # consecutive scans an observer's every reading must repeat bit for bit to be named


class RepeatDetector:
    """Naming an agent whose relative sensor froze: its readings repeat bit for bit (``freeze_sensor``).

    The NIS test cannot name a frozen sensor under a filter that spreads each reading over every estimate
    (the joint filter moves the neighbours' estimates to fit it). A noisy sensor, though, never gives the same
    floating-point reading twice: the probability is zero for a continuous noise. So an observer is named when,
    for ``repeats`` consecutive scans, every pair it measured repeats its previous reading exactly (range and
    azimuth). Only meaningful when the sensors are noisy: exact sensors (``--noise off``) legitimately repeat
    readings of pairs that do not move relative to each other, so the caller switches it off then.

    Parameters
    ----------
    n_agents : int
    repeats : int
        Consecutive scans with every reading repeated, >= 1.

    Attributes
    ----------
    detections : list of (int, float)
        ``(row, time_s)`` of each named agent.
    """

    def __init__(self, n_agents: int, repeats: int = REPEATS) -> None:
        if int(repeats) < 1:
            raise ValueError(f"repeats must be >= 1, got {repeats}")
        self.n_agents, self.repeats = int(n_agents), int(repeats)
        self._keys = np.empty(0, dtype=np.int64)  # sorted pair keys observer * n + target
        self._last = np.empty((0, 2))  # last reading of each pair
        self._streak = np.zeros(self.n_agents, dtype=np.int64)  # scans in a row with all readings repeated
        self._ignored = np.zeros(self.n_agents, dtype=bool)
        self.scans = 0
        self.detections: list[tuple[int, float]] = []

    def observe(self, observer: ArrayLike, target: ArrayLike, z: ArrayLike, time_s: float) -> NDArray[np.int64]:
        """Take one delivery's readings ``z`` (M, 2) of pairs ``observer``, ``target`` (M,); the rows named."""
        o = np.asarray(observer, dtype=np.int64).ravel()
        t = np.asarray(target, dtype=np.int64).ravel()
        z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
        if not (o.size == t.size == z.shape[0]):
            raise ValueError(f"observer, target, z: expected the same length, got {o.size}, {t.size}, {z.shape[0]}")
        self.scans += 1
        if not o.size:
            return np.empty(0, dtype=np.int64)
        key = o * self.n_agents + t
        at = np.minimum(np.searchsorted(self._keys, key), max(self._keys.size - 1, 0))
        known = (self._keys[at] == key) if self._keys.size else np.zeros(key.size, dtype=bool)
        same = known & np.all(self._last[at] == z, axis=1) if self._keys.size else known
        # an observer's streak grows when every reading it delivered now repeats, and ends otherwise
        seen = np.bincount(o, minlength=self.n_agents) > 0
        fresh = np.bincount(o[~same], minlength=self.n_agents) > 0
        self._streak = np.where(seen, np.where(fresh, 0, self._streak + 1), self._streak)
        # remember the readings (a pair delivered twice at once keeps its last)
        keys = np.concatenate([self._keys, key])
        values = np.concatenate([self._last, z])
        order = np.argsort(keys, kind="stable")
        keys, values = keys[order], values[order]
        last = np.r_[keys[1:] != keys[:-1], True]
        self._keys, self._last = keys[last], values[last]
        named = np.flatnonzero((self._streak >= self.repeats) & ~self._ignored)
        self._ignored[named] = True
        self.detections.extend((int(k), float(time_s)) for k in named)
        return named

    def exclude(self, rows: ArrayLike) -> None:
        """Stop testing the agents of ``rows``."""
        self._ignored[np.asarray(rows, dtype=np.int64).ravel()] = True

    def stats(self) -> dict[str, Any]:
        return {
            "repeats": self.repeats,
            "scans": self.scans,
            "detections": [{"row": r, "time_s": t} for r, t in self.detections],
        }
