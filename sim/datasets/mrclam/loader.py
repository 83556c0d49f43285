"""The UTIAS Multi-Robot Cooperative Localization and Mapping dataset (MRCLAM): the loader.

Leung, Halpern, Barfoot, Liu, "The UTIAS Multi-Robot Cooperative Localization and Mapping Dataset",
IJRR 30(8), 2011. Five iRobot Create robots (subjects 1-5) drive among 15 landmarks (subjects 6-20) in an
indoor arena; Vicon ground truth. One dataset folder holds, whitespace separated with ``#`` headers and
times in UNIX seconds:

``Barcodes.dat``               subject, barcode
``Landmark_Groundtruth.dat``   subject, x [m], y [m], x std [m], y std [m]
``RobotN_Groundtruth.dat``     time, x [m], y [m], heading [rad] (Vicon, about 60 Hz)
``RobotN_Odometry.dat``        time, forward speed [m/s], yaw rate [rad/s] (commands, about 100 Hz)
``RobotN_Measurement.dat``     time, **barcode**, range [m], bearing [rad] in the robot's frame

:func:`load_dataset` reads any of the nine datasets: it maps barcodes to subjects (a barcode that is in no
subject's row is a misread of the camera: dropped and counted), puts every stream on one clock (seconds
since the first ground-truth sample of any robot) and interpolates ground truth, the heading on the circle.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator.models import wrap_angle
from sim import CdclError

ROBOT_IDS = (1, 2, 3, 4, 5)
LANDMARK_IDS = tuple(range(6, 21))


class MrclamError(CdclError, ValueError):
    """Bad input to the loader or the replay (the message says what): the command line's exit code 2."""


class DatasetError(MrclamError):
    """A dataset folder that is missing files or holds malformed ones (the message names the file)."""


# ----------------------------------------------------------------------------------------------------------
# loading


def _read_table(path: Path, columns: int) -> NDArray[np.float64]:
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    try:
        with open(path) as f:
            rows = [line.split() for line in f if line.strip() and not line.lstrip().startswith("#")]
        data = np.array(rows, dtype=np.float64).reshape(len(rows), -1)
    except ValueError as err:
        raise DatasetError(f"{path}: not a table of numbers ({err})") from None
    if data.shape[1] != columns:
        raise DatasetError(f"{path}: expected {columns} columns, got {data.shape[1]}")
    if not np.isfinite(data).all():
        raise DatasetError(f"{path}: non-finite values")
    return data


def _sorted_by_time(data: NDArray[np.float64], path: Path) -> NDArray[np.float64]:
    if data.shape[0] == 0:
        raise DatasetError(f"{path}: no rows")
    if np.any(np.diff(data[:, 0]) < 0):  # never seen in the published files; cheap insurance
        data = data[np.argsort(data[:, 0], kind="stable")]
    return data


@dataclass(frozen=True)
class Robot:
    """One robot's streams on the dataset's clock.

    Attributes
    ----------
    id : int
        Subject number, 1-5.
    groundtruth : (K, 4) float
        Columns time [s], x [m], y [m], heading [rad] (wrapped to [-π, π)).
    odometry : (K, 3) float
        Columns time [s], forward speed v [m/s], yaw rate ω [rad/s].
    measurements : (M, 4) float
        Columns time [s], subject (robot 1-5 or landmark 6-20, as a float), range [m], bearing [rad].
    unknown_barcodes : int
        Measurement rows dropped because their barcode belongs to no subject (a misread) or to the
        observer itself.
    """

    id: int
    groundtruth: NDArray[np.float64]
    odometry: NDArray[np.float64]
    measurements: NDArray[np.float64]
    unknown_barcodes: int
    _heading_unwrapped: NDArray[np.float64] = field(repr=False)

    def pose_at(self, t: ArrayLike) -> NDArray[np.float64]:
        """Ground-truth pose interpolated at times ``t`` (linear in x, y; heading along the shorter arc).

        Parameters
        ----------
        t : (M,) float, [s]
            Times on the dataset clock; outside the ground-truth span the end sample is held.

        Returns
        -------
        (M, 3) float, [m, m, rad]
            ``[x, y, θ]``, θ wrapped to [-π, π).
        """
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        g = self.groundtruth
        out = np.empty((t.size, 3))
        out[:, 0] = np.interp(t, g[:, 0], g[:, 1])
        out[:, 1] = np.interp(t, g[:, 0], g[:, 2])
        out[:, 2] = wrap_angle(np.interp(t, g[:, 0], self._heading_unwrapped))
        return out


@dataclass(frozen=True)
class Dataset:
    """An MRCLAM dataset on one clock.

    Attributes
    ----------
    name : str
        The folder's name (``MRCLAM_Dataset7``).
    path : Path
    t0 : float
        UNIX time of the clock's zero [s]: the first ground-truth sample of any robot.
    start, end : float
        The span [s] on which every robot has ground truth (the scored span).
    robots : tuple of Robot
        Robots 1-5 in id order.
    landmark_ids : (L,) int
        Subjects 6-20.
    landmarks : (L, 2) float, [m]
        Surveyed landmark positions, rows in ``landmark_ids`` order.
    landmark_std : (L, 2) float, [m]
        Their standard deviations on each axis.
    barcodes : dict of int to int
        Barcode -> subject.
    """

    name: str
    path: Path
    t0: float
    start: float
    end: float
    robots: tuple[Robot, ...]
    landmark_ids: NDArray[np.int64]
    landmarks: NDArray[np.float64]
    landmark_std: NDArray[np.float64]
    barcodes: dict[int, int]

    @property
    def duration(self) -> float:
        """Length of the scored span, in seconds."""
        return self.end - self.start

    def robot(self, robot_id: int) -> Robot:
        """The robot with subject number ``robot_id`` (1-5)."""
        for r in self.robots:
            if r.id == int(robot_id):
                return r
        raise KeyError(f"{self.name}: no robot {robot_id!r}; robots are {[r.id for r in self.robots]}")

    def landmark(self, subject: int) -> NDArray[np.float64]:
        """Surveyed position (2,) [m] of landmark ``subject`` (6-20)."""
        k = np.flatnonzero(self.landmark_ids == int(subject))
        if k.size != 1:
            raise KeyError(f"{self.name}: no landmark {subject!r}")
        return self.landmarks[k[0]].copy()


def load_dataset(path: str | Path) -> Dataset:
    """Read an MRCLAM dataset folder (any of the nine).

    Parameters
    ----------
    path : str or Path
        The folder holding ``Barcodes.dat``, ``Landmark_Groundtruth.dat`` and ``Robot{1..5}_*.dat``.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        When the folder or a file is missing or malformed (the message names the file).
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: not a folder (an MRCLAM dataset folder, e.g. MRCLAM_Dataset7)")
    bc = _read_table(path / "Barcodes.dat", 2).astype(np.int64)
    barcodes = {int(b): int(s) for s, b in bc}
    subjects = set(barcodes.values())
    if not set(ROBOT_IDS) | set(LANDMARK_IDS) <= subjects or len(barcodes) != len(bc):
        raise DatasetError(f"{path / 'Barcodes.dat'}: expected distinct barcodes of subjects 1-20")
    lm = _read_table(path / "Landmark_Groundtruth.dat", 5)
    lm = lm[np.argsort(lm[:, 0])]
    landmark_ids = lm[:, 0].astype(np.int64)
    if not set(landmark_ids) <= set(LANDMARK_IDS):
        raise DatasetError(f"{path / 'Landmark_Groundtruth.dat'}: subjects must be landmarks 6-20")

    raw = []
    for rid in ROBOT_IDS:
        files = [path / f"Robot{rid}_{kind}.dat" for kind in ("Groundtruth", "Odometry", "Measurement")]
        g, o, m = (_sorted_by_time(_read_table(f, c), f) for f, c in zip(files, (4, 3, 4), strict=True))
        raw.append((g, o, m))
    t0 = min(g[0, 0] for g, _, _ in raw)

    # A lookup table barcode -> subject (-1: unknown barcode, a misread).
    table = np.full(max(barcodes) + 1, -1, dtype=np.int64)
    table[list(barcodes)] = list(barcodes.values())
    robots = []
    for rid, (g, o, m) in zip(ROBOT_IDS, raw, strict=True):
        g, o, m = g.copy(), o.copy(), m.copy()
        for a in (g, o, m):
            a[:, 0] -= t0
        g[:, 3] = wrap_angle(g[:, 3])
        code = m[:, 1].astype(np.int64)
        subject = np.where((code >= 0) & (code < table.size), table[np.clip(code, 0, table.size - 1)], -1)
        known = (subject > 0) & (subject != rid)
        m[:, 1] = subject
        robots.append(Robot(rid, g, o, m[known], int((~known).sum()), np.unwrap(g[:, 3])))
    start = max(r.groundtruth[0, 0] for r in robots)
    end = min(r.groundtruth[-1, 0] for r in robots)
    return Dataset(
        name=path.name,
        path=path,
        t0=float(t0),
        start=float(start),
        end=float(end),
        robots=tuple(robots),
        landmark_ids=landmark_ids,
        landmarks=lm[:, 1:3].copy(),
        landmark_std=lm[:, 3:5].copy(),
        barcodes=barcodes,
    )
