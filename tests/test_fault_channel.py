"""The [faults] channel between sensors and filter (sim/faults/channels.py) and the [faults] section's schema.

Statistical checks use fixed seeds and bounds computed from the number of draws (z = 4.5: a correct channel
fails one in about 150,000 runs).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from estimator.measurements import RangeAzimuth
from sim.faults.channels import FaultChannel, steps_of, whole_steps
from sim.scenario import load_scenario
from sim.scenario.config import FaultsConfig, GpsOutage, ScenarioError
from sim.scenario.schema import parse_scenario

Z = 4.5
ROOT = Path(__file__).resolve().parents[1]
N = 10
LEADERS = np.array([0, 1, 2])
PAIRS = np.array([[3, 0], [4, 1], [5, 2], [6, 3], [7, 8], [8, 4], [9, 5], [9, 6], [9, 7]])


def channel(dt: float = 0.1, broadcasts: bool = False, seed: int = 0, **faults) -> FaultChannel:
    return FaultChannel(
        FaultsConfig(**faults), n_agents=N, leader_index=LEADERS, ids=np.arange(1, N + 1), pairs=PAIRS, dt=dt,
        rng=np.random.default_rng(seed), broadcasts=broadcasts,
    )  # fmt: skip


def batch(k: int) -> RangeAzimuth:
    """Every pair of the graph, its range encoding the step it was taken at (to follow it through delays)."""
    z = np.column_stack([np.full(len(PAIRS), float(k)), np.arange(len(PAIRS), dtype=float)])
    return RangeAzimuth(PAIRS[:, 0].copy(), PAIRS[:, 1].copy(), z)


R = np.zeros((N, 2))


def test_steps_of_rounds_up_to_whole_steps_without_float_noise():
    assert steps_of(0.3, 0.1) == 3 and steps_of(0.31, 0.1) == 4 and steps_of(0.0, 0.1) == 0
    assert steps_of(0.05, 0.1) == 1
    # the array form used for per-measurement latencies rounds each time the same way
    times = np.array([-0.1, 0.0, 0.05, 0.1, 0.3, 0.31, 2.9])
    assert whole_steps(times, 0.1).tolist() == [0, 0, 1, 1, 3, 4, 29]


def test_independent_dropouts_lose_their_probability():
    c = channel(dropout_probability=0.3)
    delivered = sum(len(c.relative(k, batch(k), R)) for k in range(2000))
    n = 2000 * len(PAIRS)
    lost = n - delivered
    sd = math.sqrt(n * 0.3 * 0.7)
    assert abs(lost - 0.3 * n) < Z * sd, (lost, 0.3 * n, sd)
    assert c.stats()["dropped"] == lost and c.stats()["produced"] == n


def test_bursts_follow_the_gilbert_elliott_chain():
    """Stationary loss enter / (enter + exit); a burst lasts 1 / exit measurement times on average."""
    enter, leave = 0.05, 0.25
    c = channel(burst_enter_probability=enter, burst_exit_probability=leave)
    steps = 20000
    got = np.zeros((steps, len(PAIRS)), dtype=bool)
    for k in range(steps):
        out = c.relative(k, batch(k), R)
        got[k, out.z[:, 1].astype(int)] = True
    lost = ~got
    pi = enter / (enter + leave)
    lam = 1.0 - enter - leave  # the chain's second eigenvalue: it sets the correlation of successive states
    n = lost.size
    sd = math.sqrt(pi * (1 - pi) * (1 + lam) / (1 - lam) / n)
    assert abs(lost.mean() - pi) < Z * sd, (lost.mean(), pi, sd)
    # burst lengths: runs of losses per pair
    pad = np.zeros((1, len(PAIRS)), bool)
    edges = np.diff(np.vstack([pad, lost, pad]).astype(int), axis=0)
    runs = (np.flatnonzero(edges.T.ravel() == -1) - np.flatnonzero(edges.T.ravel() == 1)).astype(float)
    mean, sd_len = 1.0 / leave, math.sqrt((1 - leave) / leave**2 / runs.size)
    assert abs(runs.mean() - mean) < Z * sd_len, (runs.mean(), mean)


def test_latency_delivers_everything_late_out_of_order_and_tagged():
    dt = 0.1
    c = channel(dt=dt, latency_s=(0.05, 0.3))
    seen = []
    for k in range(300):
        out = c.relative(k, batch(k) if k < 250 else None, R)
        if out is None or not len(out):
            continue
        taken = out.taken if out.taken is not None else np.full(len(out), k)
        assert np.array_equal(taken, out.z[:, 0])  # the tag is the step it was taken
        delay = k - taken
        assert delay.min() >= 1 and delay.max() <= 3  # ceil(0.05 / 0.1) = 1 .. ceil(0.3 / 0.1) = 3
        seen.append(delay)
    delays = np.concatenate(seen)
    assert delays.size == 250 * len(PAIRS)  # none dropped
    assert set(np.unique(delays)) == {1, 2, 3}  # so measurements of one pair overtake each other
    assert c.stats()["delayed"] == delays.size and c.stats()["max_delay_steps"] == 3


def test_gps_outage_is_nan_exactly_in_its_window_and_counted():
    c = channel(gps_outages=(GpsOutage(agent=2, start_s=0.5, end_s=1.2),))
    fix = np.arange(6.0).reshape(3, 2)
    missing = [k for k in range(20) if np.isnan(c.gps(k, fix)[1]).all()]
    assert missing == [5, 6, 7, 8, 9, 10, 11]  # 0.5 <= t < 1.2
    assert c.stats()["gps_missed"] == 7
    assert np.array_equal(c.gps(3, fix)[[0, 2]], fix[[0, 2]])


def test_a_frozen_sensor_repeats_its_last_values_and_others_are_untouched():
    from sim.scenario.config import Failure

    c = channel(failures=(Failure(agent=10, time_s=0.5, mode="freeze_sensor"),))
    for k in range(10):
        out = c.relative(k, batch(k), R)
        mine = out.observer == 9
        assert np.all(out.z[mine, 0] == min(k, 4))  # row 9 (id 10) repeats step 4's ranges from t = 0.5 s
        assert np.all(out.z[~mine, 0] == k)


def test_a_frozen_sensor_reports_its_stale_readings_with_fresh_noise():
    """With the sensor's σ given (``freeze_std``, as ``sim.compose.add_faults`` does), a frozen reading is the
    last one taken before the failure plus a fresh N(0, diag(σ_ρ², σ_θ²)) draw at every delivery: centred on the
    stale reading, of σ per coordinate, independent from scan to scan and never a repeat; the azimuth stays
    wrapped; the other observers are untouched."""
    from sim.scenario.config import Failure

    sigma = np.array([0.03, 0.01])
    c = channel(failures=(Failure(agent=10, time_s=0.5, mode="freeze_sensor"),))
    c.freeze_std, c.freeze_rng = tuple(sigma), np.random.default_rng(7)
    steps = 4000
    got = []
    for k in range(steps):
        b = batch(k)
        b.z[:, 1] = np.pi - 1e-3  # near the wrap: fresh noise must not push an azimuth out of [-π, π)
        out = c.relative(k, b, R)
        mine = out.observer == 9
        assert np.all(out.z[~mine, 0] == k)
        if k >= 5:
            got.append(out.z[mine])
    z = np.array(got)  # (K, 3, 2): row 9's three pairs
    assert np.all((z[..., 1] >= -np.pi) & (z[..., 1] < np.pi))
    stale = np.array([4.0, np.pi - 1e-3])  # step 4's reading: the last before t = 0.5 s
    n = z.shape[0]
    err = z - stale
    err[..., 1] = (err[..., 1] + np.pi) % (2 * np.pi) - np.pi  # across the wrap
    assert np.all(np.abs(err.mean(axis=0)) < Z * sigma / np.sqrt(n)), err.mean(axis=0)
    sd = err.std(axis=0)
    assert np.all(np.abs(sd / sigma - 1) < Z / np.sqrt(2 * n)), sd / sigma
    lag = np.mean(err[1:] * err[:-1], axis=0) / sigma**2  # independent from one scan to the next
    assert np.all(np.abs(lag) < Z / np.sqrt(n)), lag
    assert np.all(np.diff(z, axis=0) != 0)
    assert c.stats()["frozen"] == 3 * (steps - 5)


def test_broadcast_copies_age_by_the_delay_plus_a_geometric_run_of_losses():
    """Age = D + G, G the losses in a row before the newest delivered copy: mean D + p / (1 - p)."""
    p, dt = 0.3, 0.1
    c = channel(dt=dt, broadcasts=True, broadcast_loss_probability=p, broadcast_delay_s=0.2)
    ages = []
    for k in range(3000):
        out = c.relative(k, batch(k), R)
        if k >= 50:
            ages.append(out.copy_age)
    a = np.concatenate(ages)
    assert a.min() >= 2
    mean = 2 + p / (1 - p)
    # successive ages of one pair are correlated (an age run grows by one a step): a bound from the number of
    # independent runs, about n (1 - p), with the geometric variance p / (1 - p)^2
    sd = math.sqrt(p / (1 - p) ** 2 / (a.size * (1 - p)))
    assert abs(a.mean() - mean) < 1.5 * Z * sd, (a.mean(), mean)  # measured 1.1 sd at this seed


def test_without_broadcast_faults_every_copy_is_current():
    c = channel(broadcasts=True, dropout_probability=0.1)
    out = c.relative(0, batch(0), R)
    assert out.copy_age is None


def test_out_of_range_broadcasts_never_arrive():
    c = channel(broadcasts=True, communication_range_m=5.0)
    r = np.zeros((N, 2))
    r[9] = [100.0, 0.0]  # agent 10 far from everyone it measures
    for k in range(5):
        out = c.relative(k, batch(k), r)
    far = out.observer == 9
    assert np.all(out.copy_age[far] == -1) and np.all(out.copy_age[~far] == 0)


def test_excluded_agents_are_neither_observed_nor_observers():
    c = channel(dropout_probability=0.0001)
    c.exclude(np.array([4]))
    out = c.relative(0, batch(0), R)
    assert not np.any((out.observer == 4) | (out.target == 4))
    assert c.stats()["excluded"] == 2  # 5 measures 2, and 9 measures 5 (rows 4 -> 1, 8 -> 4)


# ----------------------------------------------------------------------------------------------------------
# the [faults] section


def paper10(**faults):
    s = load_scenario(ROOT / "scenarios" / "paper10.toml")
    data = s.to_dict()
    data["faults"] = faults
    return data


@pytest.mark.parametrize(
    "faults, message",
    [
        ({"latency_s": [0.3, 0.1]}, "faults.latency_s: expected a number >= 0 [s] or [min, max]"),
        ({"latency_s": -1}, "faults.latency_s: expected a number >= 0"),
        ({"dropout_probability": 1.0}, "faults.dropout_probability: expected a finite number >= 0 and < 1"),
        ({"burst_enter_probability": 0.1}, "faults.burst_exit_probability: missing"),
        ({"broadcast_delay_s": 0.2}, "faults.broadcast_delay_s: broadcasts are fused by the decentralized, ci"),
        ({"gps_outages": [{"agent": 5, "start_s": 1, "end_s": 2}]}, "faults.gps_outages[0].agent: expected a leader"),
        ({"gps_outages": [{"agent": 2, "start_s": 3, "end_s": 2}]}, "faults.gps_outages[0].end_s: expected > start_s"),
        ({"gps_outages": [{"agent": 2, "start": 3, "end_s": 2}]}, "faults.gps_outages[0].start: unknown key"),
        ({"failures": [{"agent": 9, "time_s": 1, "mode": "halt"}]}, "faults.failures[0].mode: expected one of"),
        ({"failures": [{"agent": 99, "time_s": 1, "mode": "stop"}]}, "faults.failures[0].agent: expected an agent id"),
        (
            {"failures": [{"agent": 9, "time_s": 1, "mode": "stop"}, {"agent": 9, "time_s": 2, "mode": "stop"}]},
            "faults.failures[1].agent: agent 9 already fails",
        ),
        (
            {"failures": [{"agent": 1, "time_s": 1, "mode": "stop"}], "reconfigure": True},
            "faults.failures[0].agent: reconfigure = true excludes failed followers only",
        ),
        ({"failures": 3}, "faults.failures: expected an array of tables"),
        ({"latency_s": 27.0}, "faults.latency_s: expected less than the run's length"),
        ({"latency_s": [0, 1e300]}, "faults.latency_s: expected less than the run's length"),
        (
            {"gps_outages": [{"agent": 2, "start_s": 500, "end_s": 510}]},
            "faults.gps_outages[0].start_s: expected a time within the run",
        ),
        (
            {"gps_outages": [{"agent": 2, "start_s": 1, "end_s": 5}, {"agent": 2, "start_s": 4, "end_s": 6}]},
            "faults.gps_outages[1].start_s: overlaps faults.gps_outages[0]",
        ),
        (
            {"failures": [{"agent": 9, "time_s": 99, "mode": "stop"}]},
            "faults.failures[0].time_s: expected a time within",
        ),
        ({"reconfigure": 1}, "faults.reconfigure: expected true or false"),
    ],
)
def test_bad_faults_are_one_line_naming_the_key(faults, message):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(paper10(**faults), "paper10.toml")
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "kind, faults, message",
    [
        ("ci", {"broadcast_delay_s": 30.0}, "faults.broadcast_delay_s: expected less than the run's length"),
        ("truth", {"failures": [{"agent": 5, "time_s": 6, "mode": "stop"}], "reconfigure": True},
         'faults.reconfigure: detection reads a filter\'s innovations, and estimator.kind = "truth" reports none'),
        ("decentralized", {"latency_s": 0.2}, "faults.latency_s: late measurements are re-run by the joint"),
    ],
)  # fmt: skip
def test_faults_need_a_filter_that_acts_on_them(kind, faults, message):
    data = paper10(**faults)
    data["estimator"]["kind"] = kind
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, "paper10.toml")
    assert message in str(err.value), str(err.value)


def test_the_unicycle_filters_refuse_latency_and_broadcast_faults():
    s = load_scenario(ROOT / "scenarios" / "paper10_mujoco.toml").to_dict()
    s["estimator"].update(kind="decentralized", motion_model="unicycle")
    for faults in ({"broadcast_loss_probability": 0.1}, {"latency_s": 0.1}):
        s["estimator"]["kind"] = "decentralized" if "broadcast_loss_probability" in faults else "joint"
        s["faults"] = faults
        with pytest.raises(ScenarioError, match="not modelled by the unicycle filters"):
            parse_scenario(s, "paper10_mujoco.toml")


def test_a_faults_section_round_trips_and_an_empty_one_is_no_fault():
    data = paper10(
        dropout_probability=0.1, latency_s=0.2, gps_outages=[{"agent": 2, "start_s": 1, "end_s": 2}],
        failures=[{"agent": 9, "time_s": 6, "mode": "stop"}], reconfigure=True,
    )  # fmt: skip
    s = parse_scenario(data, "x.toml")
    assert s.faults.latency_s == (0.2, 0.2) and s.faults.active
    again = parse_scenario(s.to_dict(), "x.toml")
    assert again.faults == s.faults
    assert not parse_scenario(paper10(), "x.toml").faults.active
    assert dataclasses.replace(s.faults, dropout_probability=0.0) != FaultsConfig()


def test_a_pair_first_seen_with_broadcast_faults_has_no_copy_yet_and_grows_the_table():
    """A pair outside the graph (all_detections, a reconfigured graph) appears mid-run: it has received no
    broadcast yet (-1); copies sent after it appeared reach it (regression: an IndexError)."""
    c = channel(broadcasts=True, broadcast_loss_probability=0.2, broadcast_delay_s=0.1)
    for k in range(3):
        c.relative(k, batch(k), R)
    extra = RangeAzimuth(np.array([3, 9]), np.array([5, 1]), np.zeros((2, 2)))  # (3, 5) and (9, 1): new pairs
    out = c.relative(3, extra, R)
    assert out.copy_age.tolist() == [-1, -1]
    ages = [c.relative(k, extra, R).copy_age for k in range(4, 40)]
    assert max(a.max() for a in ages[5:]) >= 1 and all(np.all(a >= -1) for a in ages)
