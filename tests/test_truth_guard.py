"""Nothing true leaks into the loop: control and estimation read only what the sensors deliver.

Every plant the build makes is wrapped in a guard that lets its true state (``r``, ``v``, ``heading``,
``odometry``, ``physics``) be read only by the sensors (``sim/sensors/``), the plant itself
(``sim/plants/``), the build seam's ``make_sensors`` (which hands the physics to the lidar and encoders),
``make_film`` (which hands it to the cameras of a ``--render`` run, ``sim/plants/mujoco/camera.py``) and
``filter_context`` (which may read the robots' geometry, a model constant, and nothing else of the physics),
and the loop's two readers of the truth: ``_observe`` (the sensors' input and the logged arrays) and
``_survey`` (the start the initial estimate is drawn around). The physics is guarded the same way, so no
component can reach the truth through it either. Any other reader raises. Whole episodes of every plant and
estimator then run under it.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

import sim.compose.components as build
import sim.scenario.config as config
from sim.compose import RunOptions, Setup, resolve
from sim.episode import run_episode
from sim.scenario import load_scenario
from tests.conftest import PAPER10, ROOT, SCENARIOS

GUARDED = frozenset({"r", "v", "heading", "odometry", "physics"})
PHYSICS_CONSTANTS = frozenset({"geometry", "n_robots", "robot", "ids"})  # the model, not the state
ALLOWED_FOLDERS = (ROOT / "sim" / "sensors", ROOT / "sim" / "plants")
BUILD = ROOT / "sim" / "compose" / "components.py"
ALLOWED_FUNCTIONS = {
    (ROOT / "sim" / "episode.py", "_observe"),
    (ROOT / "sim" / "episode.py", "_survey"),
    (BUILD, "make_sensors"),
    (BUILD, "filter_context"),  # reads the robots' geometry for the unicycle filter (a model constant)
    (BUILD, "make_film"),  # hands the physics to the cameras (sim/plants/mujoco/camera.py), as to the lidar
}


class TruthLeak(AssertionError):
    pass


def _caller_allowed(frame) -> tuple[bool, Path]:
    path = Path(frame.f_code.co_filename).resolve()
    allowed = any(path.is_relative_to(folder) for folder in ALLOWED_FOLDERS) or (
        (path, frame.f_code.co_name) in ALLOWED_FUNCTIONS
    )
    return allowed, path


def _leak(frame, path: Path, what: str) -> TruthLeak:
    where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    return TruthLeak(f"{where}:{frame.f_lineno} ({frame.f_code.co_name}) read the plant's true {what}")


class PhysicsGuard:
    """The plant's physics: its state only for the sensors and the plant; its model constants for anyone."""

    def __init__(self, physics, reads: list) -> None:
        object.__setattr__(self, "_physics", physics)
        object.__setattr__(self, "_reads", reads)

    @property
    def __class__(self):  # noqa: D105
        return type(object.__getattribute__(self, "_physics"))

    def __getattr__(self, name: str):
        if name not in PHYSICS_CONSTANTS:
            frame = sys._getframe(1)
            path = Path(frame.f_code.co_filename).resolve()
            if not any(path.is_relative_to(folder) for folder in ALLOWED_FOLDERS):
                raise _leak(frame, path, f"physics.{name}")
            object.__getattribute__(self, "_reads").append((path.name, frame.f_code.co_name, f"physics.{name}"))
        return getattr(object.__getattribute__(self, "_physics"), name)


class TruthGuard:
    """A plant whose true state only the allowed readers may see (``isinstance`` sees the wrapped class)."""

    def __init__(self, plant) -> None:
        object.__setattr__(self, "_plant", plant)
        object.__setattr__(self, "reads", [])

    @property
    def __class__(self):  # noqa: D105  (isinstance(guard, MujocoPlant) holds, as for the plant itself)
        return type(object.__getattribute__(self, "_plant"))

    def __getattr__(self, name: str):
        value = getattr(object.__getattribute__(self, "_plant"), name)
        if name in GUARDED:
            frame = sys._getframe(1)
            allowed, path = _caller_allowed(frame)
            if not allowed:
                raise _leak(frame, path, name)
            self.reads.append((path.name, frame.f_code.co_name, name))
            if name == "physics":
                return PhysicsGuard(value, self.reads)
        return value


@pytest.fixture
def guarded(monkeypatch):
    """Every plant built from now on is guarded; the guards are collected for inspection."""
    guards = []
    real = build.make_plant

    def make_guarded_plant(*args, **kwargs):
        guard = TruthGuard(real(*args, **kwargs))
        guards.append(guard)
        return guard

    monkeypatch.setattr(build, "make_plant", make_guarded_plant)
    return guards


def _with(scenario, **sections):
    return dataclasses.replace(
        scenario, **{k: dataclasses.replace(getattr(scenario, k), **v) for k, v in sections.items()}
    )


@pytest.mark.parametrize("estimator", ["joint", "decentralized", "naive", "truth"])
def test_point_plant_episodes_read_the_truth_only_through_sensors(guarded, estimator):
    setup = Setup.from_scenario(_with(load_scenario(PAPER10), noise={"gps_std": 0.2}))
    result = run_episode(setup, RunOptions(seed=1, estimator=estimator, duration=3.0))
    assert np.isfinite(result.r_hat).all() and len(guarded) == 1
    readers = {(f, fn) for f, fn, _ in guarded[0].reads}
    assert ("episode.py", "_observe") in readers and ("episode.py", "_survey") in readers


@pytest.mark.parametrize("motion_model", ["double_integrator", "unicycle"])
def test_mujoco_episodes_read_the_truth_only_through_sensors(guarded, motion_model):
    scenario = _with(load_scenario(SCENARIOS / "paper10_mujoco.toml"), estimator={"motion_model": motion_model})
    result = run_episode(Setup.from_scenario(scenario), RunOptions(seed=2, duration=2.0))
    assert np.isfinite(result.r_hat).all()
    readers = {(f, fn, what) for f, fn, what in guarded[0].reads}
    assert ("components.py", "make_sensors", "physics") in readers  # the lidar and encoders get the physics
    assert any(f == "lidar.py" and what.startswith("physics.") for f, _, what in readers)  # and read it


def test_a_rendering_episode_hands_the_physics_to_the_cameras_only(guarded):
    """``--render``: the build hands the physics to the cameras, which copy its state; the loop stays clean."""
    from sim.compose import RenderOptions

    setup = Setup.from_scenario(load_scenario(SCENARIOS / "paper10_mujoco.toml"))
    result = run_episode(setup, RunOptions(seed=2, duration=0.4, render=RenderOptions(width=64, height=48)))
    assert result.frames is not None and len(result.frames.t) == 3
    readers = {(f, fn, what) for f, fn, what in guarded[0].reads}
    assert ("components.py", "make_film", "physics") in readers
    assert any(f == "camera.py" and what.startswith("physics.") for f, _, what in readers)


def test_the_guard_catches_the_leak_it_exists_for(guarded):
    """The old loop's leader law read ``plant.r[L]`` inside ``run_episode``: the guard refuses exactly that."""
    setup = Setup.from_scenario(load_scenario(PAPER10))
    parts = build.make_components(resolve(setup, RunOptions(seed=0)), setup.formation.reference, np.zeros((10, 2)),
                                  np.random.default_rng(0), np.random.default_rng(1))  # fmt: skip
    plant = parts.plant
    source = "def run_episode(plant):\n    return plant.r[[0, 1, 2]]\n"
    leak = compile(source, str(ROOT / "sim" / "episode.py"), "exec")
    in_estimator = compile("def update(plant):\n    return plant.v\n", str(ROOT / "estimator" / "leak.py"), "exec")
    for code, name in ((leak, "run_episode"), (in_estimator, "update")):
        namespace: dict = {}
        exec(code, namespace)
        with pytest.raises(TruthLeak, match=r"read the plant's true [rv]"):
            namespace[name](plant)
    with pytest.raises(TruthLeak):
        _ = plant.heading  # this test module is no sensor either


def test_the_physics_is_guarded_too(guarded):
    """A component handed the physics (say, by build.py) could read the truth through it: the guard refuses."""
    scenario = load_scenario(SCENARIOS / "paper10_mujoco.toml")
    setup = Setup.from_scenario(scenario)
    parts = build.make_components(resolve(setup, RunOptions(seed=0)), setup.formation.reference, np.zeros((10, 2)),
                                  np.random.default_rng(0), np.random.default_rng(1))  # fmt: skip
    physics = parts.sensors.relative.physics  # the lidar holds the (guarded) physics
    assert physics.geometry.lookahead > 0  # a model constant: anyone may read it
    source = "def update(physics):\n    return physics.headings()\n"
    in_estimator = compile(source, str(ROOT / "estimator" / "leak.py"), "exec")
    namespace: dict = {}
    exec(in_estimator, namespace)
    with pytest.raises(TruthLeak, match=r"read the plant's true physics.headings"):
        namespace["update"](physics)
    with pytest.raises(TruthLeak, match="odometry"):
        _ = parts.plant.odometry


def test_gps_noise_reaches_the_leaders_and_no_velocity_is_exact():
    """Leaders act on their estimates: noisier fixes move their true paths; every velocity is estimated."""
    base = load_scenario(PAPER10)
    runs = {}
    for gps_std in (0.0, 0.5):
        setup = Setup.from_scenario(_with(base, noise={"gps_std": gps_std}))
        runs[gps_std] = run_episode(setup, RunOptions(seed=4, duration=5.0))
    L = Setup.from_scenario(base).formation.leader_index
    exact, noisy = runs[0.0], runs[0.5]
    np.testing.assert_array_equal(exact.r[0], noisy.r[0])  # the same start
    assert np.abs(noisy.r[:, L] - exact.r[:, L]).max() > 0.05  # the fixes' noise moved the leaders
    for result in runs.values():
        velocity_error = np.linalg.norm(result.v_hat - result.v, axis=-1)  # (K, N)
        assert np.all(velocity_error > 0), "a velocity in the loop was exact"
    # with exact fixes the leaders' positions are the fixes and their velocities one disturbance late
    # (estimator/leaders.py): the error is ΔT η per axis, so its norm has rms sqrt(2) ΔT σ_a = 0.0707 m/s;
    # 147 samples (3 leaders x 49 steps) put the sample rms within ±20% of it (measured: 0.069)
    v_error = np.linalg.norm(exact.v_hat[2:, L] - exact.v[2:, L], axis=-1)
    np.testing.assert_array_equal(exact.r_hat[:, L], exact.r[:, L])
    assert np.sqrt(np.mean(v_error**2)) == pytest.approx(np.sqrt(2) * 0.1 * 0.5, rel=0.2)


@pytest.mark.parametrize(
    "estimator, faults",
    [
        ("joint", {"dropout_probability": 0.2, "latency_s": (0.0, 0.3),
                   "gps_outages": (config.GpsOutage(agent=2, start_s=1.0, end_s=2.0),)}),
        ("joint", {"failures": (config.Failure(agent=5, time_s=1.0, mode="stop"),), "reconfigure": True}),
        ("decentralized", {"broadcast_loss_probability": 0.3, "broadcast_delay_s": 0.2, "communication_range_m": 15.0}),
    ],
)  # fmt: skip
def test_faulty_episodes_read_the_truth_only_through_sensors(guarded, estimator, faults):
    """The fault channel, the replay, the detector and the reconfiguration add no reader of the true state
    (the channel sees true positions only inside the sensor suite, for the broadcast range)."""
    scenario = load_scenario(PAPER10)
    scenario = dataclasses.replace(
        scenario, estimator=dataclasses.replace(scenario.estimator, kind=estimator),
        faults=dataclasses.replace(scenario.faults, **faults),
    )  # fmt: skip
    result = run_episode(Setup.from_scenario(scenario), RunOptions(seed=1, duration=3.0))
    assert np.isfinite(result.r_hat).all() and len(guarded) == 1 and result.faults
    # the guard raises TruthLeak at any read outside the sensors, the plant and the loop's _observe/_survey
    readers = {(f, fn) for f, fn, _ in guarded[0].reads}
    assert ("episode.py", "_observe") in readers
