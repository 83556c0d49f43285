"""The truth guard by behaviour: replay an episode's sensor outputs into a world whose true state is different.

The first run records everything the sensors deliver (GPS fixes, relative measurements or detections,
compass readings, wheel encoders, and which broadcasts the ``[faults]`` channel delivered). The second run
makes the same estimator, control laws and communication afresh, but its plant's true state is another one
(the surveyed start, then a far-off random walk that no sensor is asked about) and its sensors hand back the
recording. If estimation or control read anything but sensor outputs (the true state the loop logs, the
plant's physics), the replayed estimates or commands differ; they must be bit-identical.

``tests/test_truth_guard.py`` guards *who* may read the plant; this one catches a leak it cannot see, such as
the loop passing its logged true arrays to a control law (``law(formation, LocalView.current(f, r[k], v[k]))``).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

import sim.episode as episode
from sim.compose import RunOptions, Setup
from sim.compose.components import make_control_links
from sim.scenario import load_scenario
from tests.conftest import PAPER10, SCENARIOS


class Recorder:
    """A sensor suite that keeps what it delivered (and the broadcasts its channel let through)."""

    def __init__(self, inner) -> None:
        self.inner, self.scan_rays = inner, inner.scan_rays
        self.faults = getattr(inner, "faults", None)
        self.measured, self.odometer, self.links = [], [], []

    def measure(self, k, r, v):
        out = self.inner.measure(k, r, v)
        self.measured.append(copy.deepcopy(out))
        self.links.append(None if self.faults is None else copy.deepcopy(self.faults.links))
        return out

    def odometry(self):
        out = self.inner.odometry()
        self.odometer.append(copy.deepcopy(out))
        return out

    def world_hits(self):
        return self.inner.world_hits()

    def stats(self):
        return self.inner.stats()


class ReplayChannel:
    """What the control links read of the channel, restored from the recording at every step."""

    def __init__(self, channel) -> None:
        self.casting, self.cast_delay_steps, self.links = channel.casting, channel.cast_delay_steps, None

    def stats(self):
        return {}


class Replayer:
    """Sensors that ignore the world and hand back a recording."""

    def __init__(self, recorder: Recorder) -> None:
        self.rec, self.scan_rays = recorder, 0
        self.faults = None if recorder.faults is None else ReplayChannel(recorder.faults)
        self._odometry = iter(recorder.odometer)

    def measure(self, k, r, v):
        if self.faults is not None:
            self.faults.links = copy.deepcopy(self.rec.links[k])
        return self.rec.measured[k]

    def odometry(self):
        return next(self._odometry)

    def world_hits(self):
        raise AssertionError("the replay records no lidar hits")

    def stats(self):
        return {}


class ElsewherePlant:
    """A plant whose true state is the surveyed start, then a random walk tens of metres away: the replayed
    sensors never look at it, so estimation and control must not either."""

    def __init__(self, inner, rng) -> None:
        self._r, self._v = np.array(inner.r, dtype=float), np.array(inner.v, dtype=float)
        heading = inner.heading
        self._heading = None if heading is None else np.array(heading, dtype=float)
        self._rng, self.commands = rng, []
        self.physics = None

    @property
    def r(self):
        return self._r.copy()

    @property
    def v(self):
        return self._v.copy()

    @property
    def heading(self):
        return None if self._heading is None else self._heading.copy()

    def step(self, u, heading=None):
        self.commands.append(np.array(u))
        self._r = self._r + 30.0 + self._rng.normal(size=self._r.shape)
        self._v = self._rng.normal(size=self._v.shape)
        if self._heading is not None:
            self._heading = self._rng.uniform(-np.pi, np.pi, self._heading.shape)

    def stats(self):
        return {}


def _record_and_replay(monkeypatch, setup, options):
    real = episode.make_components
    recorders = []

    def recording(run, *args):
        parts = real(run, *args)
        recorders.append(Recorder(parts.sensors))
        return dataclasses.replace(parts, sensors=recorders[-1])

    monkeypatch.setattr(episode, "make_components", recording)
    first = episode.run_episode(setup, options)

    def replaying(run, *args):
        parts = real(run, *args)
        sensors = Replayer(recorders[0])
        return dataclasses.replace(
            parts, plant=ElsewherePlant(parts.plant, np.random.default_rng(99)), sensors=sensors,
            control_links=make_control_links(run, sensors),  # the controllers listen to the replayed channel
        )  # fmt: skip

    monkeypatch.setattr(episode, "make_components", replaying)
    second = episode.run_episode(setup, options)
    return first, second


def _same_knowledge(first, second):
    assert np.abs(second.r - first.r).max() > 10.0  # the replayed world really is elsewhere
    for name in ("r_hat", "v_hat", "P", "u"):
        np.testing.assert_array_equal(getattr(second, name), getattr(first, name), err_msg=name)


def _with(scenario, **sections):
    return dataclasses.replace(
        scenario, **{k: dataclasses.replace(getattr(scenario, k), **v) for k, v in sections.items()}
    )


@pytest.mark.parametrize("estimator", ["joint", "decentralized", "naive"])
def test_point_plant_estimates_and_commands_come_from_sensor_outputs_only(monkeypatch, estimator):
    setup = Setup.from_scenario(load_scenario(PAPER10))
    _same_knowledge(*_record_and_replay(monkeypatch, setup, RunOptions(seed=1, estimator=estimator, duration=4.0)))


def test_control_over_lossy_broadcasts_comes_from_what_was_delivered(monkeypatch):
    scenario = _with(load_scenario(PAPER10), estimator={"kind": "decentralized"},
                     faults={"broadcast_loss_probability": 0.5, "broadcast_delay_s": 0.2})  # fmt: skip
    first, second = _record_and_replay(monkeypatch, Setup.from_scenario(scenario), RunOptions(seed=2, duration=4.0))
    assert first.communication["control_copies"] == "broadcast"
    _same_knowledge(first, second)


@pytest.mark.parametrize("motion_model", ["double_integrator", "unicycle"])
def test_mujoco_estimates_and_commands_come_from_sensor_outputs_only(monkeypatch, motion_model):
    scenario = load_scenario(SCENARIOS / "paper10_mujoco.toml")
    scenario = _with(scenario, estimator={"motion_model": motion_model}, plant={"compass_std": 0.01})
    first, second = _record_and_replay(monkeypatch, Setup.from_scenario(scenario), RunOptions(seed=3, duration=2.0))
    _same_knowledge(first, second)
