"""The synthetic range/azimuth sensor of the ideal plant: geometry, occlusion, range, noise, timing."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.models import wrap_angle
from sim.scenario import SensorConfig
from sim.sensors.gps import LeaderGps
from sim.sensors.range_azimuth import RangeAzimuthSensor, segment_blocked
from sim.sensors.suite import SensorSuite

LEADERS = np.array([0, 1, 2])


def sensor(pairs, rng=None, **kw):
    """The ideal plant's relative sensor; the fault-injection keys at the scenario's defaults."""
    defaults = SensorConfig()
    kw.setdefault("range_std", 0.0)
    kw.setdefault("azimuth_std", 0.0)
    kw.setdefault("max_range", defaults.max_range)
    kw.setdefault("occlusion_radius", None)
    kw.setdefault("outlier_fraction", defaults.outlier_fraction)
    kw.setdefault("outlier_range", defaults.outlier_range_m)
    kw.setdefault("outlier_start_step", 0)
    return RangeAzimuthSensor(np.array(pairs), rng=rng or np.random.default_rng(0), **kw)


def suite(pairs, period_steps=1, gps_std=0.0, rng=None):
    rng = rng or np.random.default_rng(0)
    return SensorSuite(LeaderGps(LEADERS, gps_std=gps_std, rng=rng), sensor(pairs, rng), period_steps, None)


def test_noise_free_range_and_azimuth_closed_form():
    r = np.array([[0.0, 0.0], [3.0, 4.0], [-1.0, -1.0], [-2.0, 1e-12], [-2.0, -1e-12]])
    z = sensor([(0, 1), (1, 0), (0, 2), (0, 3), (0, 4)]).relative(r)
    np.testing.assert_allclose(z.z[:3], [[5.0, np.arctan2(4, 3)], [5.0, np.arctan2(-4, -3)],
                                         [np.sqrt(2), -3 * np.pi / 4]], atol=1e-15)  # fmt: skip
    # just above and just below the negative x axis: both wrap into [-pi, pi)
    assert z.z[3, 1] == pytest.approx(np.pi, abs=1e-9) or z.z[3, 1] == pytest.approx(-np.pi, abs=1e-9)
    assert np.all((z.z[:, 1] >= -np.pi) & (z.z[:, 1] < np.pi))


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi / 2, 0.1 - 4 * np.pi])),
                               [-np.pi, -np.pi, -np.pi / 2, 0.1], atol=1e-12)  # fmt: skip


def test_occlusion_by_a_third_agents_disk():
    r = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.4], [5.0, 3.0]])
    s = sensor([(0, 1), (0, 3)], occlusion_radius=0.5)
    z = s.relative(r)
    np.testing.assert_array_equal(z.target, [3])  # agent 2's disk cuts the line of sight 0 -> 1
    r[2] = [5.0, 0.6]
    assert len(s.relative(r)) == 2
    r[2] = [-0.2, 0.0]  # behind the observer: the disk overlaps the observer, not the segment beyond 0.5
    assert segment_blocked(r[[0]], r[[1]], r[None, [2]], 0.5)[0]  # overlapping the end counts as blocked
    r[2] = [-0.6, 0.0]
    assert not segment_blocked(r[[0]], r[[1]], r[None, [2]], 0.5)[0]


def test_max_range():
    r = np.array([[0.0, 0.0], [10.0, 0.0], [3.0, 0.0], [20.0, 20.0]])
    z = sensor([(0, 1), (0, 2)], max_range=5.0).relative(r)
    np.testing.assert_array_equal(z.target, [2])


def test_noise_statistics():
    rng = np.random.default_rng(5)
    s = sensor([(0, 1)] * 2000, rng=rng, range_std=0.03, azimuth_std=0.01)
    r = np.array([[0.0, 0.0], [4.0, 3.0], [9.0, 9.0], [1.0, 8.0]])
    z = s.relative(r).z
    n = z.shape[0]
    err = z - [5.0, np.arctan2(3, 4)]
    for k, sigma in enumerate([0.03, 0.01]):
        assert np.std(err[:, k]) == pytest.approx(sigma, abs=4 * sigma / np.sqrt(2 * n))
        assert abs(np.mean(err[:, k])) < 4 * sigma / np.sqrt(n)


def test_measurement_period_and_gps():
    r = np.array([[0.0, 0.0], [4.0, 3.0], [9.0, 9.0], [1.0, 1.0]])
    v = np.arange(8.0).reshape(4, 2)
    s = suite([(3, 0)], period_steps=3)
    got = [s.measure(k, r, v).relative is not None for k in range(7)]
    assert got == [True, False, False, True, False, False, True]
    m = s.measure(0, r, v)
    np.testing.assert_array_equal(m.gps_r, r[:3])
    assert not hasattr(m, "gps_v")  # GPS gives positions only: each leader estimates its own velocity
    noisy = suite([(3, 0)], gps_std=0.1).measure(0, r, v)
    assert 0 < np.abs(noisy.gps_r - r[:3]).max() < 1.0
