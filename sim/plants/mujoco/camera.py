"""Camera views of the MuJoCo scene: a top-down view that follows the leading triangle and a chase view.

Rendering stays off the physics loop's hot path: during the loop :meth:`Film.capture` only copies the
physics state (``qpos``, a few hundred floats) at the render times; :meth:`Film.develop` renders every
saved state afterwards, on its own ``MjData``, and encodes each frame as a JPEG. The loop's timing figures
therefore do not include rendering; its cost is reported separately (``summary.json``, ``render``).

The OpenGL context is made when a :class:`Film` is made, before the loop starts, so a machine without a
working backend fails at once (:class:`RenderError`, one line naming the ``MUJOCO_GL`` backend tried)
instead of after the simulation. The command line (``sim/cli.py``) sets ``MUJOCO_GL=egl`` unless the user
chose one; a library user sets it before importing mujoco.

Camera model (:class:`CameraPose`): MuJoCo's free camera, looking at ``lookat`` from ``distance`` along
``forward = (cos e cos a, cos e sin a, sin e)`` (azimuth a, elevation e), with the vertical field of view
``fovy`` of the model's ``visual/global``. :meth:`CameraPose.project` maps world points to pixels with the
same model, which is how a test checks that a frame shows the robot the map shows.
"""

from __future__ import annotations

import io
import os
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numpy.typing import NDArray

from sim.core.errors import CdclError
from sim.plants.mujoco.physics import Physics
from sim.plants.mujoco.scene import LABEL_GROUP

CAMERAS = ("top", "chase", "overview")  # what a Film can render; a --render run records the first two
JPEG_QUALITY = 85
TOP_MARGIN = 2.5  # [m] around the leading triangle in the top view
CHASE_DISTANCE, CHASE_ELEVATION, CHASE_HEIGHT = 4.0, -25.0, 0.3  # [m], [deg], [m] of the look-at point


class RenderError(CdclError, RuntimeError):
    """No OpenGL backend for offscreen rendering, or an unusable render request (one line)."""


@dataclass(frozen=True)
class CameraPose:
    """A MuJoCo free camera (module docstring). Angles in degrees, lengths in metres."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float

    def axes(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Camera position, forward, up and right unit vectors (world frame)."""
        a, e = np.radians(self.azimuth), np.radians(self.elevation)
        forward = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        up = np.array([-np.sin(e) * np.cos(a), -np.sin(e) * np.sin(a), np.cos(e)])
        right = np.cross(forward, up)
        return np.asarray(self.lookat) - self.distance * forward, forward, up, right

    def project(self, points: NDArray[np.float64], width: int, height: int, fovy_deg: float) -> NDArray[np.float64]:
        """Pixel coordinates (M, 2), column right and row down from the top-left corner, of world points (M, 3)."""
        position, forward, up, right = self.axes()
        d = np.asarray(points, dtype=np.float64) - position
        depth = d @ forward
        focal = 0.5 * height / np.tan(np.radians(fovy_deg) / 2)
        return np.stack([0.5 * width + focal * (d @ right) / depth, 0.5 * height - focal * (d @ up) / depth], axis=-1)

    def apply(self, camera: mujoco.MjvCamera) -> None:
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        camera.lookat[:] = self.lookat
        camera.distance, camera.azimuth, camera.elevation = self.distance, self.azimuth, self.elevation


def top_pose(leaders: NDArray[np.float64], fovy_deg: float, aspect: float) -> CameraPose:
    """Straight down on the leading triangle ``leaders`` (3, 2) [m], x to the right and y up in the image."""
    centre = leaders.mean(axis=0)
    reach = float(np.max(np.linalg.norm(leaders - centre, axis=1))) + TOP_MARGIN
    half = np.tan(np.radians(fovy_deg) / 2) * min(1.0, aspect)  # the narrower side of the image must fit
    return CameraPose((float(centre[0]), float(centre[1]), 0.0), reach / half, 90.0, -90.0)


def overview_pose(leaders: NDArray[np.float64], fovy_deg: float, aspect: float) -> CameraPose:
    """From the south and above, 35 degrees down, on the leading triangle (the README's still)."""
    centre = leaders.mean(axis=0)
    reach = float(np.max(np.linalg.norm(leaders - centre, axis=1))) + TOP_MARGIN
    half = np.tan(np.radians(fovy_deg) / 2) * min(1.0, aspect)
    return CameraPose((float(centre[0]), float(centre[1]), 0.0), 0.6 * reach / half, 90.0, -35.0)


def chase_pose(position: NDArray[np.float64], heading: float) -> CameraPose:
    """Behind and above a robot at ``position`` (2,) [m], looking along its ``heading`` [rad]."""
    x, y = map(float, position)
    return CameraPose((x, y, CHASE_HEIGHT), CHASE_DISTANCE, float(np.degrees(heading)), CHASE_ELEVATION)


@dataclass
class Frames:
    """The recorded views of one run.

    Attributes
    ----------
    t : (F,) float, [s]
        Simulated time of each frame.
    width, height : int
        Pixel size of every frame.
    images : dict of camera name -> list of bytes
        Each camera's frames (names from :data:`CAMERAS`), encoded as ``media_type``.
    media_type : str
        ``"image/jpeg"`` (a recording) or ``"image/png"`` (a still).
    poses : dict of camera name -> list of CameraPose
        The camera of each frame.
    follow_id : int
        The agent the chase camera follows.
    seconds : float
        Wall time of rendering and encoding, in seconds.
    """

    t: NDArray[np.float64]
    width: int
    height: int
    images: dict[str, list[bytes]]
    poses: dict[str, list[CameraPose]]
    follow_id: int
    media_type: str = "image/jpeg"
    seconds: float = 0.0

    def stats(self) -> dict[str, float | int | str]:
        n = sum(len(v) for v in self.images.values())
        size = sum(len(b) for v in self.images.values() for b in v)
        return {
            "frames": int(n),
            "cameras": ",".join(self.images),
            "size": f"{self.width}x{self.height}",
            "follow_id": int(self.follow_id),
            "seconds": round(float(self.seconds), 3),
            "ms_per_frame": round(1e3 * float(self.seconds) / max(n, 1), 2),
            "encoded_bytes": int(size),
        }


def backend() -> str:
    """The OpenGL backend MuJoCo loaded when it was imported (``egl``, ``osmesa``, ``glfw``, ...).

    Read from the module of ``mujoco.GLContext``, not from ``MUJOCO_GL``: a program that imported mujoco
    before ``sim`` got MuJoCo's own default (GLFW, which needs a display) whatever ``MUJOCO_GL`` says now.
    """
    module = getattr(getattr(mujoco, "GLContext", None), "__module__", "") or ""
    loaded = module.removeprefix("mujoco.").split(".")[0]
    requested = os.environ.get("MUJOCO_GL", "")
    if loaded in ("egl", "osmesa", "glfw", "cgl") and loaded != requested:
        return f"{loaded} (MUJOCO_GL={requested or 'unset'} now, but mujoco was imported before it was set)"
    return loaded if loaded in ("egl", "osmesa", "glfw", "cgl") else requested or "none"


@dataclass
class Film:
    """Saves physics states during the loop and renders them afterwards (module docstring).

    Parameters
    ----------
    physics : Physics
        The plant's physics (its model is rendered; its data is only copied).
    width, height : int
        Frame size in pixels.
    stride : int
        A frame every ``stride`` control steps.
    leader_rows, follow_row : rows of the agents (the leading triangle; the robot the chase camera follows)
    follow_id : int
    cameras : tuple of str
        Which views (:data:`CAMERAS`).
    encoding : {"JPEG", "PNG"}
    shadows : bool
        Shadows and floor reflections: 3.5x the cost per frame with the software EGL here (87 against 24 ms
        for 640x480, ``bench/README.md``); off for recordings, on for stills.
    """

    physics: Physics
    width: int
    height: int
    stride: int
    leader_rows: NDArray[np.int64]
    follow_row: int
    follow_id: int
    cameras: tuple[str, ...] = CAMERAS[:2]
    encoding: str = "JPEG"
    shadows: bool = False
    _states: list[NDArray[np.float64]] = field(default_factory=list)
    _t: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not set(self.cameras) <= set(CAMERAS) or self.encoding not in ("JPEG", "PNG"):
            raise ValueError(
                f"cameras {self.cameras}, encoding {self.encoding!r}: expected names of {CAMERAS}, JPEG or PNG"
            )
        model = self.physics.model
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        try:
            font = mujoco.mjtFontScale.mjFONTSCALE_200  # ids readable at 640x480
            self._renderer = mujoco.Renderer(model, self.height, self.width, font_scale=font)
        except Exception as err:  # noqa: BLE001  (each backend fails its own way: ImportError, RuntimeError, ...)
            text = " ".join(str(err).split())
            reason = text.split(": ")[-1].split(". ")[0].rstrip(".") if text else type(err).__name__
            raise RenderError(
                f"--render: no OpenGL backend for offscreen rendering: tried the {backend()} backend ({reason}); "
                "set MUJOCO_GL to egl, osmesa or glfw with its library installed (Debian: libegl1, libosmesa6)"
            ) from None
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(self.shadows)
        self._data = mujoco.MjData(model)
        self._option = mujoco.MjvOption()
        self._option.label = mujoco.mjtLabel.mjLABEL_SITE
        self._option.sitegroup[:] = 0
        self._option.sitegroup[LABEL_GROUP] = 1  # only the id labels, not the lidar and control-point sites
        self._camera = mujoco.MjvCamera()

    def close(self) -> None:
        """Release the OpenGL context (after :meth:`develop`, or when the run fails)."""
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            renderer.close()
            self._renderer = None

    def capture(self, k: int, t: float) -> None:
        """Save the physics state at control step ``k`` (time ``t`` [s]) if a frame falls there."""
        if k % self.stride == 0:
            self._states.append(self.physics.data.qpos.copy())
            self._t.append(float(t))

    def _render(self, pose: CameraPose) -> NDArray[np.uint8]:
        pose.apply(self._camera)
        self._renderer.update_scene(self._data, self._camera, self._option)
        return self._renderer.render()

    def develop(self) -> Frames:
        """Render and encode every saved state (after the loop), then release the OpenGL context."""
        from PIL import Image

        start = time.perf_counter()
        model, data = self.physics.model, self._data
        fovy, aspect = float(model.vis.global_.fovy), self.width / self.height
        images: dict[str, list[bytes]] = {name: [] for name in self.cameras}
        poses: dict[str, list[CameraPose]] = {name: [] for name in self.cameras}
        for qpos in self._states:
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            pose = self.physics.poses_of(data)
            leaders = pose[self.leader_rows, :2]
            for name in self.cameras:
                if name == "chase":
                    view = chase_pose(pose[self.follow_row, :2], float(pose[self.follow_row, 2]))
                else:
                    view = (top_pose if name == "top" else overview_pose)(leaders, fovy, aspect)
                buffer = io.BytesIO()
                quality = {"quality": JPEG_QUALITY} if self.encoding == "JPEG" else {}
                Image.fromarray(self._render(view)).save(buffer, format=self.encoding, **quality)
                images[name].append(buffer.getvalue())
                poses[name].append(view)
        self.close()
        media = f"image/{self.encoding.lower()}"
        frames = Frames(np.asarray(self._t), self.width, self.height, images, poses, self.follow_id, media)
        frames.seconds = time.perf_counter() - start
        return frames
