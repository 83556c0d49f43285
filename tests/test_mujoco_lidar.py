"""The ray-cast lidar: robots at known places are measured to 2 cm / 0.01 rad before noise, hidden robots
are not, wheels are never seen, the vectorised scan and detector agree with a slow reference (one
``mj_ray`` per ray in Python, one scipy least-squares fit per pair), and at scale the culled scan (k-d tree,
nearby scenes) is the full ring's bit for bit on crowds, and the graph pairs' scan gives the full scan's
hits, detections and measurements of those pairs. Unlabelled returns (``association="gated"``) are in
``tests/test_association.py``."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy.optimize import least_squares

from estimator.measurements import Measurements
from estimator.models import wrap_angle
from sim.compose import RunOptions, Setup, localization_pairs, make_sensors, resolve
from sim.plants.mujoco import config
from sim.plants.mujoco import scene as mp
from sim.plants.mujoco.physics import Physics
from sim.plants.mujoco.plant import MujocoPlant
from sim.scenario import PlantConfig, load_scenario
from sim.scenario.schema import revise
from sim.sensors.compass import Compass
from sim.sensors.gps import LeaderGps
from sim.sensors.lidar import LidarSensor
from sim.sensors.lidar_detection import detect_robots
from sim.sensors.lidar_rays import LIDAR_GROUPS, Lidar, visible_groups
from sim.sensors.suite import SensorSuite
from tests.conftest import PAPER10_REFERENCE, SCENARIOS, mujoco_plant

RAYS, MAX_RANGE = PlantConfig().lidar_rays, PlantConfig().lidar_max_range  # the scenario's defaults

DT = 0.1  # [s]
LEADERS = np.array([0, 1, 2])
PAPER10_PAIRS = np.array([[3, 0], [4, 1], [5, 2], [6, 3], [7, 8], [8, 4], [9, 5], [9, 6], [9, 7]])  # rows


def lidar_sensor(physics, pairs, range_std=0.0, azimuth_std=0.0, rng=None, compass_std=None, **overrides):
    """A LidarSensor with the scenario's ``[plant]`` defaults unless overridden; its compass has a generator of
    its own (as ``make_sensors`` gives it), σ ``compass_std`` (the scenario's default: exact)."""
    p = PlantConfig()
    std = p.compass_std if compass_std is None else compass_std
    kw = dict(rays=p.lidar_rays, max_range=p.lidar_max_range, min_hits=p.lidar_min_hits,
              all_detections=p.all_detections, compass=Compass(physics, std, np.random.default_rng(99)),
              frame="world")  # fmt: skip
    kw.update(overrides)
    rng = np.random.default_rng(0) if rng is None else rng
    return LidarSensor(physics, pairs, range_std=range_std, azimuth_std=azimuth_std, rng=rng, **kw)


def plant(r0, robot="diffdrive", heading=0.0, arena="floor") -> MujocoPlant:
    return mujoco_plant(r0, dt=DT, robot=robot, initial_heading=heading, arena=arena)


def sensor(p: MujocoPlant, pairs=None, std=(0.0, 0.0), seed=1, **kw) -> LidarSensor:
    n = p.n_robots
    if pairs is None:
        pairs = np.array([(i, j) for i in range(n) for j in range(n) if i != j])
    return lidar_sensor(p.physics, pairs, std[0], std[1], np.random.default_rng(seed), **kw)


def suite(p: MujocoPlant, lidar: LidarSensor, period_steps: int, gps_std: float = 0.0) -> SensorSuite:
    return SensorSuite(LeaderGps(LEADERS, gps_std=gps_std, rng=lidar._rng), lidar, period_steps, None)


def truth(p: MujocoPlant, observer: np.ndarray, target: np.ndarray) -> np.ndarray:
    d = p.r[target] - p.r[observer]
    return np.column_stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0])])


@pytest.mark.parametrize("robot", config.ROBOTS)
@pytest.mark.parametrize(
    ("distance", "azimuth", "heading"),
    [(1.0, 0.0, 0.0), (4.0, 0.7, 0.3), (7.5, -2.0, 1.2), (12.0, 3.1, -0.4), (3.0, -np.pi + 0.002, 2.5)],
)
def test_robot_at_known_distance_and_bearing_is_measured_within_2cm_and_0_01rad(robot, distance, azimuth, heading):
    """Before noise: the circle fit through the chassis hits gives the centre (the target's control point)."""
    observer = np.array([1.0, 2.0])
    target = observer + distance * np.array([np.cos(azimuth), np.sin(azimuth)])
    p = plant([observer, target], robot=robot, heading=np.array([heading, -1.0]))
    rel = sensor(p).relative()
    assert_array_equal(rel.observer, [0, 1]) and assert_array_equal(rel.target, [1, 0])
    z = truth(p, rel.observer, rel.target)
    assert np.all(np.abs(rel.z[:, 0] - z[:, 0]) < 0.02)
    assert np.all(np.abs(wrap_angle(rel.z[:, 1] - z[:, 1])) < 0.01)
    # and in fact far better: only floating point, the wheels' sinking and the chassis' sub-milliradian tilt
    assert np.all(np.abs(rel.z[:, 0] - z[:, 0]) < 1e-4) and np.all(np.abs(wrap_angle(rel.z[:, 1] - z[:, 1])) < 1e-4)
    assert abs(rel.z[0, 1] - wrap_angle(np.array(azimuth))) < 1e-3  # world frame, whatever the heading


def test_a_robot_hidden_behind_another_yields_no_measurement() -> None:
    p = plant([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0], [6.0, 2.5]])
    s = sensor(p)
    rel = s.relative()
    seen = set(zip(rel.observer.tolist(), rel.target.tolist(), strict=True))
    assert (0, 1) in seen and (0, 2) not in seen and (2, 0) not in seen  # 1 stands between 0 and 2
    assert (0, 3) in seen  # off the line of sight: visible
    # a partly hidden robot is still measured accurately from the arc it shows
    q = plant([[0.0, 0.0], [3.0, 0.0], [6.0, 0.7]])
    rel = sensor(q).relative()
    (m,) = np.flatnonzero((rel.observer == 0) & (rel.target == 2))
    found = sensor(q).lidar.scan()
    assert 2 <= np.count_nonzero(q.physics.geom_robot[np.maximum(found.geom[0], 0)] == 2) < 10
    assert_allclose(rel.z[m], truth(q, np.array([0]), np.array([2]))[0], atol=1e-4)


def test_targets_beyond_range_or_with_too_few_hits_are_not_reported() -> None:
    p = plant([[0.0, 0.0], [8.0, 0.0], [0.0, 25.0]])
    rel = sensor(p, max_range=20.0).relative()
    assert {(0, 1), (1, 0)} <= set(zip(rel.observer.tolist(), rel.target.tolist(), strict=True))
    assert 2 not in rel.target and 2 not in rel.observer  # 25 m and 26.2 m: out of range
    # at 8 m a 0.3 m cylinder spans 4.3 degrees: 4 or 5 of 360 rays; demanding 6 hides it
    assert len(sensor(p, max_range=20.0, min_hits=6).relative()) == 0


def test_no_robot_ever_detects_a_wheel_or_caster() -> None:
    # rays tilted down from the lidar pass through the robot's own wheels (0.6 rad) and its neighbour's
    # (0.2 rad, 0.8 m away)
    p = plant([[0.0, 0.0], [0.8, 0.0]], heading=np.array([np.pi, 0.0]))  # axles facing each other
    m, physics = p.physics.model, p.physics
    wheel = m.geom_group == mp.WHEEL_GROUP
    robot_of_geom = np.searchsorted(physics.base_body, m.body_rootid[m.geom_bodyid], side="right") - 1  # world: -1
    all_groups = visible_groups(mp.OBSTACLE_GROUP, mp.BODY_GROUP, mp.WHEEL_GROUP)
    for elevation, whose in ((-0.6, "own"), (-0.2, "other")):
        tilted = {"rays": 720, "max_range": 5.0, "elevation": elevation}
        masked, unmasked = Lidar(physics, **tilted).scan(), Lidar(physics, geomgroup=all_groups, **tilted).scan()
        for i in range(2):
            hits = unmasked.geom[i][unmasked.geom[i] >= 0]
            owner = i if whose == "own" else 1 - i  # bodyexclude covers the base, not its child wheels
            assert np.any(wheel[hits] & (robot_of_geom[hits] == owner)), f"the ring must reach {whose} wheels"
        assert not np.any(wheel[masked.geom[masked.geom >= 0]])
    # and in an ordinary 10-robot scan every hit is another robot's chassis
    q = plant(PAPER10_REFERENCE, heading=np.linspace(0, 6, 10))
    scan = Lidar(q.physics, RAYS, MAX_RANGE).scan()
    observer, ray = np.nonzero(scan.geom >= 0)
    target = q.physics.geom_robot[scan.geom[observer, ray]]
    assert observer.size > 0 and np.all(target >= 0) and np.all(target != observer)


def reference_scan(physics: Physics, rays: int, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Test-only: one mj_ray per ray, in Python."""
    m, d = physics.model, physics.data
    n = physics.n_robots
    dist, geom = np.full((n, rays), -1.0), np.full((n, rays), -1, dtype=np.int32)
    gid = np.zeros(1, dtype=np.int32)
    for i in range(n):
        site = physics.lidar_site[i]
        rot = d.site_xmat[site].reshape(3, 3)
        for k in range(rays):
            a = 2 * np.pi * k / rays
            vec = rot @ np.array([np.cos(a), np.sin(a), 0.0])
            x = mujoco.mj_ray(m, d, d.site_xpos[site], vec, LIDAR_GROUPS, 1, int(physics.base_body[i]), gid)
            if 0 <= x <= max_range:
                dist[i, k], geom[i, k] = x, gid[0]
    return dist, geom


def reference_centres(dist, geom, geom_robot, radius, rays, min_hits):
    """Test-only: group hits per (observer, target) in Python, fit each circle with scipy."""
    out = {}
    for i in range(dist.shape[0]):
        for j in sorted(set(geom_robot[geom[i][geom[i] >= 0]].tolist()) - {-1}):
            k = np.flatnonzero((geom[i] >= 0) & (geom_robot[np.maximum(geom[i], 0)] == j))
            if k.size < min_hits:
                continue
            a = 2 * np.pi * k / rays
            pts = dist[i, k, None] * np.column_stack([np.cos(a), np.sin(a)])
            mean = pts.mean(axis=0)
            start = mean + radius * mean / np.linalg.norm(mean)
            fit = least_squares(lambda c, pts=pts: np.linalg.norm(pts - c, axis=1) - radius, start, xtol=1e-14,
                                ftol=1e-14, gtol=1e-14)  # fmt: skip
            out[(i, j)] = fit.x
    return out


@pytest.mark.parametrize("arena", config.ARENAS)
def test_vectorised_scan_and_detector_agree_with_a_slow_reference(arena: str) -> None:
    rng = np.random.default_rng(8)
    p = plant(PAPER10_REFERENCE, heading=rng.uniform(-np.pi, np.pi, 10), arena=arena)
    for _ in range(3):  # move a little, so the robots are not all level and at rest
        p.step(rng.normal(0.0, 0.5, (10, 2)))
    rays, max_range = 360, 20.0
    dist, geom = reference_scan(p.physics, rays, max_range)
    for cull in (True, False):
        scan = Lidar(p.physics, rays, max_range, cull=cull).scan()
        assert_array_equal(scan.geom, geom)
        assert_allclose(scan.dist, dist, rtol=0, atol=1e-12)
    assert np.count_nonzero(geom >= 0) > 100
    found = detect_robots(scan, p.physics.geom_robot, p.physics.chassis_radius, min_hits=2)
    expected = reference_centres(dist, geom, p.physics.geom_robot, p.physics.chassis_radius, rays, 2)
    assert list(zip(found.observer.tolist(), found.target.tolist(), strict=True)) == sorted(expected)
    assert_allclose(found.centre, np.array([expected[k] for k in sorted(expected)]), atol=1e-9)


def test_sensor_contract_graph_pairs_period_gps_and_noise() -> None:
    p = plant(PAPER10_REFERENCE, heading=0.4)
    lidar = lidar_sensor(p.physics, PAPER10_PAIRS)
    s = suite(p, lidar, 2)
    first = s.measure(0, p.r, p.v)
    assert isinstance(first, Measurements)
    assert_array_equal(first.gps_r, p.r[LEADERS]) and not hasattr(first, "gps_v")
    assert s.measure(1, p.r, p.v).relative is None  # every 2nd step
    rel = first.relative
    pairs = sorted(zip(rel.observer.tolist(), rel.target.tolist(), strict=True))
    assert pairs == sorted(map(tuple, PAPER10_PAIRS.tolist()))
    assert_allclose(rel.z, truth(p, rel.observer, rel.target), atol=1e-4)
    assert s.stats() == {"lidar_scans": 1, "lidar_missed_pairs": 0, "lidar_missed_fraction": 0.0}
    every = lidar_sensor(p.physics, PAPER10_PAIRS, all_detections=True)
    assert len(every.relative()) > 3 * len(rel)

    # noise: N(0, σ²) on range and azimuth, from the injected generator only
    sigma = np.array([0.03, 0.01])
    noisy = [lidar_sensor(p.physics, PAPER10_PAIRS, *sigma, np.random.default_rng(7)) for _ in range(2)]
    first = noisy[0].relative().z
    assert_array_equal(noisy[1].relative().z, first)  # same seed, same noise
    draws = np.array([first - rel.z] + [noisy[0].relative().z - rel.z for _ in range(199)])  # (200, 9, 2)
    draws[..., 1] = wrap_angle(draws[..., 1])
    # 1800 draws per component: the sample std is within 5% of σ with probability > 0.99 (fixed seed)
    assert_allclose(draws.reshape(-1, 2).std(axis=0), sigma, rtol=0.05)
    assert np.all(np.abs(draws.reshape(-1, 2).mean(axis=0)) < 3 * sigma / np.sqrt(1800))


def test_azimuth_is_world_frame_bearing_plus_heading_and_compass_noise_enters() -> None:
    r0 = np.array([[0.0, 0.0], [4.0, 3.0]])
    z = [sensor(plant(r0, heading=h)).relative().z for h in (0.0, 1.0, -2.5)]
    assert_allclose(z[0], z[1], atol=1e-4) and assert_allclose(z[0], z[2], atol=1e-4)
    p = plant(r0)
    clean, noisy = sensor(p).relative().z, sensor(p, compass_std=0.05, seed=3).relative().z
    assert_allclose(noisy[:, 0], clean[:, 0]) and np.all(np.abs(noisy[:, 1] - clean[:, 1]) > 1e-4)


def test_the_build_seam_reads_the_noise_and_plant_sections() -> None:
    base = load_scenario(SCENARIOS / "paper10_mujoco.toml")
    plant_config = PlantConfig(kind="mujoco", lidar_rate_hz=5.0, lidar_rays=720, lidar_max_range=12.0,
                               lidar_min_hits=3, all_detections=True, compass_std=0.002)  # fmt: skip
    scenario = revise(base, plant=plant_config, noise=dataclasses.replace(base.noise, gps_std=0.2))
    setup = Setup.from_scenario(scenario)
    p = plant(PAPER10_REFERENCE)
    s = make_sensors(resolve(setup), p, np.random.default_rng(0))
    lidar = s.relative
    assert (s.period_steps, lidar.lidar.rays, lidar.lidar.max_range, lidar.min_hits, lidar.all_detections) == (
        2, 720, 12.0, 3, True)  # fmt: skip
    assert_allclose(lidar.std, [0.03, 0.01]) and s.gps.gps_std == 0.2 and lidar.compass.std == 0.002
    assert lidar.association == "gated" and lidar.truth_log is not None  # the MuJoCo default (no [sensor] key)
    assert s.encoders is None and lidar.frame == "world"  # the double-integrator model
    assert_array_equal(np.argwhere(lidar._wanted.reshape(10, 10)), sorted(map(tuple, localization_pairs(setup))))
    quiet = make_sensors(resolve(setup, RunOptions(noise=False)), p, np.random.default_rng(0))
    assert_array_equal(quiet.relative.std, 0.0) and quiet.gps.gps_std == 0.0 and quiet.relative.compass.std == 0.0
    sensor_section = dataclasses.replace(scenario.sensor, association="oracle")
    oracle = make_sensors(resolve(Setup.from_scenario(revise(scenario, sensor=sensor_section))), p,
                          np.random.default_rng(0))  # fmt: skip
    assert oracle.relative.association == "oracle" and oracle.relative.truth_log is None


def crowded_plant(robot: str, arena: str, n: int = 120, seed: int = 3) -> MujocoPlant:
    """``n`` robots on a jittered 1.6-m lattice (closer than any generated formation), random headings,
    moved a few steps so they are not level and at rest."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * 1.6
    r0 = grid + rng.uniform(-0.15, 0.15, grid.shape)
    p = plant(r0, robot=robot, heading=rng.uniform(-np.pi, np.pi, n), arena=arena)
    for _ in range(2):
        p.step(rng.normal(0.0, 0.5, (n, 2)))
    return p


@pytest.mark.parametrize(("robot", "arena", "n"), [("diffdrive", "walled", 120), ("omni", "floor", 120),
                                                   ("diffdrive", "walled", 40)])  # fmt: skip
def test_kd_tree_culled_scan_equals_the_full_ring_bit_for_bit_in_a_crowd(robot: str, arena: str, n: int) -> None:
    # 120 robots take the k-d tree, 40 the dense distances (DENSE_ROBOTS); rays into nearby scenes or the
    # composed scene
    p = crowded_plant(robot, arena, n)
    for max_range in (20.0, 4.0):  # most robots in range, and a few
        full = Lidar(p.physics, RAYS, max_range, cull=False).scan()
        for nearby in (True, False):
            culled = Lidar(p.physics, RAYS, max_range, nearby=nearby).scan()
            assert_array_equal(culled.geom, full.geom)
            assert_array_equal(culled.dist, full.dist)  # bit for bit: the same mj_multiRay arithmetic per ray
        assert np.count_nonzero(full.geom >= 0) > 20 * p.n_robots
        if arena == "walled" and max_range > 10:  # the walls (10 m away) are hit too, and are not robots
            assert np.any((full.geom >= 0) & (p.physics.geom_robot[np.maximum(full.geom, 0)] < 0))


def test_scan_of_graph_pairs_gives_their_hits_and_detections_exactly() -> None:
    p = crowded_plant("diffdrive", "walled")
    n, rng = p.n_robots, np.random.default_rng(5)
    pairs = np.array(sorted({(int(i), int(j)) for i, j in rng.integers(0, n, (400, 2)) if i != j}))
    full = Lidar(p.physics, RAYS, MAX_RANGE).scan()
    partial = Lidar(p.physics, RAYS, MAX_RANGE).scan(pairs)
    assert_array_equal(Lidar(p.physics, RAYS, MAX_RANGE, nearby=False).scan(pairs).dist, partial.dist)
    # candidates(pairs), by brute force: each pair's target chassis within range + its bounding sphere
    lidar, d = Lidar(p.physics, RAYS, MAX_RANGE), p.physics.data
    chassis = p.physics.chassis_geom[pairs[:, 1]]
    gap = np.linalg.norm(d.geom_xpos[chassis] - d.site_xpos[p.physics.lidar_site][pairs[:, 0]], axis=1)
    near = gap <= MAX_RANGE + p.physics.model.geom_rbound[p.physics.chassis_geom].max() + 1e-9
    want = sorted(zip(pairs[near, 0].tolist(), chassis[near].tolist(), strict=True))
    got_robot, got_geom = lidar.candidates(pairs)
    assert list(zip(got_robot.tolist(), got_geom.tolist(), strict=True)) == want and len(want) > 0
    wanted = np.zeros((n, n), dtype=bool)
    wanted[pairs[:, 0], pairs[:, 1]] = True
    target = np.append(p.physics.geom_robot, -1)[full.geom]  # -1: a miss or a wall
    on_wanted = (target >= 0) & wanted[np.arange(n)[:, None], np.maximum(target, 0)]
    assert np.count_nonzero(on_wanted) > 500
    assert_array_equal(partial.geom[on_wanted], full.geom[on_wanted])
    assert_array_equal(partial.dist[on_wanted], full.dist[on_wanted])
    assert np.count_nonzero(partial.dist >= 0) < 0.5 * np.count_nonzero(full.dist >= 0)  # fewer rays cast
    radius = p.physics.chassis_radius
    a, b = (detect_robots(s, p.physics.geom_robot, radius) for s in (full, partial))
    keep_a, keep_b = wanted[a.observer, a.target], wanted[b.observer, b.target]
    for field in ("observer", "target", "centre", "hits"):
        assert_array_equal(getattr(b, field)[keep_b], getattr(a, field)[keep_a])
    # and the sensor's measurements are those of a sensor that casts the whole ring
    partial_sensor, whole_sensor = sensor(p, pairs, std=(0.03, 0.01)), sensor(p, pairs, std=(0.03, 0.01))
    whole_sensor.lidar.cull = False
    za, zb = partial_sensor.relative(), whole_sensor.relative()
    assert_array_equal(za.observer, zb.observer)
    assert_array_equal(za.z, zb.z)
    assert_array_equal(partial_sensor.world_hits(), whole_sensor.world_hits())  # the recording sees every ray


def test_noise_above_64_robots_is_one_draw_per_graph_pair_with_the_stated_std() -> None:
    p = crowded_plant("omni", "floor", n=100)
    d = np.linalg.norm(p.r[:, None] - p.r[None], axis=-1)
    pairs = np.argwhere((d > 0) & (d < 2.5))  # first-ring neighbours: all detected
    noisy, exact = sensor(p, pairs, std=(0.03, 0.01), seed=4), sensor(p, pairs)
    a, b = noisy.relative(), exact.relative()
    assert_array_equal(a.observer, b.observer)
    assert a.z.shape[0] > 300
    residual = a.z - b.z
    residual[:, 1] = wrap_angle(residual[:, 1])
    # the sample std of M draws lies within 15% of sigma with probability > 0.99 for M > 300
    assert_allclose(residual.std(axis=0), [0.03, 0.01], rtol=0.15)
    # the stream holds one row per graph pair (not per ordered pair of robots): the next draw is aligned
    rng = np.random.default_rng(4)
    rng.normal(size=(len({tuple(q) for q in pairs.tolist()}), 2))  # (the compass draws from its own)
    assert noisy._rng.normal() == rng.normal()
