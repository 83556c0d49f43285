"""Clear lines of sight in generated localization graphs (sim/scenario/generate.py, ``clear_sight_chains``).

With one measured neighbour per follower, a chain to the leaders hangs on single pairs; a third robot in
such a pair's line of sight blocks it for seconds and the follower, with everyone who measures it, dead-
reckons (on MuJoCo's lidar and on the point plant with ``[sensor] occlusion``: 95-191 m of estimation
error on the graph below before the rule). These tests check the geometry against brute force, the plan's
shrink factor against closed forms, and that the rule's chains are never blocked in a run.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from control.geometry import sight_clearance
from control.planning import make_plan
from sim.compose import Setup, localization_pairs
from sim.episode import RunOptions, run_episode
from sim.scenario import load_scenario
from sim.scenario.generate import GenerateOptions, generate, leading_triangle, plan_shrink, write_generated
from sim.viz.recording import measurement_mask
from tests.test_generate import agents_of, segment_distance


def test_sight_clearance_is_the_distance_to_the_nearest_third_point():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 40, (60, 2))
    i = rng.integers(0, 60, 200)
    j = (i + rng.integers(1, 60, 200)) % 60
    reach = 1.0
    got = sight_clearance(pts, i, j, reach)
    for p in range(200):
        d = min(segment_distance(pts[k], pts[i[p]], pts[j[p]]) for k in range(60) if k not in (i[p], j[p]))
        assert got[p] == (pytest.approx(d, abs=1e-12) if d < reach else np.inf)
    assert np.isfinite(got).any() and np.isinf(got).any()  # both cases occur
    assert sight_clearance(pts, [], [], reach).shape == (0,)


@pytest.mark.parametrize("scale, shrink", [(0.5, 2.0), (2.0, 1.0), (1.0, 1.0)])
def test_plan_shrink_of_a_pure_scaling_is_its_closed_form(scale, shrink):
    """The cubic plan scales the triangle about its centroid monotonically, Q(t) = (1 + (scale - 1) s(t)) I:
    the largest 1/σ_min over the plan is max(1, 1/scale)."""
    tri = leading_triangle(20.0)
    c = tri.mean(axis=0)
    plan = make_plan("cubic", tri, c + scale * (tri - c), 10.0)
    assert plan_shrink(plan) == pytest.approx(shrink, rel=1e-9)


@pytest.mark.parametrize("degrees", [90.0, 120.0])
def test_plan_shrink_of_a_cubic_turn_is_its_closed_form(degrees):
    """The cubic plan turns through Q(t) = (1 - s) I + s R(θ), whose σ_min is |1 - s + s e^{iθ}|, least at
    s = 1/2 (mid-plan): the largest 1/σ_min is 1/cos(θ/2), reached inside the plan, not at its ends."""
    tri = leading_triangle(20.0)
    c = tri.mean(axis=0)
    th = np.radians(degrees)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    plan = make_plan("cubic", tri, c + (tri - c) @ R.T, 10.0)
    assert plan_shrink(plan) == pytest.approx(1.0 / np.cos(th / 2), rel=1e-9)


def test_plan_shrink_of_paper10s_map_is_its_final_stretch():
    """paper10's constant-area plan ends at Q = R diag(S, 1/S), S = 1.25, and stretches no more on the way
    (measured: 1.2500 to 1e-5, the file's 4-decimal positions)."""
    data = generate(GenerateOptions(followers=10))
    _, pos = agents_of(data)
    plan = make_plan(data["leaders"]["trajectory"], pos[:3], np.array(data["leaders"]["final_positions"]), 12.0)
    assert plan_shrink(plan) == pytest.approx(1.25, abs=1e-4)


def test_check_sight_margin_and_a_collapsing_plan(tmp_path, capsys):
    """check's margin is (ε + 2δ) / λ_min (paper10: 1.5 m x 1.25); a plan through Q = 0 (a cubic half turn
    about the centroid) shows no pair clear instead of dividing by zero."""
    import json

    from sim.cli import main
    from tests.conftest import ROOT

    paper10 = ROOT / "scenarios" / "paper10.toml"
    assert main(["check", str(paper10), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["sight_margin_m"] == pytest.approx(1.875, rel=1e-5)
    data = tomllib.loads(paper10.read_text())
    start = np.array([a["position"] for a in data["agents"][:3]], dtype=float)
    data["leaders"]["trajectory"] = "cubic"
    data["leaders"]["final_positions"] = (2 * start.mean(axis=0) - start).tolist()
    import tomli_w

    path = tmp_path / "half_turn.toml"
    path.write_text(tomli_w.dumps(data))
    assert main(["check", str(path)]) == 0
    assert "the plan collapses the formation (lambda_min = 0), so none is shown clear" in capsys.readouterr().out
    assert main(["check", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["sight_margin_m"] is None and report["clear_pairs"] == 0
    assert report["without_clear_chain"] == [4, 5, 6, 7, 8, 9, 10]


def test_a_dense_layout_says_which_followers_have_no_clear_chain():
    data = generate(GenerateOptions(followers=60, spacing=2.2, seed=1, measure_nearest=1))
    assert "have no such chain" in data["description"]
    loose = generate(GenerateOptions(followers=60, spacing=3.0, seed=1, measure_nearest=1))
    assert "have no such chain" not in loose["description"]


OCCLUDED_30 = GenerateOptions(followers=30, measure_nearest=1, travel_time=60.0, seed=0)


def occluding_run(tmp_path, monkeypatch, with_rule: bool):
    if not with_rule:
        monkeypatch.setattr(
            "sim.scenario.generate.clear_sight_chains", lambda p, f, rows, s, both=False, sources=None: (rows, 0, f[:0])
        )
    path = tmp_path / f"g30_{with_rule}.toml"
    write_generated(path, OCCLUDED_30)
    path.write_text(path.read_text() + "\n[sensor]\nocclusion = true\n")
    setup = Setup.from_scenario(load_scenario(path))
    result = run_episode(setup, RunOptions(seed=1))
    return setup, result, tomllib.loads(path.read_text())


def test_chains_of_clear_sight_keep_one_measured_neighbour_per_follower_localised(tmp_path, monkeypatch):
    """With the rule the run is safe, and no pair of the clear chains is ever blocked (as the docstring's
    argument says while every agent stays within δ); without it, blocked single links let estimates run away
    (measured: 0.24-0.29 m against 95-191 m over seeds 0-2)."""
    setup, result, data = occluding_run(tmp_path, monkeypatch, with_rule=True)
    err = np.linalg.norm(result.r_hat - result.r, axis=-1).max()
    assert result.safety.safe and err < 0.4, err
    # the clear pairs by brute force over the reference layout, and their deliveries in the run
    ids, pos = agents_of(data)
    plan = make_plan(data["leaders"]["trajectory"], pos[:3], np.array(data["leaders"]["final_positions"]), 60.0)
    sight = (data["safety"]["epsilon"] + 2 * data["safety"]["delta"]) * plan_shrink(plan)
    pairs = localization_pairs(setup)
    clear = np.array([
        all(segment_distance(pos[k], pos[a], pos[b]) >= sight for k in range(len(ids)) if k not in (a, b))
        for a, b in pairs
    ])  # fmt: skip
    mask = measurement_mask(setup, result)
    taken = mask.any(axis=1)
    assert clear.sum() >= 30 and mask[taken][:, clear].all()
    assert not mask[taken][:, ~clear].all()  # other pairs are blocked at times: the run does occlude

    _, bad, _ = occluding_run(tmp_path, monkeypatch, with_rule=False)
    assert np.linalg.norm(bad.r_hat - bad.r, axis=-1).max() > 10.0 and not bad.safety.safe


def test_the_rule_only_adds_measurements_and_says_how_many(monkeypatch):
    data = generate(OCCLUDED_30)
    monkeypatch.setattr(
        "sim.scenario.generate.clear_sight_chains", lambda p, f, rows, s, both=False, sources=None: (rows, 0, f[:0])
    )
    plain = generate(OCCLUDED_30)
    pairs = [(a["id"], j) for a in data["agents"][3:] for j in a["measures"]]
    plain_pairs = [(a["id"], j) for a in plain["agents"][3:] for j in a["measures"]]
    assert set(plain_pairs) < set(pairs) and len(set(pairs)) == len(pairs)
    assert f"and {len(pairs) - len(plain_pairs)} that give a chain of clear lines of sight" in data["description"]


def brute_anchored(data, sight):
    """Ids with a chain of clear pairs (observer -> measured) to a leader, by brute force."""
    ids, pos = agents_of(data)
    where = {int(i): pos[k] for k, i in enumerate(ids)}

    def clear(i, j):
        return all(segment_distance(where[k], where[i], where[j]) >= sight for k in where if k not in (i, j))

    anchored = {a["id"] for a in data["agents"] if a["role"] == "leader"}
    while True:
        pending = [a for a in data["agents"][3:] if a["id"] not in anchored]
        new = {a["id"] for a in pending if any(j in anchored and clear(a["id"], j) for j in a["measures"])}
        if not new:
            return anchored
        anchored |= new


def test_check_names_the_followers_without_a_chain_of_clear_pairs(tmp_path, capsys):
    """The issue's hand-made graph (each follower measures its in-neighbour fewest hops from the leaders) has
    such followers; what generate writes has none; a file without localization pairs has no chain to cut."""
    import json

    import tomli_w

    from sim.cli import main

    data = generate(OCCLUDED_30)
    depth = {a["id"]: 0 for a in data["agents"][:3]}
    while len(depth) < len(data["agents"]):
        for a in data["agents"][3:]:
            if a["id"] not in depth and any(j in depth for j in a["in_neighbors"]):
                depth[a["id"]] = 1 + min(depth[j] for j in a["in_neighbors"] if j in depth)
    hand = json.loads(json.dumps(data))
    for a in hand["agents"][3:]:
        a["measures"] = [min(a["in_neighbors"], key=lambda j: depth.get(j, 1e9))]
    reports = {}
    for name, d in (("generated", data), ("hand", hand)):
        path = tmp_path / f"{name}.toml"
        path.write_text(tomli_w.dumps(d))
        assert main(["check", str(path), "--json"]) == 0
        reports[name] = json.loads(capsys.readouterr().out)
    sight = reports["hand"]["sight_margin_m"]
    ids = [a["id"] for a in hand["agents"][3:]]
    expected = sorted(set(ids) - brute_anchored(hand, sight))
    assert reports["hand"]["without_clear_chain"] == expected and len(expected) >= 5
    assert reports["generated"]["without_clear_chain"] == []
    assert reports["generated"]["clear_pairs"] < reports["generated"]["localization_pairs"]
    bare = json.loads(json.dumps(data))
    for a in bare["agents"][3:]:
        a.pop("measures")
    bare["estimator"]["kind"] = "truth"
    path = tmp_path / "bare.toml"
    path.write_text(tomli_w.dumps(bare))
    assert main(["check", str(path)]) == 0
    assert "lines of sight: no localization pairs" in capsys.readouterr().out


def test_check_counts_reverse_chains_for_the_joint_kinds(tmp_path, capsys):
    """paper10 with follower 4 measuring nobody: the joint filter still localises it through 7 -> 4 (its update
    corrects the target too), so check lists nobody; counted one way only, 4 would have no chain."""
    import json

    import tomli_w

    from control.graphs import chained_to_leaders
    from sim.cli import main
    from tests.conftest import ROOT

    data = tomllib.loads((ROOT / "scenarios" / "paper10.toml").read_text())
    assert data["estimator"]["kind"] == "joint"
    four = next(a for a in data["agents"] if a["id"] == 4)
    four.pop("measures")
    path = tmp_path / "reverse.toml"
    path.write_text(tomli_w.dumps(data))
    assert main(["check", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["clear_pairs"] == report["localization_pairs"] == 8 and report["without_clear_chain"] == []
    setup = Setup.from_scenario(load_scenario(path))
    pairs = localization_pairs(setup)
    one_way = chained_to_leaders(setup.formation.n_agents, np.arange(3), pairs[:, 0], pairs[:, 1])
    assert not one_way[list(setup.formation.ids).index(4)] and one_way.sum() == setup.formation.n_agents - 2
