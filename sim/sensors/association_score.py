"""Scoring the estimator's association of unlabelled detections after the run, against what they really were.

Why its own module: with ``[sensor] association = "gated"`` the sensor delivers detections without saying
which robot each one is (``RangeAzimuth.target = -1``), and the estimator associates them
(``estimator/association.py``). Whether it got them right is known only to the simulator, which saw the
scene: the sensor keeps that knowledge aside, in a :class:`TruthLog` the estimator never reads, and
:func:`score` compares the two records once the run is over.

The records line up by **tag**: the sensor numbers every detection it delivers (``RangeAzimuth.tag``, a
running number per sensor), and a ``[faults]`` channel between sensor and estimator carries the tag along
with the detection it drops, delays or delivers. The truth log maps tag -> true target row (-1: the
detection was not one robot, e.g. a lidar blob of two robots whose circle fit passed); the association log
(``AssociatingEstimator.assignment_log()``) maps tag -> the robot row the association chose and what
became of the detection (fused, or dropped and why).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

TRUTH_COLUMNS = ("tag", "step", "observer", "true_target", "wanted")


class TruthLog:
    """What each unlabelled detection a sensor delivered really was (the simulator's side, never the filter's).

    Attributes
    ----------
    issued : int
        Detections numbered so far (the next tag).
    """

    def __init__(self) -> None:
        self.issued = 0
        self._parts: list[tuple[NDArray[Any], ...]] = []

    def issue(
        self, step: int, observer: NDArray[np.int64], truth: NDArray[np.int64], wanted: NDArray[np.bool_]
    ) -> NDArray[np.int64]:
        """Number the M detections of one delivery and record what they were.

        Parameters
        ----------
        step : int
            The control step they are taken at.
        observer : (M,) int
            Observing robot rows.
        truth : (M,) int
            The robot row each detection really is, -1 for one that is not one robot.
        wanted : (M,) bool
            Whether ``(observer, truth)`` is a localization-graph pair (what the observer is meant to measure).

        Returns
        -------
        (M,) int64
            The tags, ``issued, issued + 1, ...``.
        """
        m = int(np.asarray(observer).size)
        tags = np.arange(self.issued, self.issued + m, dtype=np.int64)
        self.issued += m
        if m:
            self._parts.append((tags, np.full(m, step, dtype=np.int64), np.asarray(observer, dtype=np.int64),
                                np.asarray(truth, dtype=np.int64), np.asarray(wanted, dtype=bool)))  # fmt: skip
        return tags

    def arrays(self) -> dict[str, NDArray[Any]]:
        """The log as columns :data:`TRUTH_COLUMNS` of equal length, in tag order."""
        if not self._parts:
            empty = np.empty(0, dtype=np.int64)
            return {**dict.fromkeys(TRUTH_COLUMNS[:-1], empty), "wanted": np.empty(0, dtype=bool)}
        columns = zip(*self._parts, strict=True)
        return {name: np.concatenate(col) for name, col in zip(TRUTH_COLUMNS, columns, strict=True)}


def _columns(log: Any) -> dict[str, NDArray[Any]]:
    """A log given as an object with ``arrays()`` (or a method returning the columns) or as the columns."""
    if callable(log):
        log = log()
    if hasattr(log, "arrays"):
        log = log.arrays()
    return {k: np.asarray(v) for k, v in log.items()}


def score(truth_log: Any, assignment_log: Any) -> dict[str, Any]:
    """How many of the association's decisions were wrong, against the sensor's truth, matched by tag.

    Parameters
    ----------
    truth_log : TruthLog or mapping
        The sensor's columns :data:`TRUTH_COLUMNS` (``tag``, ``truth``, ``wanted`` are read).
    assignment_log : mapping, or an object or method giving one
        ``AssociatingEstimator.assignment_log()``: columns ``tag`` (-1: the detection carried none),
        ``target`` (the row the association chose, -1 for none) and ``outcome`` (index into
        :data:`estimator.association.OUTCOMES`).

    Returns
    -------
    dict
        - ``made``: associations fused by the filter (outcome ``made``) whose tag is in the truth log;
          ``wrong`` of them had another target than the truth (a detection that was not one robot is wrong
          whatever it was given), ``correct`` the rest; ``wrong_fraction`` = wrong / made (None when none).
        - ``assigned``, ``assigned_wrong``: the same over every detection the association gave a robot,
          including those then dropped for not being a localization-graph pair (``dropped_not_in_graph``).
        - ``dropped``: the other outcomes, counted.
        - ``delivered``: detections in the truth log; ``reached``: of those, how many the association saw
          (the rest were dropped on the way or were still in flight at the end); ``untagged``: association
          decisions without a tag or with one the truth log does not hold (not scored).
        - ``wanted``: delivered detections of localization-graph pairs; ``wanted_made``: those fused with
          their true target.
    """
    from estimator.association import OUTCOMES  # (here: every ideal-plant sensor imports this module)

    truth, assoc = _columns(truth_log), _columns(assignment_log)
    t_tag, t_truth = truth["tag"].astype(np.int64), truth["true_target"].astype(np.int64)
    t_wanted = truth["wanted"].astype(bool)
    order = np.argsort(t_tag, kind="stable")
    t_tag, t_truth, t_wanted = t_tag[order], t_truth[order], t_wanted[order]
    a_tag, target = assoc["tag"].astype(np.int64), assoc["target"].astype(np.int64)
    outcome = assoc["outcome"].astype(np.int64)
    at = np.minimum(np.searchsorted(t_tag, a_tag), max(t_tag.size - 1, 0))
    found = (a_tag >= 0) & (t_tag.size > 0) & (t_tag[at] == a_tag) if t_tag.size else np.zeros(a_tag.size, bool)
    real = np.where(found, t_truth[at] if t_tag.size else -1, -1)
    made = found & (outcome == OUTCOMES.index("made"))
    assigned = found & (target >= 0)
    wrong = made & ((real < 0) | (target != real))
    assigned_wrong = assigned & ((real < 0) | (target != real))
    n_made, n_wrong = int(made.sum()), int(wrong.sum())
    reached = np.zeros(t_tag.size, dtype=bool)
    reached[at[found]] = True
    right = np.zeros(t_tag.size, dtype=bool)
    right[at[made & ~wrong]] = True
    return {
        "made": n_made,
        "wrong": n_wrong,
        "correct": n_made - n_wrong,
        "wrong_fraction": n_wrong / n_made if n_made else None,
        "assigned": int(assigned.sum()),
        "assigned_wrong": int(assigned_wrong.sum()),
        "dropped": {name: int((found & (outcome == k)).sum()) for k, name in enumerate(OUTCOMES) if name != "made"},
        "delivered": int(t_tag.size),
        "reached": int(reached.sum()),
        "untagged": int((~found).sum()),
        "wanted": int(t_wanted.sum()),
        "wanted_made": int((right & t_wanted).sum()),
    }


def score_run(sensors: Any, estimator: Any) -> dict[str, Any] | None:
    """:func:`score` of a finished run's relative sensor (``sensors.relative.truth_log``) and estimator
    (``estimator.assignment_log()``); None when the run did not associate (oracle returns, ``truth``)."""
    log = getattr(getattr(sensors, "relative", None), "truth_log", None)
    assignments = getattr(estimator, "assignment_log", None)
    if log is None or assignments is None:
        return None
    return score(log, assignments)
