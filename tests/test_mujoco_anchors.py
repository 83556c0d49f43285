"""Anchors on the MuJoCo plant (issue 28): diffdrive robots with GPS that track r_HT like a leader.

A generated formation of 12 followers, 2 of them anchors (``cdcl generate --plant mujoco --anchors 2``), with
noisy GPS (``gps_std`` 5 cm, the generated file's is exact) so that the fixes' correction shows in the
anchors' covariances. The anchors must be violet in the scene, be localised by their own fixes (the leaders'
GPS filter, whatever the motion model) and seen there by the followers that measure them, command the
leaders' law on r_HT of their own reference positions, and the wheels must realise it: the run stays safe
and the anchors track as closely as the leaders.
"""

from __future__ import annotations

import numpy as np
import pytest

from control.laws import leader_control
from sim.compose import RunOptions, Setup
from sim.compose.components import make_plant
from sim.compose.run import resolve
from sim.core.colors import ANCHOR, FOLLOWER, LEADER
from sim.episode import run_episode
from sim.scenario.generate import GenerateOptions, generate
from sim.scenario.schema import parse_scenario

FOLLOWERS, ANCHORS = 12, 2
GPS_STD = 0.05  # [m] per axis
SHORT = 8.0  # [s] simulated of the 30-s plan: the anchors have moved 4-5 m


def anchored(motion_model: str = "double_integrator") -> Setup:
    data = generate(GenerateOptions(followers=FOLLOWERS, plant="mujoco", anchors=ANCHORS))
    data["noise"]["gps_std"] = GPS_STD
    data["estimator"]["motion_model"] = motion_model
    return Setup.from_scenario(parse_scenario(data))


@pytest.fixture(scope="module", params=["double_integrator", "unicycle"])
def short_run(request):
    setup = anchored(request.param)
    return setup, run_episode(setup, RunOptions(seed=0, duration=SHORT))


def test_anchors_are_violet_in_the_scene() -> None:
    setup = anchored()
    run = resolve(setup, RunOptions(seed=0))
    r0 = setup.formation.reference
    plant = make_plant(run, r0, 0 * r0, np.random.default_rng(0))
    f, model = setup.formation, plant.physics.model
    for rows, rgb in ((f.leader_index, LEADER), (f.anchor_index, ANCHOR), (f.follower_index, FOLLOWER)):
        for i in rows:
            rgba = model.geom(f"agent{int(f.ids[i])}/chassis").rgba
            np.testing.assert_allclose(rgba, [*(c / 255 for c in rgb), 1.0], atol=1e-6)


def test_anchors_are_localised_by_their_gps(short_run) -> None:
    setup, res = short_run
    f = setup.formation
    M, L = f.anchor_index, f.leader_index
    assert M.size == ANCHORS and np.isfinite(res.r_hat).all()
    sigma = np.sqrt(res.P[:, :, 0, 0])  # [m] per axis
    after = res.t >= 1.0
    # the leaders' GPS filter: fed by fixes every step, the anchors' σ settles where the leaders' does, below
    # one fix's σ; without fixes it would grow with the process noise (0.5 m/s², 3.6 m of 3σ by 8 s)
    assert sigma[after][:, M].max() < GPS_STD
    np.testing.assert_allclose(sigma[after][:, M].max(), sigma[after][:, L].max(), rtol=0.05)
    error = np.linalg.norm(res.r_hat - res.r, axis=-1)
    assert error[:, M].max() < 3 * GPS_STD  # measured 0.094 m
    # the followers that measure an anchor fuse what they see of it at its fix (8 of the 32 pairs): a filter
    # that kept an anchor where it started would gate those measurements out (a quarter of them by 8 s)
    counts = res.estimator_stats["measurements"]
    assert counts["used"] > 0 and counts["gated"] <= 0.01 * counts["used"]


def test_anchors_track_their_own_r_ht_with_the_leaders_law(short_run) -> None:
    setup, res = short_run
    f, gains = setup.formation, setup.scenario.gains
    M, L = f.anchor_index, f.leader_index
    for k in range(res.t.size):  # what they commanded: the leaders' law on their estimates and their own r_HT
        law = leader_control(res.r_hat[k, M], res.v_hat[k, M], res.r_ht[k, M], res.v_ht[k, M], gains.g1, gains.g2)
        np.testing.assert_allclose(res.u[k, M], law, atol=1e-12, err_msg=f"step {k}")
    # and the wheels realised it: they moved with the plan and track as closely as the leaders (0.16 / 0.17 m)
    assert np.linalg.norm(res.r[-1, M] - res.r[0, M], axis=-1).min() > 3.0
    tracking = np.linalg.norm(res.r - res.r_ht, axis=-1)
    assert tracking[:, M].max() < 1.2 * tracking[:, L].max()
    assert res.safety.safe, res.safety.first_violation(res.t)


@pytest.mark.slow
def test_a_full_episode_with_anchors_is_safe() -> None:
    """The whole 30-s plan and its settling, 3 anchors of 15 followers, the generated file as written."""
    data = generate(GenerateOptions(followers=15, plant="mujoco", anchors=3))
    setup = Setup.from_scenario(parse_scenario(data))
    res = run_episode(setup, RunOptions(seed=1))
    assert res.safety.safe, res.safety.first_violation(res.t)
    f = setup.formation
    tracking = np.linalg.norm(res.r - res.r_ht, axis=-1)
    assert tracking[:, f.anchor_index].max() < 1.2 * tracking[:, f.leader_index].max()
    error = np.linalg.norm(res.r_hat - res.r, axis=-1)
    assert error[:, f.anchor_index].max() < 1e-9  # exact fixes (gps_std 0): the anchors know where they are
