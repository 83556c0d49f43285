"""The robots' speed limits, read from their MJCF models (``models/<robot>/<robot>.xml``).

``cdcl check`` and ``cdcl run`` warn when the leaders' plan asks for more than a robot can do
(``sim/compose/speed.py``). The numbers come from the model files, so ``models/`` stays the one place they
live: the diffdrive's wheel servos clamp their speed setpoint to ``actrange`` [rad/s], which at the wheel
radius [m] is the robot's top speed (2 m/s, models/diffdrive/README.md). Only the robot is compiled (a few
milliseconds), never the scene of a formation.
"""

from __future__ import annotations

import functools

import mujoco

from sim.plants.mujoco.config import ROBOTS
from sim.plants.mujoco.scene import MODELS


@functools.cache
def top_speed(robot: str) -> float | None:
    """Top speed [m/s] of ``robot``'s control point on level ground, or None when its model sets none.

    ``"diffdrive"``: the wheel speed limit (the servo activation's range, rad/s) times the wheel radius; the
    control point is as fast as the axle centre when driving straight. ``"omni"``: None, a force-driven base
    on slides whose only brake is their damping (its terminal speed, 155 m/s, is no limit a plan meets).
    """
    if robot not in ROBOTS:
        raise ValueError(f"robot: expected one of {', '.join(ROBOTS)}, got {robot!r}")
    if robot != "diffdrive":
        return None
    model = mujoco.MjModel.from_xml_path(str(MODELS / robot / f"{robot}.xml"))
    wheel_speed = float(model.actuator("left_wheel").actrange[1])  # [rad/s]
    return wheel_speed * float(model.geom("left_wheel").size[0])  # [m/s]
