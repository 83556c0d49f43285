"""The MuJoCo drives steer with what the robot believes, not with the physics' truth (issue 26).

``MujocoPlant.step(u, heading=h)``: the diffdrive drive's wheel commands are a function of the commands ``u``,
the heading belief ``h`` propagated with the gyros, the wheel encoders and its own state only; a belief error
``Δ`` rotates the realised motion by ``-Δ`` (``p̈ = R(-Δ) a``, ``sim/plants/mujoco/drive.py``); with an exact
belief the drive is the drive of before, computed here the long way. The omni drive compensates its damping
at its own model's velocity. The episode loop always hands a belief to a MuJoCo plant whose estimator
works from sensor readings.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from estimator.diffdrive import DiffDriveGeometry, body_rates, to_body, wheel_speeds
from sim.plants.mujoco.drive import DiffDriveDrive
from sim.plants.mujoco.physics import Physics
from tests.conftest import PAPER10_REFERENCE, mujoco_plant

GEOMETRY = DiffDriveGeometry(wheel_radius=0.1, track=0.42, lookahead=0.15, max_wheel_speed=20.0)
R0 = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0], [6.0, 1.5]])


def rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def commands(rng: np.random.Generator, steps: int, n: int) -> list[np.ndarray]:
    """Gentle, then violent enough for the torque band and the wheel speed limit to cut in."""
    return [rng.normal(0.0, scale, (n, 2)) for scale in [0.4] * (steps - 8) + [8.0] * 4 + [40.0] * 4]


def controls_per_tick(plant) -> list[np.ndarray]:
    """Records the wheel commands of every tick (what the drive wrote before each ``advance``)."""
    physics, advance, seen = plant.physics, plant.physics.advance, []

    def recording(nstep: int) -> None:
        seen.append(physics.data.ctrl.copy())
        advance(nstep)

    physics.advance = recording
    return seen


def reference_belief_run(plant, us, beliefs, halt_at=None) -> list[np.ndarray]:
    """``plant`` stepped the long way, written here from the drive law's parts: every tick the belief is the
    step's ``beliefs[k]`` propagated with the gyros by the trapezoid, and the drive's numpy tick (itself checked
    against estimator.diffdrive's functions in test_compiled_kernels.py) is handed that heading, the wheel
    servos' setpoints and the encoders' speeds."""
    p, drive, seen = plant.physics, plant.drive, []
    drive.compiled = False
    half_h = 0.5 * drive.control_dt
    for k, u in enumerate(us):
        belief, prev = np.array(beliefs[k], dtype=np.float64), p.yaw_rates()
        for j in range(plant.rates.ticks_per_step):
            if j:
                now = p.yaw_rates()
                belief = belief + half_h * (prev + now)
                prev = now
            ctrl = drive._tick_numpy(u, belief, p.wheel_setpoints(), p.wheel_speeds())
            p.set_controls(ctrl)
            seen.append(p.data.ctrl.copy())
            p.advance(plant.rates.physics_per_tick)
    return seen


def same_bits(x, y) -> bool:
    x, y = np.asarray(x), np.asarray(y)
    return x.shape == y.shape and x.tobytes() == y.tobytes()


# ---- (a) guard: no exact heading reaches the drive ---------------------------------------------------------


@pytest.mark.parametrize("compiled", [True, False])
def test_the_wheel_commands_do_not_depend_on_the_physics_heading(compiled, monkeypatch):
    """Two identical plants stepped with the same beliefs; in the second, every way the drive could read the
    physics' yaw is garbled (``Physics.headings`` returns noise, and the compiled tick's quaternion columns
    point at other sensors). The wheel commands of every tick, and so the whole physics, stay the same bits:
    they are a function of (u, belief, gyro, wheel encoders, the drive's own state)."""
    rng = np.random.default_rng(7)
    honest, garbled = (mujoco_plant(R0, initial_heading=np.linspace(-2.0, 2.5, 5)) for _ in range(2))
    for plant in (honest, garbled):
        plant.drive.compiled = compiled
    us = commands(rng, 20, R0.shape[0])
    beliefs = []  # the loop's belief at each step: here a fixed bias on the true yaw
    ticks = [controls_per_tick(p) for p in (honest, garbled)]
    for u in us:
        beliefs.append(honest.physics.headings() + 0.05)
        honest.step(u, heading=beliefs[-1])
    exact_honest = mujoco_plant(R0, initial_heading=np.linspace(-2.0, 2.5, 5))  # stepped before the garbling
    exact_honest.drive.compiled = compiled
    exact_honest.step(us[0])
    garbage = np.random.default_rng(0)
    layout = Physics.drive_layout
    monkeypatch.setattr(Physics, "headings", lambda self: garbage.uniform(-np.pi, np.pi, self.n_robots))

    def garbled_layout(self):
        sd, left, right, *rest = layout(self)
        return (sd, np.roll(left, 1, axis=1), np.roll(right, 2, axis=1), *rest)  # other robots' quaternions

    monkeypatch.setattr(Physics, "drive_layout", garbled_layout)
    for k, u in enumerate(us):
        garbled.step(u, heading=beliefs[k])
    assert len(ticks[0]) == 20 * honest.rates.ticks_per_step
    assert all(same_bits(a, b) for a, b in zip(*ticks, strict=True))
    assert same_bits(honest.physics.data.qpos, garbled.physics.data.qpos)
    assert honest.drive.speed_saturated_ticks.sum() > 0 and honest.drive.torque_saturated_ticks.sum() > 0
    # the garbling bites: the exact-heading drive (step(u), which reads the yaw) does see it
    exact_garbled = mujoco_plant(R0, initial_heading=np.linspace(-2.0, 2.5, 5))
    exact_garbled.drive.compiled = compiled
    exact_garbled.step(us[0])
    assert np.abs(exact_honest.physics.data.ctrl - exact_garbled.physics.data.ctrl).max() > 1.0


def test_a_halted_robot_and_the_others_steer_with_the_belief_too(monkeypatch):
    """While a robot is halted the plant ticks the long way (numpy) for everyone: still no physics yaw."""
    plants = [mujoco_plant(R0) for _ in range(2)]
    for p in plants:
        p.halt(np.array([2]))
    us = commands(np.random.default_rng(3), 10, R0.shape[0])[:8]
    beliefs = []
    ticks = [controls_per_tick(p) for p in plants]
    for u in us:
        beliefs.append(plants[0].physics.headings() - 0.1)
        plants[0].step(u, heading=beliefs[-1])
    monkeypatch.setattr(Physics, "headings", lambda self: np.full(self.n_robots, np.nan))
    for u, h in zip(us, beliefs, strict=True):
        plants[1].step(u, heading=h)
    assert all(same_bits(a, b) for a, b in zip(*ticks, strict=True))
    assert np.linalg.norm(plants[0].r[2] - R0[2]) < 0.01


def test_the_same_belief_on_robots_turned_differently_gives_the_same_commands():
    """ctrl depends on the belief, not on the true heading: robots at rest facing 0 and 1.2 rad, both told
    they face 0.3 rad, get the same wheel commands at every tick (their bodies then move alike in their own
    frames, so their encoders and gyros agree up to the physics' rounding)."""
    a, b = (mujoco_plant(R0[:1], initial_heading=th) for th in (0.0, 1.2))
    ticks = [controls_per_tick(p) for p in (a, b)]
    u = np.array([[0.6, -0.2]])
    start = [p.physics.headings() for p in (a, b)]
    for _ in range(5):
        for p, yaw0 in zip((a, b), start, strict=True):  # each believes it faced 0.3 at the start
            p.step(u, heading=0.3 + (p.physics.headings() - yaw0))
    assert same_bits(ticks[0][0], ticks[1][0])  # the first tick: (u, belief, zero wheels) only
    assert_allclose(np.array(ticks[0]), np.array(ticks[1]), rtol=1e-7, atol=1e-7)


# ---- (b) a belief error rotates the realised motion --------------------------------------------------------


def test_the_drive_law_with_a_belief_error_realises_the_rotated_acceleration():
    """Closed form (drive.py): with belief θ + Δ and setpoints at the drive's targets (no anchor correction),
    the wheel accelerations give the look-ahead point ``p̈ = (v̇ - bω²) e1(θ) + (vω + bω̇) e2(θ) = R(-Δ) a``."""
    rng = np.random.default_rng(1)
    n, b, h = 300, GEOMETRY.lookahead, 0.02
    theta, delta = rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.5, 0.5, n)
    a, pdot = rng.normal(0.0, 1.0, (n, 2)), rng.normal(0.0, 0.3, (n, 2))  # within the wheel speed limit
    drive = DiffDriveDrive(GEOMETRY, h, pdot, compiled=False)
    belief = theta + delta
    v, side = to_body(pdot, np.cos(belief), np.sin(belief))
    setpoints = wheel_speeds(v, side / b, GEOMETRY)  # what the drive targets at its belief
    accel = drive.tick(a, belief, setpoints, setpoints)
    v, omega = body_rates(setpoints, GEOMETRY)
    v_dot, omega_dot = body_rates(accel, GEOMETRY)  # the wheel map is linear: rates of the rates
    e1 = np.column_stack([np.cos(theta), np.sin(theta)])
    e2 = np.column_stack([-np.sin(theta), np.cos(theta)])
    p_ddot = (v_dot - b * omega**2)[:, None] * e1 + (v * omega + b * omega_dot)[:, None] * e2
    want = np.einsum("nij,nj->ni", np.stack([rotation(-d) for d in delta]), a)
    assert_allclose(p_ddot, want, atol=1e-12)
    assert np.abs(p_ddot - a).max() > 0.1  # the error is not nothing


@pytest.mark.parametrize("delta", [0.1, -0.25])
def test_a_heading_bias_rotates_the_realised_trajectory_by_minus_the_bias(delta):
    """Robot A faces 0 and believes its true yaw; robot B faces -Δ and believes its true yaw + Δ. Both get the
    same world-frame commands. B's drive sees A's inputs at every tick, so B moves as A rotated by -Δ about the
    start (finite differences: its realised accelerations are A's rotated by -Δ), and A itself realises the
    commands: B realises them rotated by -Δ. The gyro keeps B's belief error at Δ between the steps' beliefs."""
    a, b = mujoco_plant(R0[:1], initial_heading=0.0), mujoco_plant(R0[:1], initial_heading=-delta)
    t = 0.1 * np.arange(40)
    us = np.column_stack([0.5 * np.cos(0.8 * t), 0.3 + 0.4 * np.sin(1.1 * t)])[:, None, :]  # a turning path
    ra, rb, va, vb = [a.r[0]], [b.r[0]], [a.v[0]], [b.v[0]]
    for u in us:
        a.step(u, heading=a.physics.headings())
        b.step(u, heading=b.physics.headings() + delta)
        ra.append(a.r[0]), rb.append(b.r[0]), va.append(a.v[0]), vb.append(b.v[0])
    ra, rb, va, vb = map(np.array, (ra, rb, va, vb))
    turn = rotation(-delta)
    # about each one's start (the 0.1-s settle at construction is not quite isotropic: 1e-5 m)
    assert_allclose(rb - rb[0], (ra - ra[0]) @ turn.T, atol=3e-5)
    acc_a, acc_b = np.diff(va, axis=0) / 0.1, np.diff(vb, axis=0) / 0.1
    assert_allclose(acc_b[1:], acc_a[1:] @ turn.T, atol=2e-4)  # (the first: from the settle)
    # A realises the commands (within the wheel servos' lag, τ ≈ 7 ms), B their rotation by -Δ
    v_cmd = np.cumsum(us[:, 0], axis=0) * 0.1
    lag = 0.02 * np.abs(us[:, 0]).max()
    assert np.abs(va[1:] - v_cmd).max() < lag
    assert np.abs(vb[1:] - v_cmd @ turn.T).max() < lag
    assert np.abs(vb[1:] - v_cmd).max() > 0.5 * abs(delta) * np.abs(v_cmd).max()
    for p, bias in ((a, 0.0), (b, delta)):  # the gyro carried the belief along: its error stays the bias
        d = p.drive
        at_end = d.belief + d._half_h * (d._yaw_prev + p.physics.yaw_rates())  # one tick on, to the step's end
        assert abs(at_end[0] - p.physics.headings()[0] - bias) < 1e-4


# ---- (c) an exact belief: the drive of before --------------------------------------------------------------


@pytest.mark.parametrize("compiled", [True, False])
def test_the_plant_with_a_belief_is_the_long_way_round_bit_for_bit(compiled):
    """``step(u, heading=h)``, compiled or in numpy, including the ticks the wheel speed limit hands back to
    numpy after the compiled one propagated the belief, equals the drive of this test: the numpy tick handed
    the trapezoid-propagated belief, tick by tick. The beliefs are noisy readings of the yaw."""
    rng = np.random.default_rng(5)
    r0 = R0
    plant, ref = (mujoco_plant(r0, initial_heading=np.linspace(-3.0, 3.0, 5)) for _ in range(2))
    plant.drive.compiled = compiled
    us = commands(rng, 20, r0.shape[0])
    beliefs = []
    got = controls_per_tick(plant)
    for u in us:
        beliefs.append(plant.physics.headings() + rng.normal(0.0, 0.02, r0.shape[0]))
        plant.step(u, heading=beliefs[-1])
    want = reference_belief_run(ref, us, beliefs)
    assert all(same_bits(x, y) for x, y in zip(got, want, strict=True))
    for name in ("qpos", "qvel", "act", "sensordata"):
        assert same_bits(getattr(plant.physics.data, name), getattr(ref.physics.data, name)), name
    assert same_bits(plant.drive.pdot_des, ref.drive.pdot_des)
    assert plant.drive.speed_saturated_ticks.sum() > 0  # the hand-back to numpy happened


def test_an_exact_belief_at_one_tick_per_step_is_the_exact_heading_drive_bit_for_bit():
    """With one drive tick per step there is nothing to propagate: a belief equal to the heading sensor's
    yaw is the exact-heading drive of before (``step(u)``), bit for bit, compiled and in numpy."""
    rng = np.random.default_rng(2)
    for compiled in (True, False):
        belief, exact = (mujoco_plant(R0, initial_heading=0.4, control_rate_hz=10.0) for _ in range(2))
        belief.drive.compiled = exact.drive.compiled = compiled
        for u in commands(rng, 15, R0.shape[0]):
            belief.step(u, heading=belief.physics.headings())
            exact.step(u)
        assert same_bits(belief.physics.data.qpos, exact.physics.data.qpos)
        assert exact.stats()["exact_heading_steps"] == 15 and "exact_heading_steps" not in belief.stats()


def test_an_exact_belief_at_five_ticks_per_step_stays_within_a_tenth_of_a_millimetre_of_the_exact_drive():
    """Between steps the gyro's trapezoid stands in for the exact yaw: driven open loop through paper10's
    formation moves (at T = 20 s, where the wheel speed limit cuts in), the two agree within 0.1 mm."""
    from sim.compose import Setup
    from sim.scenario import load_scenario
    from tests.conftest import PAPER10

    setup = Setup.from_scenario(load_scenario(PAPER10))
    _, _, a_leaders = setup.plan_for(20.0).state(0.1 * np.arange(270))
    belief, exact = (mujoco_plant(PAPER10_REFERENCE) for _ in range(2))
    drift = 0.0
    for u in setup.formation.desired_positions(a_leaders):
        belief.step(u, heading=belief.physics.headings())
        exact.step(u)
        drift = max(drift, np.abs(belief.r - exact.r).max())
    assert 0.0 < drift < 1e-4, drift
    assert max(exact.stats()["speed_saturation_fraction"]) > 0.05


# ---- the protocol ---------------------------------------------------------------------------------------


def test_heading_input_checks():
    p = mujoco_plant(R0[:2])
    with pytest.raises(ValueError, match="finite heading beliefs"):
        p.step(np.zeros((2, 2)), heading=np.zeros(3))
    with pytest.raises(ValueError, match="finite heading beliefs"):
        p.step(np.zeros((2, 2)), heading=np.array([0.0, np.nan]))
    from sim.plants.mujoco.plant import MujocoPlant
    from sim.scenario import PlantConfig

    strict = MujocoPlant(R0[:2], np.zeros((2, 2)), 0.1, 0.0, np.random.default_rng(0), PlantConfig(kind="mujoco"),
                         heading_required=True)  # fmt: skip
    with pytest.raises(ValueError, match="heading= is required"):
        strict.step(np.zeros((2, 2)))
    strict.step(np.zeros((2, 2)), heading=np.zeros(2))
    omni = mujoco_plant(R0[:2], robot="omni")
    with pytest.raises(ValueError, match="finite heading beliefs"):
        omni.step(np.zeros((2, 2)), heading=np.zeros(1))
    omni.step(np.zeros((2, 2)), heading=np.zeros(2))  # accepted, not needed
    from sim.plants.point import PointPlant

    point = PointPlant(R0[:2], np.zeros((2, 2)), 0.1, 0.0, np.random.default_rng(0))
    point.step(np.ones((2, 2)), heading=np.zeros(2))  # point masses ignore it
    assert_allclose(point.v, 0.1)


# ---- omni: its own velocity model ----------------------------------------------------------------------


def test_the_omni_drive_compensates_damping_at_its_model_velocity(monkeypatch):
    """The omni drive never reads the slides' velocities: its model ``v̂ = v0 + Σ h u`` (no push limit cut
    here) is what it compensates at, and the realised velocity follows the model within the tick's
    hold error; with a push limit cutting in, the model integrates what the applied force gives it."""
    monkeypatch.setattr(Physics, "planar_velocities", lambda self: (_ for _ in ()).throw(AssertionError("read")))
    v0 = np.array([[0.3, -0.2], [0.0, 0.5]])
    p = mujoco_plant(R0[:2], v0=v0, robot="omni")
    h = p._tick_s
    model = v0.copy()
    t = 0.1 * np.arange(50)
    for k in range(t.size):
        u = np.column_stack([np.cos(t[k] + [0.0, 1.0]), 0.5 * np.sin(0.7 * t[k] + [0.0, 2.0])])
        p.step(u, heading=np.zeros(2))
        model = model + p.rates.ticks_per_step * h * u  # (Euler per tick: the same sums to rounding)
        assert np.abs(p.v - p.omni_velocity).max() < 0.02
    assert_allclose(p.omni_velocity, model, atol=1e-12)
    assert max(p.stats()["force_saturation_fraction"]) == 0.0
    p.step(np.array([[30.0, 0.0], [0.0, 0.0]]), heading=np.zeros(2))  # 30 m/s²: past the push limit
    assert p.stats()["force_saturation_fraction"][0] > 0
    assert np.abs(p.v - p.omni_velocity).max() < 0.02  # the model knew the force was cut


# ---- the loop ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("motion_model", ["double_integrator", "unicycle"])
def test_the_episode_loop_hands_the_mujoco_plant_a_belief_every_step(motion_model, monkeypatch):
    """On the MuJoCo plant, every step of an episode whose estimator works from sensor readings carries a
    finite heading belief (the compass reading where the estimator keeps no heading); none is exact."""
    import dataclasses

    from sim.compose import RunOptions, Setup
    from sim.episode import run_episode
    from sim.plants.mujoco.plant import MujocoPlant
    from sim.scenario import load_scenario
    from tests.conftest import SCENARIOS

    scenario = load_scenario(SCENARIOS / "paper10_mujoco.toml")
    scenario = dataclasses.replace(
        scenario,
        estimator=dataclasses.replace(scenario.estimator, motion_model=motion_model),
        plant=dataclasses.replace(scenario.plant, compass_std=0.02),
    )
    seen = []
    step = MujocoPlant.step

    def recording(self, u, heading=None):
        seen.append((None if heading is None else np.array(heading), self.physics.headings()))
        return step(self, u, heading)

    monkeypatch.setattr(MujocoPlant, "step", recording)
    result = run_episode(Setup.from_scenario(scenario), RunOptions(seed=4, duration=1.0))
    assert len(seen) == result.t.size - 1 and all(h is not None for h, _ in seen)
    error = np.array([(h - yaw + np.pi) % (2 * np.pi) - np.pi for h, yaw in seen])
    assert np.isfinite(error).all() and 0.0 < np.abs(error).max() < 0.15  # compass noise σ = 0.02 rad
    assert "exact_heading_steps" not in result.plant_stats
