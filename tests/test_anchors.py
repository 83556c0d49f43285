"""Anchors (issue 28, part 1): followers with GPS and the leaders' plan, tracking r_HT like a leader.

An anchor is ``role = "anchor"``: a reference position strictly inside the leading triangle, no in-neighbours,
no measures. Followers may list and measure it. It has the leaders' GPS, tracks ``r_HT`` of its own reference
position with the leaders' law, and is an input of the consensus (no row of ``W``); the leading triangle stays
the three leaders'.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from typing import Any

import numpy as np
import pytest

from sim.compose.run import RunOptions, Setup
from sim.episode import run_episode
from sim.scenario.config import ScenarioError
from sim.scenario.generate import GenerateOptions, generate, graph_depths
from sim.scenario.schema import load_scenario, parse_scenario
from sim.studies.check import check_report
from tests.conftest import SCENARIOS

PAPER10 = tomllib.loads((SCENARIOS / "paper10.toml").read_text(encoding="utf-8"))
ANCHOR = 9  # paper10's follower 9 (in-neighbour of 8 and 10, measured by 8)


def paper10(**sections: dict[str, Any]) -> dict[str, Any]:
    data = copy.deepcopy(PAPER10)
    for name, values in sections.items():
        data[name] = {**data.get(name, {}), **values}
    return data


def with_anchor(data: dict[str, Any], agent: int = ANCHOR) -> dict[str, Any]:
    for a in data["agents"]:
        if a["id"] == agent:
            a["role"] = "anchor"
            a.pop("in_neighbors", None)
            a.pop("measures", None)
    return data


def entry(data: dict[str, Any], agent: int) -> dict[str, Any]:
    return next(a for a in data["agents"] if a["id"] == agent)


# --- the scenario ---------------------------------------------------------------------------------------------
def test_an_anchor_is_read_and_is_an_input_of_the_consensus() -> None:
    s = parse_scenario(with_anchor(paper10()))
    assert s.agent(ANCHOR).role == "anchor"
    assert s.anchor_ids.tolist() == [ANCHOR]
    assert ANCHOR not in s.follower_ids.tolist()
    f = Setup.from_scenario(s).formation
    assert f.anchor_ids == (ANCHOR,)
    assert f.ids[f.gps_index].tolist() == [1, 2, 3, ANCHOR]  # the leaders, then the anchors
    assert ANCHOR not in f.follower_ids.tolist() and f.W.shape == (6, 10)
    assert f.ids[f.contained_index].tolist() == [4, 5, 6, 7, 8, 9, 10]
    # r_HT is still that of the leading triangle: -A^-1 B (inputs: leaders, anchor) maps the inputs' alpha
    alpha = f.alpha_all
    assert np.allclose(-np.linalg.solve(f.A, f.B) @ alpha[f.gps_index], alpha[f.follower_index])
    assert parse_scenario(s.to_dict()) == s  # round trip


@pytest.mark.parametrize(
    ("key", "value", "pattern"),
    [
        ("in_neighbors", [3, 5, 10], r"agents\[8\]\.in_neighbors: an anchor has GPS and tracks r_HT .*\(agent 9\)"),
        ("measures", [5], r"agents\[8\]\.measures: an anchor localises by GPS and takes no measurements.*\(agent 9\)"),
    ],
)
def test_an_anchor_with_in_neighbours_or_measures_is_refused(key: str, value: list[int], pattern: str) -> None:
    data = with_anchor(paper10())
    entry(data, ANCHOR)[key] = value
    with pytest.raises(ScenarioError, match=pattern):
        parse_scenario(data)


def test_an_anchor_outside_the_leading_triangle_is_refused() -> None:
    data = with_anchor(paper10())
    entry(data, ANCHOR)["position"] = [-5.0, -5.0]
    with pytest.raises(ScenarioError, match=r"agents\[8\]\.position: anchor 9 is not strictly inside the leading"):
        Setup.from_scenario(parse_scenario(data))


def test_only_anchors_and_no_follower_is_refused() -> None:
    data = paper10()
    for a in data["agents"]:
        if a["role"] == "follower":
            a["role"] = "anchor"
            a.pop("in_neighbors", None)
            a.pop("measures", None)
    with pytest.raises(ScenarioError, match='at least one agent with role "follower"'):
        parse_scenario(data)


def test_gps_outages_and_failures_of_an_anchor() -> None:
    outage = {"gps_outages": [{"agent": ANCHOR, "start_s": 2.0, "end_s": 4.0}]}
    parse_scenario(with_anchor(paper10(faults=outage)))  # an anchor has GPS: its outage is accepted
    with pytest.raises(ScenarioError, match=r"gps_outages\[0\]\.agent: expected a leader's or an anchor's id"):
        parse_scenario(paper10(faults=outage))  # 9 is a follower there
    stop = {"failures": [{"agent": ANCHOR, "time_s": 3.0, "mode": "stop"}], "reconfigure": True}
    with pytest.raises(ScenarioError, match="agent 9 is an anchor"):
        parse_scenario(with_anchor(paper10(faults=stop)))


def test_check_lists_the_anchors() -> None:
    report = check_report(Setup.from_scenario(parse_scenario(with_anchor(paper10()))))
    assert report["anchors"] == [ANCHOR]
    assert ANCHOR not in report["followers"]
    assert report["spectral_radius"] < 1.0


# --- the run --------------------------------------------------------------------------------------------------
def test_an_anchor_moves_as_the_affine_combination_of_the_leaders_noise_free() -> None:
    """With the true state and no noise, the anchor runs the leaders' law on r_HT of its reference position,
    which is affine in the leaders' plan: its state is that combination of the leaders' at every step, so
    its tracking error is the same combination of theirs (no larger than the largest)."""
    setup = Setup.from_scenario(parse_scenario(with_anchor(paper10())))
    f = setup.formation
    for feedforward in (False, True):
        res = run_episode(setup, RunOptions(seed=0, estimator="truth", noise=False, feedforward=feedforward))
        a = f.alpha_all[f.anchor_index[0]]
        combo = np.einsum("j,kjd->kd", a, res.r[:, f.leader_index])
        assert np.max(np.abs(res.r[:, f.anchor_index[0]] - combo)) < 1e-9
        err = np.linalg.norm(res.r - res.r_ht, axis=-1)
        assert err[:, f.anchor_index[0]].max() <= err[:, f.leader_index].max() + 1e-12
        e_leaders = res.r[:, f.leader_index] - res.r_ht[:, f.leader_index]  # the plan's Euler error, theirs
        e_anchor = res.r[:, f.anchor_index[0]] - res.r_ht[:, f.anchor_index[0]]
        assert np.max(np.abs(e_anchor - np.einsum("j,kjd->kd", a, e_leaders))) < 1e-9


@pytest.mark.parametrize("kind", ["joint", "decentralized"])
def test_the_filters_localise_an_anchor_by_its_gps_and_its_outage(kind: str) -> None:
    faults = {"gps_outages": [{"agent": ANCHOR, "start_s": 2.0, "end_s": 4.0}]}
    data = with_anchor(paper10(faults=faults, noise={"gps_std": 0.05}, estimator={"kind": kind}))
    setup = Setup.from_scenario(parse_scenario(data))
    res = run_episode(setup, RunOptions(seed=0, duration=6.0))
    row = int(setup.formation.anchor_index[0])
    assert np.isfinite(res.r_hat).all()
    sigma = np.sqrt(res.P[:, row, 0, 0])
    t = res.t
    before, during = sigma[(t > 1.0) & (t < 2.0)].max(), sigma[(t > 3.5) & (t < 4.0)].min()
    assert during > 2 * before  # dead reckoning while its GPS is out
    assert res.faults["gps_outages"][0]["agent"] == ANCHOR
    assert np.linalg.norm(res.r_hat[:, row] - res.r[:, row], axis=-1)[t < 2.0].max() < 0.5


# --- generate --anchors ----------------------------------------------------------------------------------------
def test_generate_places_k_anchors_and_check_accepts_the_file(tmp_path) -> None:
    from sim.cli import main

    out = tmp_path / "g.toml"
    assert main(["generate", "--followers", "60", "--seed", "1", "--anchors", "4", str(out)]) == 0
    s = load_scenario(out)
    assert s.anchor_ids.size == 4 and s.follower_ids.size == 56
    report = check_report(Setup.from_scenario(s))  # what cdcl check validates and reports
    assert sorted(report["anchors"]) == s.anchor_ids.tolist()
    assert report["without_clear_chain"] == []


def test_generate_without_anchors_is_unchanged() -> None:
    plain = generate(GenerateOptions(followers=40, seed=3))
    assert plain == generate(GenerateOptions(followers=40, seed=3, anchors=0))
    assert all(a["role"] in ("leader", "follower") for a in plain["agents"])


def test_anchors_make_a_deep_formation_shallower_and_track_better() -> None:
    """100 followers (5 hops deep), 10 anchors by farthest-first traversal: 2 hops, and the largest tracking
    error of a short noisy run (decentralized filter, seed 0, 8 s) is smaller."""
    options = GenerateOptions(followers=100, seed=0, travel_time=8.0)
    errors, depths = {}, {}
    for k in (0, 10):
        data = generate(dataclasses.replace(options, anchors=k))
        depths[k] = graph_depths(data)
        setup = Setup.from_scenario(parse_scenario(data))
        res = run_episode(setup, RunOptions(seed=0, duration=10.0))
        errors[k] = float(np.max(np.linalg.norm(res.r - res.r_ht, axis=-1)))
    assert depths[10]["in_neighbor"] < depths[0]["in_neighbor"]
    assert depths[10]["localization"] < depths[0]["localization"]
    assert errors[10] < errors[0]


# --- faults and the recording ---------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["stop", "freeze_sensor"])
def test_an_anchor_can_fail(mode: str) -> None:
    faults = {"failures": [{"agent": ANCHOR, "time_s": 2.0, "mode": mode}]}
    setup = Setup.from_scenario(parse_scenario(with_anchor(paper10(faults=faults, noise={"gps_std": 0.05}))))
    res = run_episode(setup, RunOptions(seed=0, duration=5.0))
    row = int(setup.formation.anchor_index[0])
    assert np.isfinite(res.r_hat).all()
    if mode == "stop":  # it halts where it failed
        after = res.t >= 2.5
        assert np.ptp(res.r[after, row], axis=0).max() < 0.05
    else:  # its GPS repeats its last fix: its own estimate is held there while it drives on (as a leader's is)
        e = np.linalg.norm(res.r_hat[:, row] - res.r[:, row], axis=-1)
        assert e[res.t > 4.0].max() > 10 * e[res.t < 2.0].max()


def test_the_recording_and_the_figures_draw_anchors_in_their_colour(tmp_path) -> None:
    from rerun.chunk import RrdReader

    from sim.core.colors import ANCHOR as ANCHOR_RGB
    from sim.core.colors import FOLLOWER, LEADER
    from sim.runs.episode import read_run, summarize, write_trajectory
    from sim.viz.figures import figure_paths
    from sim.viz.recording import record_episode

    assert len({ANCHOR_RGB, LEADER, FOLLOWER}) == 3
    setup = Setup.from_scenario(parse_scenario(with_anchor(paper10())))
    res = run_episode(setup, RunOptions(seed=0, duration=3.0))
    summary = summarize(setup, res)
    write_trajectory(tmp_path / "trajectory.npz", setup, res)
    record_episode(tmp_path / "run.rrd", setup, res, summary, progress=False)
    entities = {chunk.entity_path.lstrip("/") for chunk in RrdReader(tmp_path / "run.rrd").stream()}
    assert "world/agents/anchors" in entities
    run = read_run(tmp_path)
    assert run.roles.tolist().count("anchor") == 1 and run.roles[setup.formation.anchor_index[0]] == "anchor"
    fig = figure_paths(run)
    legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes if ax.get_legend() is not None)]
    assert "anchors (1)" in {t.get_text() for legend in legends for t in legend.get_texts()}
