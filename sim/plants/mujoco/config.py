"""The MuJoCo plant's own configuration: the robots and arenas of ``models/`` and the ``[plant]`` section.

It lives with the plant (not with the scenario) so that importing the plant does not import the scenario
schema and, through it, every filter; the scenario's dataclass (``sim/scenario/config.py``) takes it as its
``plant`` section and the schema reads it. Dependency-free: it imports neither mujoco nor numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

ROBOTS = ("diffdrive", "omni")  # folders of models/ (sim/plants/mujoco/scene.py)
ARENAS = ("floor", "walled")  # files of models/arenas/

SETTLE_TIME = 0.1  # [s] simulated at the plant's construction, in one call, so the wheels are seated at t = 0

# Bounds checked with the scenario (sim/scenario/rules.py), so that no single C call runs long: Ctrl-C is only
# seen between them. Physics steps per control step, physics_rate_hz * max(time.dt, SETTLE_TIME): a drive tick
# runs its physics steps in one mj_step call, and the settle runs in one. One mj_step of paper10's ten diffdrive
# robots takes about 0.3 ms on a loaded 2-core machine (omni: 0.05 ms), so 1,000 steps (20 times the default
# 500 Hz * 0.1 s) finish in about 0.3 s; the cost grows with the robots (about 30 us per diffdrive robot).
MAX_PHYSICS_STEPS_PER_STEP = 1_000
# Rays of one lidar scan: ring_directions and every scan's arrays are (robots, rays) or (rays, 3); per ray of
# every robot a full scan keeps its distance (8 bytes), geom (4), world direction (24), ray and robot indices
# (16) and, recorded, its hit point (16 + 8) with temporaries: at most LIDAR_BYTES_PER_RAY_SCANNED, bounded in
# all by LIDAR_SCAN_BYTES (paper10_mujoco: 10 x 360 rays, 0.5 MB).
MAX_LIDAR_RAYS = 36_000  # per robot: 0.01 deg resolution (default 360, 1 deg)
LIDAR_BYTES_PER_RAY_SCANNED = 128
LIDAR_SCAN_BYTES = 512 * 2**20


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
