"""Late relative measurements (``RangeAzimuth.taken``) folded in by re-running, and GPS outages.

The data are paper10's (``sim/scenario``: its plant, sensors and filters, GPS noise 0.1 m so the fixes'
noise enters R), driven along the leaders' plan by the control laws on the true state, so every filter
sees the same motions. A filter fed each measurement on time is the reference a
:class:`LateMeasurementBuffer` fed the same measurements late must reproduce. Everything is seeded.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from control.laws import follower_control, leader_control
from estimator.base import InitialState, Motion
from estimator.double_integrator.ekf import CooperativeEKF
from estimator.measurements import Measurements, RangeAzimuth
from estimator.noise import NoiseModel
from estimator.replay import LateMeasurementBuffer, horizon_for_latency
from sim.compose import Setup, localization_pairs, make_plant, make_sensors, resolve
from sim.scenario import load_scenario
from sim.scenario.schema import revise
from tests.conftest import PAPER10

GPS_STD = 0.1  # [m]
STEPS = 120  # 12 s: most of paper10's manoeuvre at its travel time of 12 s
MAX_DELAY = 3  # [steps]
KINDS = ("joint", "joint_sparse", "naive")


@dataclass(frozen=True)
class Recording:
    """An episode's inputs to the estimator: measurements on time (step k's at k) and the motions."""

    setup: Setup
    initial: InitialState
    measurements: list[Measurements]
    motions: list[Motion]  # motions[k]: the predict after step k's update


@pytest.fixture(scope="module")
def recording() -> Recording:
    base = load_scenario(PAPER10)
    setup = Setup.from_scenario(revise(base, noise=dataclasses.replace(base.noise, gps_std=GPS_STD)))
    scenario, formation = setup.scenario, setup.formation
    dt, g1, g2 = scenario.time.dt, scenario.gains.g1, scenario.gains.g2
    rng_plant, rng_sensors = np.random.default_rng(11), np.random.default_rng(12)
    rL, vL, _ = setup.plan.state(dt * np.arange(STEPS))
    run = resolve(setup)
    plant = make_plant(run, formation.desired_positions(rL[0]), np.zeros((10, 2)), rng_plant)
    sensors = make_sensors(run, plant, rng_sensors)
    initial = InitialState(plant.r, plant.v)
    measurements, motions = [], []
    for k in range(STEPS):
        r, v = plant.r, plant.v
        measurements.append(dataclasses.replace(sensors.measure(k, r, v), step=k))
        u = np.empty((10, 2))
        L = formation.leader_index
        u[L] = leader_control(r[L], v[L], rL[k], vL[k], g1, g2)
        u[formation.follower_index] = follower_control(formation, r, v, g1, g2)
        motions.append(Motion(u, dt))
        plant.step(u)
    return Recording(setup, initial, measurements, motions)


def new_filter(recording: Recording, kind: str, update_method: str = "batch") -> CooperativeEKF:
    """paper10's filter of ``kind`` (its noise with GPS_STD, its gate), reset at the recording's start, seed 5.

    As ``sim/compose/``'s ``make_estimator`` builds it, with a choice of update method.
    """
    s, formation = recording.setup.scenario, recording.setup.formation
    pairs = localization_pairs(recording.setup)
    f = CooperativeEKF(
        kind, n_agents=formation.n_agents, leader_index=formation.leader_index,
        follower_index=formation.follower_index, dt=s.time.dt,
        noise=NoiseModel(
            process_accel_std=s.noise.process_accel_std, range_std=s.noise.range_std,
            azimuth_std=s.noise.azimuth_std, gps_std=s.noise.gps_std, compass_std=0.0,
            initial_position_std=s.estimator.initial_position_std,
            initial_velocity_std=s.estimator.initial_velocity_std, gate_probability=s.estimator.gate_probability,
        ),
        measures={int(o): [int(t) for t in pairs[pairs[:, 0] == o, 1]] for o in np.unique(pairs[:, 0])},
        update_method=update_method,
    )  # fmt: skip
    f.reset(recording.initial, np.random.default_rng(5))
    return f


def late_deliveries(
    measurements: list[Measurements], seed: int, max_delay: int, shuffle: bool
) -> tuple[list[Measurements], list[Measurements]]:
    """Each relative measurement delayed by 0..max_delay steps (uniform), with its ``taken`` step.

    Returns the deliveries and, for the reference, the on-time measurements restricted to those that arrive
    within the episode. A delivery holds this step's measurements in the sensor's order after the late ones
    in a random order (out of order across steps). With ``shuffle``, the sensor's order is a random one at
    each step (not the (observer, target) order of paper10's sensor).
    """
    rng = np.random.default_rng(seed)
    K = len(measurements)
    pending: list[list[tuple[int, RangeAzimuth]]] = [[] for _ in range(K)]
    reference = []
    for k, m in enumerate(measurements):
        rel = m.relative
        if shuffle:
            p = rng.permutation(len(rel))
            rel = RangeAzimuth(rel.observer[p], rel.target[p], rel.z[p])
        delay = rng.integers(0, max_delay + 1, len(rel))
        arrives = k + delay
        inside = arrives < K
        reference.append(
            Measurements(m.gps_r, RangeAzimuth(rel.observer[inside], rel.target[inside], rel.z[inside]), step=k)
        )
        for s in np.unique(arrives[inside]):
            sel = arrives == s
            pending[s].append((k, RangeAzimuth(rel.observer[sel], rel.target[sel], rel.z[sel])))
    deliveries = []
    for s, parts in enumerate(pending):
        if not parts:
            deliveries.append(Measurements(measurements[s].gps_r, None, step=s))
            continue
        taken = np.concatenate([np.full(len(p), k) for k, p in parts])
        observer = np.concatenate([p.observer for _, p in parts])
        target = np.concatenate([p.target for _, p in parts])
        z = np.concatenate([p.z for _, p in parts])
        late = np.flatnonzero(taken < s)
        order = np.concatenate([rng.permutation(late), np.flatnonzero(taken == s)])
        rel = RangeAzimuth(observer[order], target[order], z[order], taken=taken[order])
        deliveries.append(Measurements(measurements[s].gps_r, rel, step=s))
    return deliveries, reference


def run(estimator, measurements: list[Measurements], motions: list[Motion]):
    """The episode loop's calls: update, then predict (none after the last update)."""
    for k, m in enumerate(measurements):
        estimator.update(m)
        if k + 1 < len(measurements):
            estimator.predict(motions[k])
    return estimator


def state(f: CooperativeEKF, in_any_order: bool = False) -> dict[str, object]:
    """Everything of a filter's state that a rewind or a re-run must reproduce.

    ``in_any_order``: the per-measurement entries (NIS, innovations) sorted, for batches in another order.
    """
    observer, target, nis = f.innovations()
    accepted, history = f.accepted, f.nis_history
    if in_any_order:
        order = np.lexsort((target, observer))
        observer, target, nis, accepted = observer[order], target[order], nis[order], accepted[order]
        history = [np.sort(a) for a in history]
    return dict(
        x=f.x, P=f.P, leader_r=f.leaders.r, leader_v=f.leaders.v, leader_P=f.leaders.P,
        counts=np.array([f.used, f.gated, f.indefinite, f.unanchored, f.leaders.fixes, f.leaders.missed]),
        nis=np.concatenate(history), sigma=np.array(f.sigma_max_obs_history), observer=observer,
        target=target, last_nis=nis, accepted=accepted,
    )  # fmt: skip


def differences(a: dict[str, object], b: dict[str, object]) -> dict[str, float]:
    """Largest absolute difference of each float entry, after checking every shape and integer entry."""
    worst = {}
    for key in a:
        x, y = np.asarray(a[key]), np.asarray(b[key])
        assert x.shape == y.shape, key
        if x.dtype.kind == "f":
            assert_array_equal(np.isnan(x), np.isnan(y), err_msg=key)
            worst[key] = float(np.nanmax(np.abs(x - y), initial=0.0))
        else:
            assert_array_equal(x, y, err_msg=key)
    return worst


def largest_difference(a: dict[str, object], b: dict[str, object]) -> float:
    return max(differences(a, b).values())


# ----------------------------------------------------------------------------------------------------------
# (a) late measurements re-run equal the same measurements on time


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("method", ["batch", "sequential"])
def test_replayed_late_measurements_equal_the_on_time_filter_bit_for_bit(recording, kind, method):
    deliveries, reference = late_deliveries(recording.measurements, seed=3, max_delay=MAX_DELAY, shuffle=False)
    buffered = LateMeasurementBuffer(new_filter(recording, kind, method), horizon_steps=MAX_DELAY)
    buffered.reset(recording.initial, np.random.default_rng(5))
    run(buffered, deliveries, recording.motions)
    on_time = run(new_filter(recording, kind, method), reference, recording.motions)
    # paper10's sensor lists the pairs in (observer, target) order, the order the buffer puts the batches it
    # assembles in, so the re-runs repeat the on-time filter's operations exactly: measured difference 0.
    # (Folding the late measurements in at their delivery instead moves x by 0.05-0.10 m.)
    assert largest_difference(state(buffered.inner), state(on_time)) == 0.0
    late = buffered.stats()["late"]
    assert late["too_old"] == 0 and late["max_delay_steps"] == MAX_DELAY
    assert late["folded"] > 100 and late["replays"] > 50 and late["replayed_steps"] >= late["replays"]
    assert on_time.used > 500 and buffered.stats()["measurements"] == on_time.stats()["measurements"]


def test_a_re_run_applies_each_steps_own_inputs_when_the_caller_reuses_its_input_array(recording):
    """The episode loop writes every step's inputs into one array: the buffer must keep a copy of each step's.
    (Keeping the caller's array made every re-run apply the latest inputs: paper10 with 0-0.3 s latency then
    diverged, 1e124 m estimation error.)"""
    deliveries, reference = late_deliveries(recording.measurements, seed=3, max_delay=MAX_DELAY, shuffle=False)
    buffered = LateMeasurementBuffer(new_filter(recording, "joint"), horizon_steps=MAX_DELAY)
    buffered.reset(recording.initial, np.random.default_rng(5))
    u = np.empty_like(recording.motions[0].u)
    for k, m in enumerate(deliveries):
        buffered.update(m)
        if k + 1 < len(deliveries):
            u[:] = recording.motions[k].u  # one array, overwritten every step
            buffered.predict(Motion(u, recording.motions[k].dt, recording.motions[k].encoders))
    on_time = run(new_filter(recording, "joint"), reference, recording.motions)
    assert largest_difference(state(buffered.inner), state(on_time)) == 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_replay_in_any_arrival_order_equals_the_on_time_filter_to_rounding(recording, kind):
    """A sensor in a random order: the buffer's (observer, target) order changes only the rounding (batch)."""
    deliveries, reference = late_deliveries(recording.measurements, seed=4, max_delay=MAX_DELAY, shuffle=True)
    buffered = LateMeasurementBuffer(new_filter(recording, kind), horizon_steps=MAX_DELAY)
    buffered.reset(recording.initial, np.random.default_rng(5))
    run(buffered, deliveries, recording.motions)
    on_time = run(new_filter(recording, kind), reference, recording.motions)
    d = differences(state(buffered.inner, in_any_order=True), state(on_time, in_any_order=True))
    # measured over seeds 3..12, all kinds: x <= 1.7e-14 [m, m/s], P <= 1.7e-17, leaders exact; NIS <= 1.7e-12
    # (seed 4: 1.0e-12 joint, 3e-13 joint_sparse and naive), sigma_max_obs <= 4e-15
    assert max(d["x"], d["P"] * 1e3, d["leader_r"], d["leader_v"], d["leader_P"]) < 2e-13
    assert max(d["nis"], d["last_nis"], d["sigma"]) < 2e-11


def test_fixed_delay_on_every_measurement_equals_the_on_time_filter(recording):
    """Every measurement exactly ``MAX_DELAY`` steps late: each delivery re-runs the last MAX_DELAY steps."""
    K = len(recording.measurements)
    deliveries = []
    for s, m in enumerate(recording.measurements):
        rel = recording.measurements[s - MAX_DELAY].relative if s >= MAX_DELAY else None
        late = None if rel is None else dataclasses.replace(rel, taken=np.full(len(rel), s - MAX_DELAY))
        deliveries.append(Measurements(m.gps_r, late, step=s))
    reference = [
        m if k + MAX_DELAY < K else Measurements(m.gps_r, None, step=k) for k, m in enumerate(recording.measurements)
    ]
    buffered = LateMeasurementBuffer(new_filter(recording, "joint"), horizon_steps=horizon_for_latency(0.3, 0.1))
    buffered.reset(recording.initial, np.random.default_rng(5))
    run(buffered, deliveries, recording.motions)
    on_time = run(new_filter(recording, "joint"), reference, recording.motions)
    assert largest_difference(state(buffered.inner), state(on_time)) == 0.0
    assert buffered.stats()["late"]["replayed_steps"] == MAX_DELAY * (K - MAX_DELAY)


# ----------------------------------------------------------------------------------------------------------
# (b) without latency the buffer changes nothing


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("with_taken", [False, True])
def test_zero_latency_is_bit_identical_to_the_bare_filter(recording, kind, with_taken):
    measurements = recording.measurements
    if with_taken:  # taken == step: on time, stated
        measurements = [
            dataclasses.replace(m, relative=dataclasses.replace(m.relative, taken=np.full(len(m.relative), k)))
            for k, m in enumerate(measurements)
        ]
    buffered = LateMeasurementBuffer(new_filter(recording, kind), horizon_steps=MAX_DELAY)
    buffered.reset(recording.initial, np.random.default_rng(5))
    bare = new_filter(recording, kind)
    for k, m in enumerate(measurements):
        buffered.update(m)
        bare.update(m)
        assert_array_equal(buffered.estimate().r, bare.estimate().r)
        assert_array_equal(buffered.estimate().P, bare.estimate().P)
        if k + 1 < STEPS:
            buffered.predict(recording.motions[k])
            bare.predict(recording.motions[k])
    assert largest_difference(state(buffered.inner), state(bare)) == 0.0
    assert buffered.stats() == {
        **bare.stats(),
        "late": {"folded": 0, "too_old": 0, "replays": 0, "replayed_steps": 0, "max_delay_steps": 0},
    }
    assert buffered.name == kind


# ----------------------------------------------------------------------------------------------------------
# (c) beyond the horizon: counted, not folded in


def test_measurements_older_than_the_horizon_are_counted_and_left_out(recording):
    deliveries, _ = late_deliveries(recording.measurements, seed=3, max_delay=MAX_DELAY, shuffle=False)
    horizon = MAX_DELAY - 1
    buffered = LateMeasurementBuffer(new_filter(recording, "joint"), horizon_steps=horizon)
    buffered.reset(recording.initial, np.random.default_rng(5))
    run(buffered, deliveries, recording.motions)
    # the reference: every measurement that arrives within the horizon, at its step
    delay = [m.step - m.relative.taken for m in deliveries]
    too_old = sum(int((d > horizon).sum()) for d in delay)
    kept = [
        (m.relative.taken[d <= horizon], m.relative.observer[d <= horizon], m.relative.target[d <= horizon],
         m.relative.z[d <= horizon])
        for m, d in zip(deliveries, delay, strict=True)
    ]  # fmt: skip
    reference = []
    for k, m in enumerate(recording.measurements):
        parts = [(o[t == k], g[t == k], z[t == k]) for t, o, g, z in kept]
        o, g, z = (np.concatenate(a) for a in zip(*parts, strict=True))
        order = np.lexsort((g, o))
        reference.append(Measurements(m.gps_r, RangeAzimuth(o[order], g[order], z[order]), step=k))
    on_time = run(new_filter(recording, "joint"), reference, recording.motions)
    assert too_old > 50
    assert buffered.stats()["late"]["too_old"] == too_old
    assert largest_difference(state(buffered.inner), state(on_time)) == 0.0


def test_horizon_zero_leaves_every_late_measurement_out(recording):
    deliveries, _ = late_deliveries(recording.measurements, seed=3, max_delay=MAX_DELAY, shuffle=False)
    buffered = LateMeasurementBuffer(new_filter(recording, "joint"), horizon_steps=0)
    buffered.reset(recording.initial, np.random.default_rng(5))
    run(buffered, deliveries, recording.motions)
    late = sum(int((m.relative.taken < m.step).sum()) for m in deliveries)
    on_time = sum(int((m.relative.taken == m.step).sum()) for m in deliveries)
    s = buffered.stats()
    assert s["late"]["too_old"] == late > 0 and s["late"]["folded"] == 0
    assert s["measurements"]["used"] + s["measurements"]["gated"] == on_time


def test_horizon_for_latency_covers_any_rounding_of_the_latency():
    assert horizon_for_latency(0.0, 0.1) == 1
    assert horizon_for_latency(0.3, 0.1) == 4  # 0.3 / 0.1 = 2.9999999999999996 rounds up to 3, plus one
    assert horizon_for_latency(0.25, 0.1) == 4
    with pytest.raises(ValueError, match="max_latency"):
        horizon_for_latency(-0.1, 0.1)
    with pytest.raises(ValueError, match="dt"):
        horizon_for_latency(0.3, 0.0)


# ----------------------------------------------------------------------------------------------------------
# (d) GPS outages: what cannot be anchored is counted, the rest folded in as without it


@pytest.mark.parametrize("kind", KINDS)
def test_measurements_anchored_on_a_leader_without_fix_are_counted_and_left_out(recording, kind):
    outage = np.zeros((STEPS, 3), dtype=bool)
    outage[20:40, 0] = True  # leader 1 (row 0), measured by follower 4 (row 3)
    outage[30:35, 2] = True  # leader 3 (row 2), measured by follower 6 (row 5)
    with_outage, without = [], []
    expected = 0
    for k, m in enumerate(recording.measurements):
        gps = np.where(outage[k][:, None], np.nan, m.gps_r)
        rel = m.relative
        unanchored = np.isin(rel.observer, np.flatnonzero(outage[k])) | np.isin(rel.target, np.flatnonzero(outage[k]))
        expected += int(unanchored.sum())
        with_outage.append(Measurements(gps, rel, step=k))
        keep = ~unanchored
        without.append(Measurements(gps, RangeAzimuth(rel.observer[keep], rel.target[keep], rel.z[keep]), step=k))
    f = run(new_filter(recording, kind), with_outage, recording.motions)
    g = run(new_filter(recording, kind), without, recording.motions)
    assert expected == 25  # one measurement of leader 1 per step for 20 steps, of leader 3 for 5
    assert f.unanchored == expected and g.unanchored == 0
    assert f.stats()["measurements"]["unanchored"] == expected and "unanchored" not in g.stats()["measurements"]
    assert f.leaders.missed == g.leaders.missed == 25
    f.unanchored = 0  # the one counter that differs
    assert largest_difference(state(f), state(g)) == 0.0


def test_innovations_name_the_anchored_measurements_of_the_last_update(recording):
    f = new_filter(recording, "joint")
    m = recording.measurements[0]
    gps = m.gps_r.copy()
    gps[1] = np.nan  # leader 2 (row 1), measured by follower 5 (row 4)
    f.update(Measurements(gps, m.relative, step=0))
    observer, target, nis = f.innovations()
    keep = m.relative.target != 1
    assert_array_equal(observer, m.relative.observer[keep])
    assert_array_equal(target, m.relative.target[keep])
    assert nis.shape == (keep.sum(),) and np.all(np.isfinite(nis)) and np.all(nis >= 0)
    assert f.unanchored == 1 and f.used + f.gated == keep.sum()
    f.predict(recording.motions[0])
    all_out = np.full((3, 2), np.nan)
    only_leaders = RangeAzimuth(np.array([3, 4]), np.array([0, 1]), recording.measurements[1].relative.z[:2])
    f.update(Measurements(all_out, only_leaders, step=1))
    observer, target, nis = f.innovations()
    assert observer.size == target.size == nis.size == 0 and f.unanchored == 3
    assert len(f.nis_history) == 1  # nothing was folded in at step 1


def test_a_late_measurement_given_to_the_bare_filter_is_refused(recording):
    f = new_filter(recording, "joint")
    m = recording.measurements[5]
    late = dataclasses.replace(m.relative, taken=np.full(len(m.relative), 4))
    with pytest.raises(ValueError, match="LateMeasurementBuffer"):
        f.update(Measurements(m.gps_r, late, step=5))


# ----------------------------------------------------------------------------------------------------------
# (e) checkpoint and rewind


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("method", ["batch", "sequential"])
def test_rewind_restores_the_checkpointed_state_exactly(recording, kind, method):
    f = new_filter(recording, kind, update_method=method)
    outage = [Measurements(np.where([[True], [False], [False]], np.nan, m.gps_r), m.relative, step=m.step)
              for m in recording.measurements[:40]]  # fmt: skip
    run(f, outage[:20], recording.motions)
    f.predict(recording.motions[19])
    before = {k: np.array(v, copy=True) for k, v in state(f).items()}
    before_stats = f.stats()
    cp = f.checkpoint()
    for _ in range(2):  # a checkpoint can be rewound to more than once
        for k in range(20, 40):
            f.update(outage[k])
            f.predict(recording.motions[k])
        assert np.abs(f.x - before["x"]).max() > 0.01 and f.used > before["counts"][0]  # the run moved on
        f.rewind(cp)
        assert largest_difference(state(f), before) == 0.0
        assert f.stats() == before_stats
    # and the rewound filter continues exactly as one that never ran ahead
    g = new_filter(recording, kind, update_method=method)
    run(g, outage[:20], recording.motions)
    g.predict(recording.motions[19])
    for k in range(20, 40):
        for h in (f, g):
            h.update(outage[k])
            h.predict(recording.motions[k])
    assert largest_difference(state(f), state(g)) == 0.0


def test_rewind_refuses_another_filters_or_an_earlier_episodes_checkpoint(recording):
    f, g = new_filter(recording, "joint"), new_filter(recording, "joint")
    cp = f.checkpoint()
    with pytest.raises(ValueError, match="not a checkpoint of this filter"):
        g.rewind(cp)
    f.reset(recording.initial, np.random.default_rng(5))
    with pytest.raises(ValueError, match="earlier episode"):
        f.rewind(cp)


def test_the_buffer_needs_update_and_predict_in_turn_and_increasing_steps(recording):
    buffered = LateMeasurementBuffer(new_filter(recording, "joint"), horizon_steps=2)
    buffered.reset(recording.initial, np.random.default_rng(5))
    with pytest.raises(RuntimeError, match="predict without update"):
        buffered.predict(recording.motions[0])
    buffered.update(recording.measurements[0])
    with pytest.raises(RuntimeError, match="update called twice"):
        buffered.update(recording.measurements[1])
    buffered.predict(recording.motions[0])
    with pytest.raises(ValueError, match="steps must increase"):
        buffered.update(recording.measurements[0])
    m = recording.measurements[1]
    future = dataclasses.replace(m.relative, taken=np.full(len(m.relative), 2))
    with pytest.raises(ValueError, match="after the step"):
        buffered.update(Measurements(m.gps_r, future, step=1))
    with pytest.raises(TypeError, match="checkpoint"):
        LateMeasurementBuffer(object(), horizon_steps=2)
    with pytest.raises(ValueError, match="horizon_steps"):
        LateMeasurementBuffer(new_filter(recording, "joint"), horizon_steps=-1)


def test_innovations_hand_over_every_delivered_measurement_once(recording):
    """The detector reads innovations() once a step: each measurement delivered at that step is in it exactly
    once (random delays, out of order; a pair may arrive twice at once, taken at two steps)."""
    deliveries, _ = late_deliveries(recording.measurements, seed=3, max_delay=MAX_DELAY, shuffle=False)
    buffered = LateMeasurementBuffer(new_filter(recording, "joint"), horizon_steps=MAX_DELAY)
    buffered.reset(recording.initial, np.random.default_rng(5))
    handed = 0
    for k, m in enumerate(deliveries):
        buffered.update(m)
        observer, target, nis = buffered.innovations()
        rel = m.relative
        assert sorted(zip(observer.tolist(), target.tolist(), strict=True)) == sorted(
            zip(rel.observer.tolist(), rel.target.tolist(), strict=True)
        )
        assert np.all(np.isfinite(nis))
        handed += nis.size
        if k + 1 < len(deliveries):
            buffered.predict(recording.motions[k])
    assert handed == sum(len(m.relative) for m in deliveries) > 500


def test_a_late_measurements_nis_is_the_one_of_its_own_step_once_all_before_it_arrived(recording):
    """Every measurement exactly MAX_DELAY steps late: when one arrives, all earlier ones have, so its NIS (with
    the prior of the step it was taken at) equals the on-time filter's, bit for bit."""
    deliveries = []
    for s, m in enumerate(recording.measurements):
        rel = recording.measurements[s - MAX_DELAY].relative if s >= MAX_DELAY else None
        late = None if rel is None else dataclasses.replace(rel, taken=np.full(len(rel), s - MAX_DELAY))
        deliveries.append(Measurements(m.gps_r, late, step=s))
    buffered = LateMeasurementBuffer(new_filter(recording, "joint"), horizon_steps=MAX_DELAY)
    buffered.reset(recording.initial, np.random.default_rng(5))
    on_time = new_filter(recording, "joint")
    on_time.reset(recording.initial, np.random.default_rng(5))
    expected = []
    for k, m in enumerate(recording.measurements):
        on_time.update(m)
        expected.append(on_time.innovations())
        on_time.predict(recording.motions[k])
    for k, m in enumerate(deliveries):
        buffered.update(m)
        if k >= MAX_DELAY:
            for a, b in zip(buffered.innovations(), expected[k - MAX_DELAY], strict=True):
                assert np.array_equal(a, b)
        if k + 1 < len(deliveries):
            buffered.predict(recording.motions[k])
