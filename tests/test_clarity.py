"""What a new user reads (issue 29, item 6): every output says what it is, every refusal comes before the work.

In process through :func:`sim.cli.main`, on the point plant (or refused before a MuJoCo scene is built, which
is checked by replacing the plant builder with one that fails): ``tstar`` names its mode and a resumed journal,
``--runs 1`` means runs of noise, an unsafe verdict lists only the failed conditions, ``render --plant point``
is refused, ``check`` words its certificate as bounds, ``check`` and ``run`` warn of a plan faster than the
robots, and ``--render-rate`` is refused before the build.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

import sim.api as api
import sim.compose.components as components
from sim.cli import main
from sim.compose import Setup, resolve
from sim.compose.speed import peak_speed, speed_warning
from sim.plants.mujoco.limits import top_speed
from sim.scenario import load_scenario
from tests.conftest import PAPER10, SCENARIOS

MUJOCO10 = SCENARIOS / "paper10_mujoco.toml"
NOISE_FREE = "noise-free with the true state on the point plant, 1 run per candidate"


def with_text(tmp_path: Path, base: Path, old: str, new: str) -> Path:
    text = base.read_text(encoding="utf-8")
    assert text.count(old) == 1, old
    path = tmp_path / base.name
    path.write_text(text.replace(old, new), encoding="utf-8")
    return path


class Built(Exception):
    """Raised by the stand-in plant builder: the command got as far as building the plant."""


@pytest.fixture
def no_build(monkeypatch):
    """Any plant build (MuJoCo's takes tens of seconds on a large formation) fails the test."""

    def refuse(*args, **kwargs):
        raise Built("the plant was built")

    monkeypatch.setattr(components, "make_plant", refuse)


# ------------------------------------------------------------------------------------------------------------
# (a), (b) tstar says what it simulates; runs asked for are runs of noise


def test_tstar_names_its_mode_before_the_first_run_and_announces_a_resume(tmp_path, capsys):
    args = ["tstar", str(PAPER10), "--tol", "2", "--workers", "1", "--no-progress", "--out", str(tmp_path)]
    assert main(args) == 0
    first = capsys.readouterr()
    assert first.err == f"paper10: searching T* from T = 12 s, {NOISE_FREE}\n"
    assert first.out.startswith("paper10: T* = ") and f"({NOISE_FREE}; tolerance 2 s, " in first.out
    assert "resumed" not in first.out
    candidates = len(json.loads((tmp_path / "tstar.json").read_text())["history"])

    assert main(args) == 0  # the same search again: everything comes from the journal
    again = capsys.readouterr()
    (journal,) = tmp_path.glob("runs-*.jsonl")
    assert again.err == (
        f"paper10: searching T* from T = 12 s, {NOISE_FREE}; resuming {journal}: {candidates} finished run(s) "
        "are not redone\n"
    )
    assert again.out.rstrip().endswith(f", {candidates} run(s) resumed from the journal)")
    assert json.loads((tmp_path / "tstar.json").read_text())["mode"] == NOISE_FREE


def test_tstar_with_runs_1_runs_the_scenarios_filter_with_noise(capsys):
    assert main(["tstar", str(PAPER10), "--runs", "1", "--tol", "4", "--workers", "1", "--no-progress", "--json"]) == 0
    captured = capsys.readouterr()
    record = json.loads(captured.out)
    assert (record["noise"], record["estimator"], record["runs_per_candidate"]) == ("on", "joint", 1)
    assert record["mode"] == "joint estimator with noise on the point plant, 1 run per candidate"
    assert captured.err == f"paper10: searching T* from T = 12 s, {record['mode']}\n"


@pytest.mark.parametrize(
    ("runs", "estimator", "noise", "expected"),
    [
        (None, None, None, (False, "truth")),  # nothing asked for: the paper's noise-free search
        (1, None, None, (True, None)),  # runs asked for, even one: the scenario's filter, with noise
        (20, None, None, (True, None)),
        (None, "ci", None, (True, "ci")),
        (1, None, False, (False, "truth")),  # --noise off wins
        (None, "truth", None, (False, "truth")),
    ],
)
def test_tstar_options_follow_the_readme(runs, estimator, noise, expected):
    options = api.tstar_options(runs, estimator, noise, seed=0, plant=None, travel_time=None, feedforward=False)
    assert (options.noise, options.estimator) == expected


# ------------------------------------------------------------------------------------------------------------
# (c) the verdict names the failed conditions, not the aggregate "all"


def test_an_unsafe_verdict_lists_only_the_conditions_that_failed(tmp_path, capsys):
    out = tmp_path / "out"
    args = ["run", str(PAPER10), "--travel-time", "3", "--no-rrd", "--no-figures", "--out", str(out)]
    assert main(args) == 0
    first = capsys.readouterr().out.splitlines()[0]
    safe = json.loads((out / "summary.json").read_text())["safe"]
    failed = [k for k in ("collision", "boundedness", "containment") if not safe[k]]
    assert failed and not safe["all"]
    assert first == f"paper10: T = 3 s, point plant, joint estimator, noise on: UNSAFE ({', '.join(failed)})"


# ------------------------------------------------------------------------------------------------------------
# (d) render refuses a plant it cannot render


def test_render_refuses_the_point_plant_in_one_line_before_any_work(tmp_path, capsys, monkeypatch, no_build):
    import sim.studies.still as still

    monkeypatch.setattr(still, "render_still", lambda *a, **k: pytest.fail("render_still was called"))
    out = tmp_path / "still.png"
    assert main(["render", str(MUJOCO10), str(out), "--plant", "point"]) == 2
    captured = capsys.readouterr()
    assert captured.err == (
        "error: cdcl render: --plant point: a still is rendered from the MuJoCo scene, so it always runs on the "
        "MuJoCo plant; drop --plant (or pass --plant mujoco)\n"
    )
    assert captured.out == "" and not out.exists() and list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------------------
# (e) check words the certificate as the bound it is


def test_check_words_the_certificate_as_bounds(tmp_path, capsys):
    assert main(["check", str(PAPER10)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[3] == (
        "  a-priori certificate (bounds from the plan, not measured), provided every agent stays within delta = 0.5 m "
        "of its desired position:"
    )
    assert lines[4] == (
        "    collision holds: every pair is guaranteed to stay at least 1.580 m apart "
        "(a bound; needs > 2 epsilon = 1 m)"
    )
    assert lines[5].startswith(
        "    containment holds: every follower is guaranteed to stay at least 0.872 m inside the actual leading "
        "triangle (a bound; needs > 0; tightest: follower 8"
    )
    wide = with_text(tmp_path, PAPER10, "delta = 0.5 ", "delta = 2.0 ")  # a bound that shows nothing
    assert main(["check", str(wide)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[4] == (
        "    collision not shown: the bound, -1.420 m apart for every pair, falls short (needs > 2 epsilon = 1 m)"
    )
    assert lines[5].startswith("    containment not shown: the bound, -2.230 m inside the actual leading triangle "
                               "for every follower, falls short (needs > 0; tightest:")  # fmt: skip


# ------------------------------------------------------------------------------------------------------------
# (f) a plan faster than the robots is warned of, in one line on stderr


def test_the_diffdrive_top_speed_comes_from_its_model():
    assert top_speed("diffdrive") == pytest.approx(2.0)  # 20 rad/s wheel speed limit, 0.1 m wheel radius
    assert top_speed("omni") is None  # a force-driven base: no speed limit a plan meets


def test_check_warns_of_a_plan_faster_than_the_robots(tmp_path, capsys):
    fast = with_text(tmp_path, MUJOCO10, "travel_time = 30.0 ", "travel_time = 12.0 ")
    assert main(["check", str(fast)]) == 0
    captured = capsys.readouterr()
    assert captured.err == (
        "warning: paper10_mujoco.toml: time.travel_time: at a travel time of 12 s the leaders' plan peaks at 3.96 m/s, "
        "over the diffdrive robot's top speed of 2 m/s (its wheels saturate and tracking falls behind); a travel time "
        "of at least 23.75 s keeps within it\n"
    )
    assert captured.out.startswith("paper10_mujoco: 10 agents")
    assert main(["check", str(MUJOCO10), "--json"]) == 0  # 30 s: within the top speed
    assert capsys.readouterr().err == ""


def test_the_suggested_travel_time_is_within_the_top_speed():
    run = resolve(Setup.from_scenario(load_scenario(MUJOCO10)))
    slowest = run.setup.plan_for(23.75)  # the travel time the warning above names
    assert peak_speed(slowest) <= 2.0 < peak_speed(run.setup.plan_for(23.7))
    assert speed_warning(run) is None  # the file's 30 s


def test_no_speed_warning_on_the_point_plant(tmp_path, capsys, no_build):
    fast = with_text(tmp_path, PAPER10, "travel_time = 12.0 ", "travel_time = 3.0 ")
    assert main(["check", str(fast)]) == 0
    assert capsys.readouterr().err == ""  # the paper's double integrator has no top speed


def test_run_warns_before_it_starts(tmp_path, capsys, no_build):
    out = tmp_path / "out"
    with pytest.raises(Built):
        main(["run", str(MUJOCO10), "--travel-time", "12", "--no-rrd", "--no-figures", "--out", str(out)])
    assert capsys.readouterr().err == (
        "warning: --travel-time: at a travel time of 12 s the leaders' plan peaks at 3.96 m/s, over the diffdrive "
        "robot's top speed of 2 m/s (its wheels saturate and tracking falls behind); a travel time of at least "
        "23.75 s keeps within it\n"
    )
    assert not out.exists()


# ------------------------------------------------------------------------------------------------------------
# (g) the render flags are refused before the MuJoCo scene is built


@pytest.mark.parametrize(
    ("scenario", "flags", "message"),
    [
        (MUJOCO10, ["--render-rate", "1e9"],
         "--render-rate: expected a rate in (0, 10] Hz (at most a frame per step), got 1e+09"),
        (MUJOCO10, ["--render-follow", "99"],
         "--render-follow: expected an agent id of the scenario (1, 2, 3, 4, 5, 6, 7, 8, 9, 10), got 99"),
        (PAPER10, [], "paper10.toml: --render needs the MuJoCo plant (--plant mujoco), not 'point'"),
    ],
)  # fmt: skip
def test_render_flags_are_refused_before_the_build(tmp_path, capsys, no_build, scenario, flags, message):
    out = tmp_path / "out"
    start = time.perf_counter()
    assert main(["run", str(scenario), "--render", *flags, "--no-figures", "--out", str(out)]) == 2
    assert time.perf_counter() - start < 5.0  # the plan is solved, the scene is not built
    captured = capsys.readouterr()
    assert captured.err == f"error: {message}\n" and captured.out == ""
    assert not out.exists()
