"""The safe defaults of ``cdcl generate`` (issue 28, part 3): the predicted lag, the anchor ladder, the rule.

- ``predicted_lag`` against ``run_episode`` itself (noise off, the truth estimator): the same worst deviation
  on paper10 and on a generated formation with anchors;
- ``anchor_ladder`` against ``choose_anchors`` and ``delaunay_hops``, a second computation of its depths;
- the rule's choice is the fewest anchors and the shortest travel time whose prediction fits (one fewer level
  of anchors, or a travel time one bisection tolerance shorter, does not);
- a request that cannot be made safe is refused in one line, exit 2, nothing written; ``--force`` writes it;
- end to end (slow): ``cdcl generate --followers 100 --seed S`` then ``cdcl run`` is safe in 5 of 5 seeds.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from sim.compose import RunOptions, Setup
from sim.episode import run_episode
from sim.scenario import load_scenario, parse_scenario
from sim.scenario.generate import (
    GenerateOptions,
    anchor_ladder,
    choose_anchors,
    delaunay_hops,
    generate,
    layout_points,
)
from sim.studies import defaults
from sim.studies.defaults import NOISE_SHARE, T_RTOL, choose
from sim.studies.lag import predicted_lag

ROOT = Path(__file__).resolve().parents[1]


def _setup(options: GenerateOptions) -> Setup:
    return Setup.from_scenario(parse_scenario(generate(options), "<test>"))


@pytest.mark.parametrize("which", ["paper10", "anchors"])
def test_the_predicted_lag_is_the_noise_free_runs_worst_deviation(which):
    if which == "paper10":
        setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10.toml"))
    else:  # anchors follow the leaders' law on their own r_HT; a travel time other than the file's
        setup = _setup(GenerateOptions(followers=40, anchors=5, seed=2, travel_time=17.0))
    for T in (None, 9.0):
        lag = predicted_lag(setup, T)
        run = run_episode(setup, RunOptions(noise=False, estimator="truth", travel_time=T))
        deviation = np.linalg.norm(run.r - run.r_ht, axis=-1)
        k, row = np.unravel_index(np.argmax(deviation), deviation.shape)
        # the same arithmetic in the same order: measured agreement 0.0 (1e-12 leaves rounding room)
        assert abs(lag.max_m - deviation.max()) <= 1e-12 * deviation.max()
        assert lag.agent == setup.formation.ids[row] and lag.time_s == pytest.approx(run.t[k])
        assert lag.travel_time == pytest.approx(run.t[-1] - setup.scenario.time.settle_time, abs=0.1)


def test_a_longer_travel_time_lags_less():
    setup = _setup(GenerateOptions(followers=30, seed=1, travel_time=20.0))
    lags = [predicted_lag(setup, T).max_m for T in (10.0, 20.0, 40.0, 80.0)]
    assert all(b < a for a, b in zip(lags, lags[1:], strict=False))  # the rule's bisection rests on it


def test_the_anchor_ladder_is_choose_anchors_with_its_depths():
    options = GenerateOptions(followers=150, seed=3)
    points, rows_f = layout_points(options)
    order, depth = anchor_ladder(points, rows_f, limit=rows_f.size - 1, until_depth=1)
    assert depth[-1] <= 1 < depth[-2] and np.all(np.diff(depth) <= 0)
    for k in (0, 1, 4, 17, order.size):
        assert np.array_equal(order[:k], choose_anchors(points, rows_f, k))
        sources = np.concatenate([np.arange(3), order[:k]])
        assert depth[k] == delaunay_hops(points, sources)[rows_f].max()  # a second computation
    short, short_depth = anchor_ladder(points, rows_f, limit=5)
    assert np.array_equal(short, order[:5]) and np.array_equal(short_depth, depth[:6])


def _margin(options: GenerateOptions) -> float:
    floor = defaults.predicted_floor(_setup(options))
    return defaults.NOISE_FACTOR * floor["combined_worst_3sigma_m"]


@pytest.mark.parametrize("followers, delta", [(60, None), (100, 1.0)])
def test_the_rule_takes_the_fewest_anchors_and_the_shortest_time_that_fit(followers, delta):
    # 60 followers: one hop from an anchor everywhere; 100 with delta = 1 m: a depth between none and one hop
    request = GenerateOptions(followers=followers, seed=0, delta=delta)
    lines: list[str] = []
    choice = choose(request, notify=lines.append)
    o = choice.options
    delta = delta or 0.5  # the template's
    assert choice.chose == ("anchors", "travel_time") and o.anchors > 0 and lines
    # the prediction of the file written, recomputed here, fits
    margin = _margin(o)
    lag = predicted_lag(_setup(o)).max_m
    assert margin == pytest.approx(choice.margin_m, rel=1e-6) and lag == pytest.approx(choice.lag_m, rel=1e-9)
    assert margin <= NOISE_SHARE * delta and margin + lag <= delta
    # the next shallower depth of the traversal (fewer anchors) does not fit
    points, rows_f = layout_points(request)
    _, depth = anchor_ladder(points, rows_f, limit=rows_f.size - 1, until_depth=1)
    d = depth[o.anchors]
    assert depth[o.anchors - 1] > d  # o.anchors is the first count at its depth
    deeper = min(x for x in depth.tolist() if x > d)
    fewer = int(np.argmax(depth <= deeper))
    assert not _margin(dataclasses.replace(o, anchors=fewer)) <= NOISE_SHARE * delta
    # a travel time shorter by the bisection's tolerance (and the rounding) lags over the budget
    shorter = o.travel_time * (1.0 - T_RTOL) - 0.1
    assert predicted_lag(_setup(o), shorter).max_m + choice.margin_m > delta


def test_a_small_formation_needs_no_anchors_and_a_given_choice_is_kept():
    choice = choose(GenerateOptions(followers=10, seed=0))
    assert choice.options.anchors == 0 and choice.options.travel_time > 0
    given = choose(GenerateOptions(followers=10, seed=0, anchors=2, travel_time=30.0))
    assert given.chose == () and (given.options.anchors, given.options.travel_time) == (2, 30.0)


def test_the_mujoco_plant_keeps_the_template_rule():
    choice = choose(GenerateOptions(followers=10, plant="mujoco"))
    assert choice.options.anchors == 0 and math.isnan(choice.margin_m) and "not applied" in choice.summary()
    assert choice.options.travel_time == generate(GenerateOptions(followers=10, plant="mujoco"))["time"]["travel_time"]


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--delta", "0.05"], "no anchor count keeps the predicted noise margin within 0.7 delta = 0.035 m"),
        (["--anchors", "0", "--travel-time", "5"], "predicted unsafe: noise-free lag"),
        (["--anchors", "0"], "no travel time up to"),
    ],
)
def test_an_unsafe_request_is_refused_in_one_line_and_forced(tmp_path, capsys, flags, needle):
    out = tmp_path / "g.toml"
    n = "60" if flags[0] == "--anchors" and len(flags) == 2 else "20"
    assert main(["generate", str(out), "--followers", n, *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and needle in err and "--force" in err and not out.exists()
    assert main(["generate", str(out), "--followers", n, *flags, "--force"]) == 0
    captured = capsys.readouterr()
    assert "written anyway (--force)" in captured.err and out.exists()
    assert "# safe defaults" in out.read_text().splitlines()[3]


def test_the_cli_writes_the_rules_choice_in_the_header(tmp_path):
    out = tmp_path / "g.toml"
    done = subprocess.run([sys.executable, "-m", "sim.cli", "generate", str(out), "--followers", "30"], cwd=ROOT,
                          capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 0, done.stderr
    data = tomllib.loads(out.read_text())
    choice = choose(GenerateOptions(followers=30))
    assert data == generate(choice.options) and choice.summary() in out.read_text()
    assert "safe defaults" in done.stdout and done.stderr == ""  # progress lines only on a terminal


@pytest.mark.slow
def test_default_formations_of_100_followers_run_safe_in_5_of_5_seeds(tmp_path):
    # issue 28's bar is 4 of 5 at N = 100 and 1,000 (bench/bench_safe_defaults.py measures both: 5 of 5, worst
    # deviation 0.36-0.40 m at 100 followers); here the 100-follower half, 20 s of runs
    worst = []
    for seed in range(5):
        path = tmp_path / f"g{seed}.toml"
        assert main(["generate", str(path), "--followers", "100", "--seed", str(seed)]) == 0
        run = tmp_path / f"run{seed}"
        assert main(["run", str(path), "--json", "--no-rrd", "--no-figures", "--out", str(run)]) == 0
        summary = json.loads((run / "summary.json").read_text())
        assert summary["safe"]["all"], (seed, summary["first_violation"])
        worst.append(summary["max_tracking_error_m"])
    assert max(worst) < 0.5


def test_the_rule_parses_without_the_loop_rule_and_the_floor_finds_an_unstable_loop():
    # the rule's evaluations skip the schema's dense eigenvalues (parse_scenario(loop_check=False)); the floor
    # then reports the unstable loop (no steady spread), which the rule counts as an unbounded margin
    data = tomllib.loads((ROOT / "scenarios" / "paper10.toml").read_text(encoding="utf-8"))
    data["gains"] = {**data["gains"], "g2": 60.0}
    with pytest.raises(Exception, match="spectral radius"):
        parse_scenario(data, "unstable.toml")
    setup = Setup.from_scenario(parse_scenario(data, "unstable.toml", loop_check=False))
    assert defaults.predicted_floor(setup)["combined_worst_3sigma_m"] is None


def test_above_the_rules_size_the_choices_must_be_given(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(defaults, "RULE_MAX_FOLLOWERS", 50)
    out = tmp_path / "g.toml"
    assert main(["generate", str(out), "--followers", "60", "--anchors", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("error: --followers 60: the safe-defaults rule runs up to 50 followers (its predictions take "
                   "minutes at 10,000); give --anchors and --travel-time") and not out.exists()  # fmt: skip
    assert main(["generate", str(out), "--followers", "60", "--anchors", "3", "--travel-time", "40"]) == 0
    assert "safe defaults not applied (above 50 followers): 3 anchors, travel time 40 s" in out.read_text()


def test_check_reports_the_lag_the_margin_and_the_hop_depths(tmp_path, capsys):
    path = tmp_path / "g.toml"
    assert main(["generate", str(path), "--followers", "60", "--seed", "1"]) == 0
    header = path.read_text().splitlines()[3]
    capsys.readouterr()
    assert main(["check", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    setup = Setup.from_scenario(load_scenario(path))
    assert report["predicted_lag"]["max_m"] == predicted_lag(setup).max_m
    # what generate predicted and wrote in the header is what check predicts of the file
    assert f"= {report['predicted_lag_plus_margin_m']:.3f} m <= delta" in header
    # the depths as generate counts them from the TOML data (sim.scenario.generate.graph_depths)
    from sim.scenario.generate import graph_depths

    assert report["hop_depth"] == graph_depths(tomllib.loads(path.read_text()))
