"""Control on what each follower received: the copies of its in-neighbours' broadcasts (issue: control ignored
communication).

- the copies, their ages and their constant-velocity prediction against a second implementation written here
  (a loop over links with the history of every broadcast), under scripted deliveries and a delay;
- the consensus law on a view equals the paper's law on the (N, 2) estimates when every copy is current, and
  a law that reads anything but the view is refused when it is made;
- on paper10 with the decentralized filter, 90% broadcast loss: the mean copy age is the geometric
  expectation for that loss within a bound from the number of links and steps, and the run behaves
  differently from the loss-free one; the central kinds ignore the loss unless asked
  (``faults.broadcasts_reach_control``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import sim
from control.registry import ControlLawError, make_law, register, unregister
from control.views import LocalView, local_consensus
from sim.faults.channels import _PairTable
from sim.faults.communication import ControlLinks
from tests.conftest import SCENARIOS

PAPER10 = SCENARIOS / "paper10.toml"


class ScriptedChannel:
    """The part of ``FaultChannel`` the control links read: its pair table, with deliveries set by the test."""

    casting = True

    def __init__(self, n: int, delay: int) -> None:
        self.cast_delay_steps = delay
        self.links = _PairTable(n, np.empty((0, 2), np.int64))
        self.links.add_column("newest", -1, np.int64)

    def deliver(self, k: int, keys: np.ndarray) -> None:
        """At step k, the broadcasts sent at k - delay arrive on the links with these keys."""
        if k - self.cast_delay_steps < 0 or not keys.size:
            return
        rows = self.links.index(keys // self.links.n, keys % self.links.n)
        self.links.columns["newest"][rows] = k - self.cast_delay_steps


@pytest.mark.parametrize("delay", [0, 2])
def test_copies_ages_and_predictions_equal_a_loop_over_links(paper10_formation, delay):
    f, n, dt = paper10_formation, paper10_formation.n_agents, 0.1
    rng = np.random.default_rng(4)
    channel = ScriptedChannel(n, delay)
    links = ControlLinks(n, dt, channel)
    F, rows = f.follower_index, f.in_rows
    keys = (np.repeat(F, 3) * n + rows.ravel()).astype(np.int64)
    history_r, history_v = [], []
    last = {int(key): 0 for key in keys}  # the initial copies count as sent at step 0
    for k in range(40):
        r, v = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
        history_r.append(r)
        history_v.append(v)
        arriving = keys[rng.random(keys.size) < 0.3]
        channel.deliver(k, arriving)
        if k >= delay:
            for key in arriving:
                last[int(key)] = k - delay
        view = links.view(k, f, r, v)
        for i, row in enumerate(F):
            for m, j in enumerate(rows[i]):
                s = last[int(row * n + j)]
                age = (k - s) * dt
                assert view.age_s[i, m] == pytest.approx(age, abs=1e-12)
                expected = history_r[s][j] + age * history_v[s][j]
                np.testing.assert_allclose(view.r_in[i, m], expected, rtol=0, atol=1e-12)
                np.testing.assert_array_equal(view.v_in[i, m], history_v[s][j])
        np.testing.assert_array_equal(view.r, r[F])
    stats = links.stats()
    assert stats["control_copies"] == "broadcast" and stats["control_copy_age_s"]["max"] > 0


def test_the_consensus_on_a_view_is_the_paper_law(paper10_formation):
    f = paper10_formation
    rng = np.random.default_rng(1)
    r, v = rng.normal(size=(f.n_agents, 2)), rng.normal(size=(f.n_agents, 2))
    shared = LocalView.current(f, r, v)
    own_copies = dataclasses.replace(shared, shared_r=None, shared_v=None)  # the per-link sum
    paper = f.W @ (6.0 * v + 9.0 * r)
    np.testing.assert_array_equal(local_consensus(f, shared, 6.0, 9.0), paper)
    np.testing.assert_allclose(local_consensus(f, own_copies, 6.0, 9.0), paper, rtol=0, atol=1e-12)
    # a stale copy of one in-neighbour moves only the followers that listen to it, by its weight
    stale = own_copies.r_in.copy()
    stale[0, 1] += [1.0, 0.0]
    moved = local_consensus(f, dataclasses.replace(own_copies, r_in=stale), 6.0, 9.0) - paper
    assert moved[0, 0] == pytest.approx(9.0 * f.in_weights[0, 1]) and np.abs(moved[1:]).max() < 1e-12


def test_a_law_of_every_agents_estimates_is_refused(paper10_formation):
    register("global_view", lambda formation, g1, g2, dt: lambda current, r_hat, v_hat: r_hat)
    try:
        with pytest.raises(ControlLawError, match=r"expected law\(formation, view\)"):
            make_law("global_view", paper10_formation, 6.0, 9.0, 0.1)
    finally:
        unregister("global_view")


def _lossy(kind: str, loss: float, **faults):
    base = sim.load(PAPER10)
    revised = sim.revise(base, estimator=kind)
    cfg = dataclasses.replace(revised.faults, broadcast_loss_probability=loss, **faults)
    return sim.revise(revised, faults=cfg)  # checked by the schema's rules, as a file would be


def _expected_mean_age_steps(p: float, steps: int) -> float:
    """E[age] averaged over steps 0..K-1 when each step's broadcast is lost with probability p and the initial
    copy counts as sent at step 0: at step k the age is min(G, k), G geometric with P(G >= j) = p^j."""
    k = np.arange(steps)
    return float(np.mean(p * (1 - p**k) / (1 - p)))


def test_control_sees_the_broadcast_loss_with_the_expected_copy_age():
    p = 0.9
    lossy = sim.run(_lossy("decentralized", p), seed=0)
    clean = sim.run(_lossy("decentralized", 0.0), seed=0)
    K, dt = lossy.result.t.size, 0.1
    links = 3 * (lossy.result.r.shape[1] - 3)
    ages = lossy.summary["communication"]["control_copy_age_s"]
    expected = _expected_mean_age_steps(p, K) * dt
    # Each link's age is a renewal process with correlation time about 2 / (1 - p) steps, so a run holds about
    # links * K (1 - p) / 2 independent ages; their s.d. is sqrt(p) / (1 - p) steps: four standard errors.
    independent = links * K * (1 - p) / 2
    bound = 4 * np.sqrt(p) / (1 - p) * dt / np.sqrt(independent)
    assert abs(ages["mean"] - expected) <= bound, (ages, expected, bound)
    assert ages["max"] > 10 * dt
    assert clean.summary["communication"] == {"control_copies": "current",
                                              "control_copy_age_s": {"mean": 0.0, "max": 0.0}}  # fmt: skip
    # the commands differ from the first step a copy is stale: control acts on what it received
    assert not np.array_equal(lossy.result.u, clean.result.u)
    assert lossy.summary["max_deviation_m"] > clean.summary["max_deviation_m"]


def test_the_central_kinds_listen_to_broadcasts_only_when_asked():
    asked = sim.run(_lossy("joint", 0.9, broadcasts_reach_control=True), seed=0, travel_time=20.0)
    assert asked.summary["communication"]["control_copies"] == "broadcast"
    assert asked.summary["communication"]["control_copy_age_s"]["mean"] > 0.3
    with pytest.raises(sim.CdclError, match="broadcasts_reach_control"):
        sim.run(_lossy("joint", 0.9), seed=0)
