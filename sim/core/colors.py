"""The roles' colours, shared by the map (``sim/viz/recording.py``), the figures and the MuJoCo scene.

Dependency-free on purpose: the scene (``sim/compose/`` hands it to the MuJoCo plant) imports it
without importing rerun or matplotlib. RGB, 0-255.
"""

LEADER = (214, 39, 40)  # matplotlib's tab:red
FOLLOWER = (31, 119, 180)  # tab:blue


ANCHOR = (117, 0, 170)  # a dark violet: a follower with GPS and the plan (neither red nor blue)


def role_rgb(is_leader, anchor=None) -> list[tuple[int, int, int]]:
    """RGB (0-255) of each robot's role from booleans (True: a leader; ``anchor`` True: an anchor)."""
    anchor = [False] * len(is_leader) if anchor is None else anchor
    return [LEADER if lead else ANCHOR if anc else FOLLOWER for lead, anc in zip(is_leader, anchor, strict=True)]


def role_rgba(is_leader, alpha: float = 1.0, anchor=None) -> list[tuple[float, float, float, float]]:
    """MuJoCo ``rgba`` (0-1) of each robot from a sequence of booleans (True: a leader; ``anchor``: an anchor)."""
    return [(*(c / 255.0 for c in rgb), alpha) for rgb in role_rgb(is_leader, anchor)]


# matplotlib's tab10 and tab20's light variants without red, blue and grey, which mean something already
# (leaders, followers and desired paths): agents get colours nobody reads as a role
AGENT_BASE = ((255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194), (188, 189, 34),
              (23, 190, 207), (255, 187, 120), (152, 223, 138), (197, 176, 213), (196, 156, 148),
              (247, 182, 210), (219, 219, 141), (158, 218, 229))  # fmt: skip


def agent_colors(n: int):
    """(n, 3) uint8: one colour per agent row, the same on the map, in the plots and in the figures.

    The first 14 rows: :data:`AGENT_BASE`; beyond, hues spaced by the golden angle (distinct for neighbours
    in row order, as generated formations number them), without reds and blues. Row k has the same colour
    whatever n.
    """
    import colorsys

    import numpy as np

    base = list(AGENT_BASE[:n])
    # golden-angle hues, skipping those read as red (around 0) or blue (0.55-0.72), which mean roles
    hues = (np.arange(3 * n + 64) * 0.618033988749895) % 1.0
    hues = hues[~((hues < 0.04) | (hues > 0.93) | ((hues > 0.55) & (hues < 0.72)))][: n - len(base)]
    extra = [tuple(round(255 * c) for c in colorsys.hsv_to_rgb(h, 0.75, 0.85)) for h in hues]
    return np.array([*base, *extra], dtype=np.uint8).reshape(n, 3)
