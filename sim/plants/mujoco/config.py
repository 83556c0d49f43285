"""The MuJoCo plant's own configuration: the robots and arenas of ``models/`` and the ``[plant]`` section.

It lives with the plant (not with the scenario) so that importing the plant does not import the scenario
schema and, through it, every filter; the scenario's dataclass (``sim/scenario/config.py``) takes it as its
``plant`` section and the schema reads it. Dependency-free: it imports neither mujoco nor numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

ROBOTS = ("diffdrive", "omni")  # folders of models/ (sim/plants/mujoco/scene.py)
ARENAS = ("floor", "walled")  # files of models/arenas/


@dataclass(frozen=True)
class PlantConfig:
    """Which plant is simulated, and for ``kind = "mujoco"`` the robot, its rates and its lidar.

    The keys after ``kind`` only matter for the MuJoCo plant (``sim/plants/mujoco/``, ``sim/sensors/lidar.py``);
    with it the lidar period ``1 / lidar_rate_hz`` takes the place of ``noise.measurement_period``.

    Attributes
    ----------
    kind : str
        ``"point"`` (the paper's ideal double integrator) or ``"mujoco"``.
    robot : str
        ``"diffdrive"`` (differential drive, look-ahead point controlled) or ``"omni"`` (holonomic base).
    arena : str
        ``"floor"`` (unbounded floor) or ``"walled"`` (the floor fenced around the paper10 workspace).
    physics_rate_hz : float
        Physics rate, in Hz (timestep ``1 / physics_rate_hz``).
    control_rate_hz : float
        Drive-loop rate, in Hz; ``time.dt * control_rate_hz`` and ``physics_rate_hz / control_rate_hz`` must be
        integers.
    lidar_rate_hz : float
        Lidar scans per second, in Hz; ``1 / lidar_rate_hz`` must be an integer multiple of ``time.dt``.
    lidar_rays : int
        Rays per scan (a ring; angular resolution ``2π / lidar_rays``).
    lidar_max_range : float
        Longest lidar return, in metres.
    lidar_min_hits : int
        Rays that must hit a robot for it to be measured (>= 2: the circle fit needs two points).
    all_detections : bool
        Report every robot the lidars detect, not only the localization graph's pairs.
    initial_heading : float
        Heading of every robot at t = 0, in radians (x axis of the robot from the world x axis).
    compass_std : float
        Standard deviation of the heading reading that turns a body-frame bearing into a world-frame
        azimuth, in radians (0: exact).
    """

    kind: str = "point"
    robot: str = "diffdrive"
    arena: str = "floor"
    physics_rate_hz: float = 500.0
    control_rate_hz: float = 50.0
    lidar_rate_hz: float = 10.0
    lidar_rays: int = 360
    lidar_max_range: float = 20.0
    lidar_min_hits: int = 2
    all_detections: bool = False
    initial_heading: float = 0.0
    compass_std: float = 0.0
