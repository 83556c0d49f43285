"""The predicted lag: the largest deviation from r_HT of a noise-free run on the point plant, without running one.

The deviation of a run is two parts. Process and measurement noise leave a spread that no travel time removes
(``sim/studies/floor.py``); the plan leaves a deterministic lag, the loop falling behind the leaders'
acceleration, which shrinks as the travel time grows. This module computes the second part for a given travel
time by the loop of ``sim/episode.py`` with the point plant, the ``truth`` estimator and no noise, reduced to
what that case does: every agent starts on its desired state; leaders and anchors apply the leaders' law to
their planned states, followers the consensus law of ``control/laws.py`` on the true states; forward Euler in
the paper's order (the position moved with the velocity before the update). There are no sensors, no
estimator and no stored trajectory: O(N) memory (one chunk of desired states at a time) and some sparse
products per step, so a bisection on the travel time takes seconds at 10,000 agents, where one episode with
its (K, N, 2) arrays takes minutes and gigabytes.

It is the episode's own arithmetic, so it agrees with ``run_episode(..., RunOptions(noise=False,
estimator="truth"))`` to rounding (``tests/test_safe_defaults.py``). Not modelled: ``[faults]``, another
follower law (``[control] follower_law``), the plan's feed-forward, the MuJoCo drive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.laws import leader_control
from sim.compose import Setup
from sim.core import interrupts
from sim.episode import step_times

CHUNK_STEPS = 256  # steps whose desired states are computed together: memory 2 * 8 * 2 * N * CHUNK_STEPS bytes


@dataclass(frozen=True)
class Lag:
    """The noise-free run's worst deviation.

    Attributes
    ----------
    max_m : float
        The largest ``|r - r_HT|`` over every agent and step [m].
    agent : int
        The id of the agent where it occurs.
    time_s : float
        When it occurs [s].
    travel_time : float
        The travel time it is for [s].
    """

    max_m: float
    agent: int
    time_s: float
    travel_time: float


def predicted_lag(setup: Setup, travel_time: float | None = None) -> Lag:
    """The largest deviation from r_HT of a noise-free point-plant run at ``travel_time`` (the scenario's
    when None), over ``0 <= t <= T + settle`` as the episode samples it.

    Raises
    ------
    ValueError
        When ``travel_time`` is not > 0.
    """
    s, f = setup.scenario, setup.formation
    plan = setup.plan_for(travel_time)
    dt, g1, g2 = s.time.dt, s.gains.g1, s.gains.g2
    t = step_times(plan.travel_time, s.time.settle_time, dt)
    L, F, M = f.leader_index, f.follower_index, f.anchor_index
    r = v = None
    u = np.zeros((f.n_agents, 2))
    worst, at = -1.0, (0, 0)
    for start in range(0, t.size, CHUNK_STEPS):
        interrupts.check()
        rL, vL, _ = plan.state(t[start : start + CHUNK_STEPS])
        r_ht, v_ht = f.desired_positions(rL), f.desired_positions(vL)
        if r is None:  # the episode's start: every agent on its desired state
            r, v = r_ht[0].copy(), v_ht[0].copy()
        for j in range(rL.shape[0]):
            deviation = np.einsum("ij,ij->i", r - r_ht[j], r - r_ht[j])
            i = int(np.argmax(deviation))
            if deviation[i] > worst:
                worst, at = float(deviation[i]), (i, start + j)
            u[L] = leader_control(r[L], v[L], rL[j], vL[j], g1, g2)
            if M.size:
                u[M] = leader_control(r[M], v[M], r_ht[j, M], v_ht[j, M], g1, g2)
            u[F] = f.consensus(g1 * v + g2 * r)
            r = r + dt * v
            v = v + dt * u
    return Lag(float(np.sqrt(worst)), int(f.ids[at[0]]), float(t[at[1]]), float(plan.travel_time))
