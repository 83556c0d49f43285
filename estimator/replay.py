"""Late relative measurements folded in exactly, by buffering and re-running the filter from their step.

Under measurement latency (``[faults] latency_s``) a range/azimuth measurement taken at control step j
arrives at a step k > j (``RangeAzimuth.taken``), possibly after measurements taken later than it. Folding
it in at step k would use it against the wrong prior (and anchor it on the wrong fix); dropping it loses
it. :class:`LateMeasurementBuffer` re-runs instead. It wraps a filter that can save and restore its state
(:class:`Rewindable`: :class:`estimator.double_integrator.ekf.CooperativeEKF`) and keeps, for each of the last
``horizon_steps`` steps,

- the filter's checkpoint from just before that step's update,
- that step's measurements: the GPS fixes delivered at it and the relative measurements taken at it that
  have arrived so far,
- that step's motion (the ``predict`` that followed the update).

When measurements taken at earlier steps arrive, it adds each to the step it was taken at, rewinds the
filter to the checkpoint of the earliest of those steps and runs update and predict again from there up to
the current step, whose update then runs as usual; the checkpoints of the re-run steps are taken again on
the way. The filter's state (estimate, covariance, counters, NIS history) is then what it would have been
with every measurement delivered on time and the same motions: the motions are those applied, computed
from the estimates the loop had then, which a late measurement cannot change.

A batch the buffer assembles (a step with late measurements added, or a delivery that mixes this step's
measurements with late ones) is put in (observer, target) order, stably, so it does not depend on the order
of arrival. The result equals the on-time filter's bit for bit when the sensor delivers in that order (the
ideal plant's sensor does when each follower's targets are listed in increasing row order, as in paper10);
otherwise it differs by the rounding of a stacked solve in another row order (and, for the ``sequential``
method, by the relinearization order). A delivery without late measurements (``taken`` None or equal to
the step) is passed on untouched, so a run without latency is bit-identical to the bare filter's.

GPS fixes are never late: the fixes delivered at step k are those of step k.

A measurement that arrives more than ``horizon_steps`` steps after it was taken cannot be re-run (its step's
checkpoint is gone): it is left out and counted in ``late.too_old``, never dropped without trace.
:func:`horizon_for_latency` picks a horizon from the largest latency so that this does not happen. A
horizon costs memory only (one checkpoint, thus one copy of P, per step); the time spent depends on the
delays that occur: a delivery whose oldest late measurement is d steps old re-runs d updates and predicts.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from estimator.base import Estimate, Estimator, InitialState, Motion
from estimator.measurements import Measurements, RangeAzimuth


class Rewindable(Estimator, Protocol):
    """An estimator whose state can be saved and restored exactly (what :class:`LateMeasurementBuffer` wraps)."""

    def checkpoint(self) -> object:
        """An opaque copy of the estimator's mutable state."""

    def rewind(self, checkpoint: object) -> None:
        """Restore the state of ``checkpoint`` exactly."""


def horizon_for_latency(max_latency: float, dt: float) -> int:
    """The ``horizon_steps`` that folds in every measurement up to ``max_latency`` late.

    ``ceil(max_latency / dt)`` steps plus one, so that however the latency is rounded to whole steps
    (down, to nearest or up) no measurement is too old; the extra step costs one checkpoint of memory.

    Parameters
    ----------
    max_latency : float
        The largest delay between taking a measurement and its delivery, in seconds (>= 0).
    dt : float
        The control sample time, in seconds (> 0).

    Returns
    -------
    int
        Steps of history to keep (>= 1).
    """
    if not (math.isfinite(max_latency) and max_latency >= 0):
        raise ValueError(f"max_latency must be finite and >= 0, got {max_latency!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    # the 1e-9 keeps a latency of a whole number of steps (0.3 s / 0.1 s = 2.9999999999999996) at that number
    return max(int(math.ceil(max_latency / dt - 1e-9)), 0) + 1


def _pair_keys(observer: NDArray[np.int64], target: NDArray[np.int64]) -> NDArray[np.int64]:
    """One integer per (observer, target) pair (a pair is measured at most once per step)."""
    return np.asarray(observer, dtype=np.int64) * (1 << 32) + np.asarray(target, dtype=np.int64)


def copy_motion(motion: Motion) -> Motion:
    """``motion`` with its own copies of the arrays it holds."""
    enc = motion.encoders
    if enc is not None:
        enc = dataclasses.replace(enc, angles=np.array(enc.angles, copy=True), rates=np.array(enc.rates, copy=True))
    return Motion(np.array(motion.u, dtype=np.float64, copy=True), motion.dt, enc)


@dataclass
class _Step:
    """What one past step needs to be run again: the state before it, its measurements and its motion."""

    step: int
    checkpoint: object | None  # None when horizon_steps = 0 (nothing is ever re-run)
    measurements: Measurements  # what the inner filter's update gets for this step
    motion: Motion | None = None  # None until the step's predict


def _ordered_batch(parts: list[RangeAzimuth | None]) -> RangeAzimuth | None:
    """One batch of the measurements of ``parts``, in stable (observer, target) order, ``taken`` dropped.

    ``copy_age`` is kept when every part has one.
    """
    parts = [p for p in parts if p is not None and len(p)]
    if not parts:
        return None
    observer = np.concatenate([np.asarray(p.observer, dtype=np.int64) for p in parts])
    target = np.concatenate([np.asarray(p.target, dtype=np.int64) for p in parts])
    z = np.concatenate([np.asarray(p.z, dtype=np.float64) for p in parts])
    ages = [p.copy_age for p in parts]
    copy_age = None if any(a is None for a in ages) else np.concatenate([np.asarray(a, dtype=np.int64) for a in ages])
    order = np.lexsort((target, observer))
    return RangeAzimuth(observer[order], target[order], z[order], None, None if copy_age is None else copy_age[order])


def _subset(rel: RangeAzimuth, keep: NDArray[np.bool_]) -> RangeAzimuth:
    """The measurements ``keep`` (M,) of ``rel``, ``taken`` dropped."""
    age = None if rel.copy_age is None else np.asarray(rel.copy_age)[keep]
    return RangeAzimuth(
        np.asarray(rel.observer)[keep], np.asarray(rel.target)[keep], np.asarray(rel.z)[keep], None, age
    )


class LateMeasurementBuffer:
    """An estimator that folds late relative measurements in at the step they were taken (module docstring).

    Implements the :class:`estimator.base.Estimator` protocol around ``inner``; the loop calls ``update``
    and ``predict`` alternately, one update per step, as ``sim/episode.py`` does.

    Parameters
    ----------
    inner : Rewindable
        The filter that is run (and re-run); for example a
        :class:`estimator.double_integrator.ekf.CooperativeEKF`.
    horizon_steps : int
        How many steps back a late measurement is folded in: one taken at step j and delivered at step k is
        folded in when ``k - j <= horizon_steps`` and counted in ``too_old`` otherwise (>= 0; 0 counts every
        late measurement as too old). See :func:`horizon_for_latency`.

    Attributes
    ----------
    inner : Rewindable
    horizon_steps : int
    folded : int
        Late measurements folded in at the step they were taken, since ``reset``.
    too_old : int
        Late measurements left out because their step was beyond the horizon.
    replays : int
        Deliveries that made the filter re-run (those that brought late measurements to fold in).
    replayed_steps : int
        Steps re-run over all replays (each one update and one predict).
    max_delay_steps : int
        The largest ``k - j`` of a measurement folded in (0: none late).
    """

    def __init__(self, inner: Rewindable, horizon_steps: int) -> None:
        if not (callable(getattr(inner, "checkpoint", None)) and callable(getattr(inner, "rewind", None))):
            raise TypeError(f"inner must have checkpoint() and rewind(), got {type(inner).__name__}")
        if isinstance(horizon_steps, bool) or not isinstance(horizon_steps, (int, np.integer)) or horizon_steps < 0:
            raise ValueError(f"horizon_steps must be an int >= 0, got {horizon_steps!r}")
        self.inner = inner
        self.horizon_steps = int(horizon_steps)
        self._steps: list[_Step] = []  # the last horizon_steps steps, oldest first
        self._next_step = 0
        self._updated = False  # an update is waiting for its predict
        self._reset_counters()

    @property
    def name(self) -> str:
        """The inner estimator's name."""
        return self.inner.name

    def _reset_counters(self) -> None:
        self.folded = self.too_old = self.replays = self.replayed_steps = self.max_delay_steps = 0

    # ------------------------------------------------------------------------------------------------------
    # Estimator protocol

    def reset(self, initial: InitialState, rng: np.random.Generator) -> None:
        """Reset the inner estimator (which draws with ``rng``) and forget every stored step."""
        self.inner.reset(initial, rng)
        self._steps = []
        self._delivered: list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]] = []
        self._next_step = 0
        self._updated = False
        self._reset_counters()

    def update(self, measurements: Measurements) -> None:
        """Fold in the measurements delivered at this step: late ones at their steps, then this step's.

        Parameters
        ----------
        measurements : Measurements
            ``gps_r`` (3, 2) [m], the fixes of this step; ``relative``, this step's measurements and late
            ones (``taken`` < ``step``); ``step``, this control step (None: the one after the previous
            update's, counting from 0 after ``reset``).

        Raises
        ------
        ValueError
            When the step does not increase, a measurement is taken after the step it is delivered at, or
            it was taken at a step, within the horizon, at which ``update`` was not called.
        RuntimeError
            When ``predict`` was not called after the previous update.
        """
        if not isinstance(measurements, Measurements):
            raise TypeError(f"{type(self).__name__} needs Measurements, got {type(measurements)}")
        if self._updated:
            raise RuntimeError("update called twice without predict: one update and one predict per step")
        k = self._next_step if measurements.step is None else int(measurements.step)
        if k < self._next_step:
            raise ValueError(f"step {k} after step {self._next_step - 1}: steps must increase")
        current = measurements
        self._delivered = []  # innovations of the measurements delivered now (innovations())
        rel = measurements.relative
        if rel is not None and rel.taken is not None and len(rel):
            taken = np.asarray(rel.taken, dtype=np.int64)
            if np.any(taken > k):
                raise ValueError(f"relative: measurements taken at steps after the step {k} they are delivered at")
            late = taken < k
            if late.any():
                self._fold_in(rel, taken, late, k)
                on_time = _ordered_batch([_subset(rel, ~late)])
                current = Measurements(measurements.gps_r, on_time, step=k)
        checkpoint = self.inner.checkpoint() if self.horizon_steps > 0 else None
        self.inner.update(current)
        if current.relative is not None and len(current.relative):
            self._delivered.append(self.inner.innovations())
        self._updated = True
        self._steps.append(_Step(k, checkpoint, current))
        # a delivery at step k + 1 folds in measurements taken at steps >= k + 1 - horizon_steps
        del self._steps[: sum(s.step < k + 1 - self.horizon_steps for s in self._steps)]
        self._next_step = k + 1

    def _fold_in(self, rel: RangeAzimuth, taken: NDArray[np.int64], late: NDArray[np.bool_], k: int) -> None:
        """Add the late measurements ``late`` (M,) of ``rel`` to their steps and re-run from the earliest."""
        stored = np.fromiter((s.step for s in self._steps), dtype=np.int64, count=len(self._steps))
        lo = k - self.horizon_steps  # the oldest step a measurement delivered now may be folded in at
        old = late & (taken < lo)
        self.too_old += int(old.sum())
        late = late & ~old
        if not late.any():
            return
        at = np.searchsorted(stored, taken[late])
        found = at < stored.size
        found[found] = stored[at[found]] == taken[late][found]
        if not found.all():  # within the horizon but never updated (not the episode loop's pattern)
            raise ValueError(f"relative: taken at step {int(taken[late][~found][0])}, at which update was not called")
        self.folded += int(late.sum())
        self.max_delay_steps = max(self.max_delay_steps, int(k - taken[late].min()))
        for i in np.unique(at):  # one per step with late measurements (at most horizon_steps)
            entry = self._steps[i]
            new = _subset(rel, late & (taken == entry.step))
            entry.measurements = Measurements(
                entry.measurements.gps_r, _ordered_batch([entry.measurements.relative, new]), step=entry.step
            )
        first = int(at.min())
        self.inner.rewind(self._steps[first].checkpoint)
        arrived = _pair_keys(rel.observer, rel.target)
        for i, entry in enumerate(self._steps[first:], start=first):
            if i > first:  # the state before this step's update has changed
                entry.checkpoint = self.inner.checkpoint()
            self.inner.update(entry.measurements)
            if i in at:  # the NIS of the measurements that arrived now, from the update of their own step
                observer, target, nis = self.inner.innovations()
                mine = np.isin(_pair_keys(observer, target), arrived[late & (taken == entry.step)])
                self._delivered.append((observer[mine], target[mine], nis[mine]))
            self.inner.predict(entry.motion)
        self.replays += 1
        self.replayed_steps += len(self._steps) - first

    def estimate(self) -> Estimate:
        """The inner estimator's current estimate."""
        return self.inner.estimate()

    def predict(self, motion: Motion) -> None:
        """Propagate the inner estimator with ``motion``, and keep it for re-runs of this step.

        Raises
        ------
        RuntimeError
            When no update preceded it since the last predict (or the reset).
        """
        if not self._updated:
            raise RuntimeError("predict without update: one update and one predict per step")
        self.inner.predict(motion)
        if self._steps:  # none with horizon_steps = 0
            # a copy: the caller may reuse its arrays (the episode loop writes each step's inputs into one
            # array), and a re-run must apply the inputs of that step, not the latest ones
            self._steps[-1].motion = copy_motion(motion)
        self._updated = False

    def stats(self) -> dict[str, Any]:
        """The inner estimator's counters, and ``late``: late measurements folded in, too old, re-runs."""
        return {
            **self.inner.stats(),
            "late": {
                "folded": int(self.folded),
                "too_old": int(self.too_old),
                "replays": int(self.replays),
                "replayed_steps": int(self.replayed_steps),
                "max_delay_steps": int(self.max_delay_steps),
            },
        }

    def innovations(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
        """``(observer, target, nis)`` of every measurement delivered at this step, each once: a late one's
        NIS from the re-run update of the step it was taken at (its prior there), then this step's own.
        Empty when nothing was delivered."""
        if not self._delivered:
            e = np.empty(0, dtype=np.int64)
            return e, e, np.empty(0)
        return tuple(np.concatenate(parts) for parts in zip(*self._delivered, strict=True))  # type: ignore[return-value]
