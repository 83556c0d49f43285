"""The roles' colours, shared by the map (``sim/viz/recording.py``), the figures and the MuJoCo scene.

Dependency-free on purpose: the scene (``sim/scenario/build.py`` hands it to the MuJoCo plant) imports it
without importing rerun or matplotlib. RGB, 0-255.
"""

LEADER = (214, 39, 40)  # matplotlib's tab:red
FOLLOWER = (31, 119, 180)  # tab:blue


def role_rgba(is_leader, alpha: float = 1.0) -> list[tuple[float, float, float, float]]:
    """MuJoCo ``rgba`` (0-1) of each robot from a sequence of booleans (True: a leader)."""
    return [(*(c / 255.0 for c in (LEADER if lead else FOLLOWER)), alpha) for lead in is_leader]
