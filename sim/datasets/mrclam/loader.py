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

import codecs
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator.models import wrap_angle
from sim.core.errors import CdclError
from sim.core.files import read_regular

ROBOT_IDS = (1, 2, 3, 4, 5)
# [bytes] largest table file read: the published files are at most a few MB (about 60 bytes a row); parsing
# takes some 10 times the file's size in Python objects, so 64 MiB keeps a load under about 1 GB
MAX_FILE_BYTES = 64 * 2**20
# [s] longest span of a dataset's times (every stream of every robot): the published datasets last under two
# hours; the replay keeps a record per 0.1-s sample (some 400 bytes), about 350 MB at a day
MAX_SPAN_S = 86_400.0
LANDMARK_IDS = tuple(range(6, 21))


class MrclamError(CdclError, ValueError):
    """Bad input to the loader or the replay (the message says what): the command line's exit code 2."""


class DatasetError(MrclamError):
    """A dataset folder that is missing files or holds malformed ones (the message names the file)."""


# ----------------------------------------------------------------------------------------------------------
# loading

BARCODE_COLUMNS = ("subject", "barcode")
LANDMARK_COLUMNS = ("subject", "x [m]", "y [m]", "x std [m]", "y std [m]")
GROUNDTRUTH_COLUMNS = ("time [s]", "x [m]", "y [m]", "heading [rad]")
ODOMETRY_COLUMNS = ("time [s]", "forward speed [m/s]", "yaw rate [rad/s]")
MEASUREMENT_COLUMNS = ("time [s]", "barcode", "range [m]", "bearing [rad]")
_FOLDER = "an MRCLAM dataset folder holds Barcodes.dat, Landmark_Groundtruth.dat and Robot{1..5}_*.dat"


def _text(path: Path) -> str:
    """The text of a file: UTF-8 (a byte-order mark dropped), or a :class:`DatasetError` naming the line.

    Only a regular file of at most :data:`MAX_FILE_BYTES` is read (``sim/core/files.py``): a FIFO, a device
    or a folder in its place is refused without being opened, so nothing blocks or reads without end."""
    if not os.path.lexists(path):
        raise DatasetError(f"{path}: missing ({_FOLDER})")
    raw = read_regular(path, MAX_FILE_BYTES, "table file of an MRCLAM dataset", DatasetError)
    if raw.startswith(codecs.BOM_UTF8):
        raw = raw[len(codecs.BOM_UTF8) :]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw.count(b"\n", 0, err.start) + 1
        raise DatasetError(
            f"{path}: not a table of numbers: byte 0x{raw[err.start]:02x} at line {line} is not UTF-8 text; "
            "expected ASCII numbers and # comments"
        ) from None


def _fields(text: str) -> list[tuple[int, list[str]]]:
    """Line number (from 1) and whitespace-separated fields of each row: lines neither blank nor ``#``."""
    return [(k, f) for k, f in enumerate(map(str.split, text.split("\n")), 1) if f and f[0][0] != "#"]


def _row_error(path: Path, text: str, columns: tuple[str, ...]) -> DatasetError | None:
    """The error of the first row that has the wrong number of fields or a field that is not a number."""
    for k, f in _fields(text):
        if len(f) != len(columns):
            return DatasetError(
                f"{path}: expected {len(columns)} columns, got {len(f)} at line {k} ({', '.join(columns)})"
            )
        for j, (token, name) in enumerate(zip(f, columns, strict=True)):
            try:
                float(token)
            except ValueError:
                return DatasetError(
                    f"{path}: not a table of numbers: {token[:40]!r} at line {k}, column {j + 1}; "
                    f"expected a number ({name})"
                )
    return None


def _at(path: Path, row: int) -> tuple[int, list[str]]:
    """Line number and fields of row ``row`` (from 0) of a file that has been read (for error messages)."""
    return _fields(_text(path))[row]


def _read_table(path: Path, columns: tuple[str, ...]) -> NDArray[np.float64]:
    """Read a whitespace-separated table of finite numbers with ``#`` comment lines.

    Parameters
    ----------
    path : Path
        The file.
    columns : tuple of str
        What each column holds (for error messages); their number is the number of fields of every row.

    Returns
    -------
    (K, C) float
        The rows in file order, K >= 1.

    Raises
    ------
    DatasetError
        When the file is missing, unreadable, not UTF-8 text, holds no rows, or a row has the wrong number
        of fields, a field that is not a number, or one that is not finite: one line naming the file, the
        line and what was expected. The table is parsed by numpy in one go; only when that or a check fails
        is the text scanned again for the offending line.
    """
    text = _text(path)
    rows = [f for f in map(str.split, text.split("\n")) if f and f[0][0] != "#"]
    expected = f"expected rows of {len(columns)} numbers ({', '.join(columns)})"
    if not rows:
        if not text:
            raise DatasetError(f"{path}: no rows: the file is empty; {expected}")
        last = text.count("\n") + (not text.endswith("\n"))
        raise DatasetError(f"{path}: no rows: only comments and blank lines up to line {last}, the last; {expected}")
    try:
        data = np.array(rows, dtype=np.float64)
    except ValueError as err:  # ragged rows or a field that is not a number
        raise _row_error(path, text, columns) or DatasetError(f"{path}: not a table of numbers ({err})") from None
    if data.shape[1] != len(columns):  # every row has the same wrong number of fields
        raise _row_error(path, text, columns) or DatasetError(f"{path}: expected {len(columns)} columns")
    finite = np.isfinite(data)
    if not finite.all():
        row, col = (int(i) for i in np.argwhere(~finite)[0])
        k, f = _fields(text)[row]
        raise DatasetError(
            f"{path}: non-finite value {f[col]!r} at line {k}, column {col + 1}; "
            f"expected a finite number ({columns[col]})"
        )
    return data


def _whole(data: NDArray[np.float64], path: Path, columns: tuple[str, ...], which: tuple[int, ...]) -> None:
    """Check that columns ``which`` of a table read by :func:`_read_table` hold whole numbers (below 2^31)."""
    part = data[:, which]
    bad = (part != np.round(part)) | (np.abs(part) >= 2.0**31)
    if bad.any():
        row, j = (int(i) for i in np.argwhere(bad)[0])
        k, f = _at(path, row)
        col = which[j]
        raise DatasetError(
            f"{path}: expected a whole number ({columns[col]}), got {f[col]!r} at line {k}, column {col + 1}"
        )


def _first_repeat(values: NDArray[np.float64]) -> tuple[int, int] | None:
    """Rows (from 0) of the first value that repeats an earlier one, and of that earlier one; None if distinct."""
    unique, first = np.unique(values, return_index=True)
    if unique.size == values.size:
        return None
    row = int(np.flatnonzero(np.isin(np.arange(values.size), first, invert=True))[0])
    return row, int(first[np.searchsorted(unique, values[row])])


def _sorted_by_time(data: NDArray[np.float64]) -> NDArray[np.float64]:
    """The rows in time order (stable): times that go backwards are sorted, not rejected."""
    if np.any(np.diff(data[:, 0]) < 0):  # never seen in the published files; cheap insurance
        data = data[np.argsort(data[:, 0], kind="stable")]
    return data


def _check_span(folder: Path, raw: list[tuple[NDArray[np.float64], ...]]) -> None:
    """Refuse (DatasetError) times that span more than :data:`MAX_SPAN_S`, before anything is sized by them
    (a span of 1e9 s made the replay ask for 74.5 GiB). ``raw`` is each robot's (ground truth, odometry,
    measurements), sorted by time; the message names the file holding the latest time."""
    kinds = ("Groundtruth", "Odometry", "Measurement")
    first = min((t[0, 0], f"Robot{rid}_{k}.dat") for rid, a in zip(ROBOT_IDS, raw, strict=True)
                for k, t in zip(kinds, a, strict=True))  # fmt: skip
    last = max((t[-1, 0], f"Robot{rid}_{k}.dat") for rid, a in zip(ROBOT_IDS, raw, strict=True)
               for k, t in zip(kinds, a, strict=True))  # fmt: skip
    if last[0] - first[0] > MAX_SPAN_S:
        raise DatasetError(
            f"{folder / last[1]}: times span {last[0] - first[0]:.6g} s (from {first[0]:.17g} s in {first[1]} to "
            f"{last[0]:.17g} s here); expected at most {MAX_SPAN_S:g} s (a dataset lasts under two hours)"
        )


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
        When the folder or a file is missing or malformed: one line naming the file and, for a malformed
        row, its line number and what was expected (:func:`_read_table`). Rows out of time order are sorted,
        not rejected.
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: not a folder (an MRCLAM dataset folder, e.g. MRCLAM_Dataset7)")
    file = path / "Barcodes.dat"
    bc = _read_table(file, BARCODE_COLUMNS)
    _whole(bc, file, BARCODE_COLUMNS, (0, 1))
    bc = bc.astype(np.int64)
    if (rows := _first_repeat(bc[:, 1])) is not None:
        (k, f), (k0, _) = _at(file, rows[0]), _at(file, rows[1])
        raise DatasetError(
            f"{file}: barcode {f[1]} at line {k} is also at line {k0}; expected distinct barcodes of subjects 1-20"
        )
    if missing := sorted((set(ROBOT_IDS) | set(LANDMARK_IDS)) - set(bc[:, 0].tolist())):
        raise DatasetError(
            f"{file}: no barcode for subjects {', '.join(map(str, missing))}; "
            "expected distinct barcodes of subjects 1-20"
        )
    barcodes = {int(b): int(s) for s, b in bc}

    file = path / "Landmark_Groundtruth.dat"
    lm = _read_table(file, LANDMARK_COLUMNS)
    _whole(lm, file, LANDMARK_COLUMNS, (0,))
    if not np.isin(lm[:, 0], LANDMARK_IDS).all():
        k, f = _at(file, int(np.flatnonzero(~np.isin(lm[:, 0], LANDMARK_IDS))[0]))
        raise DatasetError(f"{file}: expected a landmark subject 6-20, got {f[0]!r} at line {k}, column 1")
    if (rows := _first_repeat(lm[:, 0])) is not None:
        (k, f), (k0, _) = _at(file, rows[0]), _at(file, rows[1])
        raise DatasetError(f"{file}: landmark {f[0]} at line {k} is also at line {k0}; expected each landmark once")
    lm = lm[np.argsort(lm[:, 0])]
    landmark_ids = lm[:, 0].astype(np.int64)

    raw = []
    for rid in ROBOT_IDS:
        g = _read_table(path / f"Robot{rid}_Groundtruth.dat", GROUNDTRUTH_COLUMNS)
        o = _read_table(path / f"Robot{rid}_Odometry.dat", ODOMETRY_COLUMNS)
        file = path / f"Robot{rid}_Measurement.dat"
        m = _read_table(file, MEASUREMENT_COLUMNS)
        _whole(m, file, MEASUREMENT_COLUMNS, (1,))
        raw.append(tuple(_sorted_by_time(a) for a in (g, o, m)))
    _check_span(path, raw)
    t0 = min(g[0, 0] for g, _, _ in raw)

    # Barcode -> subject by binary search in the sorted barcodes (-1: unknown barcode, a misread).
    codes = np.array(sorted(barcodes), dtype=np.int64)
    subjects = np.array([barcodes[int(b)] for b in codes], dtype=np.int64)
    robots = []
    for rid, (g, o, m) in zip(ROBOT_IDS, raw, strict=True):
        g, o, m = g.copy(), o.copy(), m.copy()
        for a in (g, o, m):
            a[:, 0] -= t0
        g[:, 3] = wrap_angle(g[:, 3])
        code = m[:, 1].astype(np.int64)
        i = np.minimum(np.searchsorted(codes, code), codes.size - 1)
        subject = np.where(codes[i] == code, subjects[i], -1)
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
