"""Every MJCF model compiles and steps one second without a MuJoCo warning, follows the Menagerie layout, and
has the geometry the plant and the lidar rely on (geom groups, one chassis circle, inside the ε-ball)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from sim.plants.mujoco import config
from sim.plants.mujoco import scene as mp
from sim.plants.mujoco.physics import Physics
from tests.conftest import PAPER10_REFERENCE

MODELS = mp.MODELS
SCENES = sorted(MODELS.glob("*/scene.xml"))
ROBOT_FILES = [MODELS / r / f"{r}.xml" for r in config.ROBOTS]
ARENA_FILES = [MODELS / "arenas" / f"{a}.xml" for a in config.ARENAS]
SECTION_ORDER = ("compiler", "option", "asset", "default", "worldbody", "actuator", "sensor")
EPSILON = 0.5  # [m] paper10's agent radius


def _exercise(m: mujoco.MjModel, seconds: float = 1.0) -> mujoco.MjData:
    """Step with every actuator driven at a third of its control range (sign alternating)."""
    d = mujoco.MjData(m)
    ctrl = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 1], 1.0) / 3.0
    d.ctrl[:] = ctrl * np.where(np.arange(m.nu) % 2, -1.0, 1.0)
    mujoco.mj_step(m, d, int(round(seconds / m.opt.timestep)))
    return d


def _warnings(d: mujoco.MjData) -> dict[str, int]:
    return {mujoco.mjtWarning(k).name: int(w.number) for k, w in enumerate(d.warning) if w.number}


def test_the_models_folder_has_what_the_plant_expects() -> None:
    assert {p.parent.name for p in SCENES} == set(config.ROBOTS)
    assert all(p.is_file() for p in ROBOT_FILES + ARENA_FILES)
    assert all((MODELS / r / "README.md").is_file() for r in config.ROBOTS)
    assert {p.stem for p in (MODELS / "arenas").glob("*.xml")} == set(config.ARENAS)  # the schema's choices


@pytest.mark.parametrize("path", SCENES + ARENA_FILES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_scene_compiles_and_steps_one_second_without_warnings(path: Path) -> None:
    m = mujoco.MjModel.from_xml_path(str(path))
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    d = _exercise(m)
    assert _warnings(d) == {}
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))


@pytest.mark.parametrize("arena", config.ARENAS)
@pytest.mark.parametrize("robot", config.ROBOTS)
def test_composed_ten_robot_scene_steps_one_second_without_warnings(robot: str, arena: str) -> None:
    headings = np.linspace(-np.pi, np.pi, 10, endpoint=False)
    spec = mp.compose_scene(robot, PAPER10_REFERENCE, headings, np.arange(1, 11), arena=arena, physics_rate_hz=500.0)
    m = spec.compile()
    assert m.opt.timestep == pytest.approx(0.002)
    names = [m.body(i).name for i in range(1, m.nbody)]
    assert {n.split("/")[0] for n in names} == {f"agent{i}" for i in range(1, 11)}
    d = _exercise(m)
    assert _warnings(d) == {}
    # nobody fell over or drifted: every control point is still near its start (a third of the control
    # range, alternating, is a gentle command for a second)
    physics = Physics(m, np.arange(1, 11), robot)
    physics.data.qpos[:], physics.data.qvel[:] = d.qpos, d.qvel
    physics.forward()
    assert np.all(np.linalg.norm(physics.control_points() - PAPER10_REFERENCE, axis=1) < 3.0)


@pytest.mark.parametrize("path", ROBOT_FILES + ARENA_FILES + SCENES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_menagerie_layout_sections_in_order_every_element_named(path: Path) -> None:
    root = ET.parse(path).getroot()
    tags = [child.tag for child in root if child.tag in SECTION_ORDER]
    assert tags == sorted(tags, key=SECTION_ORDER.index), f"{path.name}: sections {tags}"
    for section in ("worldbody", "actuator", "sensor", "asset"):
        for parent in root.iter(section):
            for element in parent.iter():
                if element is not parent:
                    assert element.get("name"), f"{path.name}: unnamed <{element.tag}> in <{section}>"


@pytest.mark.parametrize("robot", config.ROBOTS)
def test_robot_geometry_groups_mass_and_size(robot: str) -> None:
    m = mujoco.MjModel.from_xml_path(str(MODELS / robot / f"{robot}.xml"))
    base = m.body("base").id
    lidar_visible = [g for g in range(m.ngeom) if m.geom_group[g] in (mp.BODY_GROUP, mp.OBSTACLE_GROUP)]
    # the lidar sees exactly one geom of a robot: its chassis cylinder, on the base body
    assert [m.geom(g).name for g in lidar_visible] == ["chassis"]
    assert m.geom_type[lidar_visible[0]] == mujoco.mjtGeom.mjGEOM_CYLINDER and m.geom_bodyid[lidar_visible[0]] == base
    for g in range(m.ngeom):
        if m.geom_group[g] not in (mp.BODY_GROUP, mp.WHEEL_GROUP):
            assert not (m.geom_contype[g] or m.geom_conaffinity[g]), f"{m.geom(g).name}: decorations must not collide"
    # realistic mass, and the whole robot inside the ε-ball around its control point
    assert 10.0 <= m.body_subtreemass[base] <= 20.0
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    centre = d.site("control_point").xpos[:2]
    reach = np.linalg.norm(d.geom_xpos[:, :2] - centre, axis=1) + m.geom_rbound
    assert reach.max() < EPSILON
    # the control point and the lidar are one place on the chassis axis, at the scan height
    assert np.allclose(d.site("lidar").xpos, d.site("control_point").xpos)
    assert np.allclose(d.site("control_point").xpos[:2], d.geom("chassis").xpos[:2])
    chassis = d.geom("chassis")
    z = d.site("lidar").xpos[2]
    assert chassis.xpos[2] - m.geom("chassis").size[1] < z < chassis.xpos[2] + m.geom("chassis").size[1]
    if robot == "diffdrive":
        wheels = [m.geom(f"{side}_wheel").id for side in ("left", "right")] + [m.geom("caster").id]
        assert all(m.geom_group[g] == mp.WHEEL_GROUP and m.geom_contype[g] for g in wheels)
        # wheels and caster reach below the chassis, which never touches the floor
        assert chassis.xpos[2] - m.geom("chassis").size[1] > 0.01
