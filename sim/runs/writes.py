"""The write policy: every file or folder a command writes, checked in one place before any work starts.

A command lists what it will write (:class:`Target`: ``--out``, ``--rrd``, ``OUT.png`` ...) and what it reads
(:class:`Source`: the scenario file, the dataset folder) and calls :func:`check_writes` before it simulates
anything, so a refused write costs nothing and writes nothing. A write is allowed only where

- the user named it, or it is the documented default under the current folder (:func:`default_run_folder`:
  ``runs/<scenario name>``, the name one folder name by the scenario's rules, ``sim/scenario/readers.py``);
- it is no input of the same command (the scenario as ``--rrd``, a run folder holding the scenario or inside
  the dataset, checked through symbolic links and hard links);
- it is not inside another output (``--rrd`` inside the run folder ``--out`` that is replaced whole) nor the
  same path as one;
- an existing target is of the kind expected: a regular file where a file is written (never a FIFO, device,
  socket, folder or symbolic link: a write goes to a temporary sibling and is renamed over the name, which
  would replace the node), a folder where a folder is;
- a run folder replaced whole (``sim/runs/folder.py``) is new, empty or one :func:`check_replaceable`
  recognises as a cdcl run: it holds one of :data:`RUN_MARKERS`. A run folder that also holds files no cdcl
  command writes (:func:`foreign_entries`) is replaced only with ``force`` (``--force``), those files
  included; a folder that is no cdcl run is never replaced, ``force`` or not.

Every refusal is a :class:`WriteRefused`: one line starting with the flag and path, exit 2 at the command line.
"""

from __future__ import annotations

import fnmatch
import os
import stat
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from sim.core.errors import CdclError
from sim.scenario.readers import SAFE_NAME_EXPECTS, safe_name

__all__ = [
    "RUN_FILES",
    "RUN_MARKERS",
    "Source",
    "Target",
    "WriteRefused",
    "check_replaceable",
    "check_writes",
    "default_run_folder",
    "foreign_entries",
]

# A folder holding one of these (a regular file) is a cdcl run's: summary.json (`run`, `mrclam`),
# montecarlo.json (`montecarlo`), tstar.json (`tstar --out`).
RUN_MARKERS = ("summary.json", "montecarlo.json", "tstar.json")
# Every name a cdcl command writes in its output folder: the markers, the arrays, the recording, the run
# journal (runs-<job key>.jsonl), the figures folder and the hidden temporary files of an atomic write
# (sim/core/atomic.py) or a writability probe that a killed process left behind.
RUN_FILES = (*RUN_MARKERS, "trajectory.npz", "envelope.npz", "run.rrd", "figures")
_RUN_PATTERNS = ("runs-*.jsonl", ".*.tmp", ".*.probe")
_FIGURE_PATTERNS = ("*.png", ".*.tmp")
_LEFTOVER_FOLDERS = (".figures.staging-*", ".figures.old-*")  # what a killed `cdcl plot` leaves; the next removes it
_SHOWN = 3  # foreign names a message lists


class WriteRefused(CdclError, ValueError):
    """A write the policy refuses (one line naming the flag and path, and why)."""


@dataclass(frozen=True)
class Target:
    """A path a command will write.

    Attributes
    ----------
    flag : str
        How the user named it (``--out``, ``--rrd``, ``OUT``), or how its default is made.
    path : Path
        The path as given.
    folder : bool
        A folder (else a file).
    whole : bool
        A folder replaced whole (a run folder, ``sim/runs/folder.py``) rather than written into (``tstar``).
    files : tuple of str
        For a folder written into: the names written in it (glob patterns allowed).
    force : bool
        ``--force``: a recognised run folder holding foreign files may be replaced.
    """

    flag: str
    path: Path
    folder: bool = False
    whole: bool = False
    files: tuple[str, ...] = ()
    force: bool = False

    @property
    def named(self) -> str:
        return f"{self.flag} {self.path}"


@dataclass(frozen=True)
class Source:
    """A path a command reads: ``what`` it is in messages ("the scenario file"), and whether it is a folder."""

    what: str
    path: Path
    folder: bool = False


def default_run_folder(name: str, suffix: str = "") -> Path:
    """``runs/<name><suffix>``, the default output folder of a scenario, below the current folder.

    The scenario's rules already refuse a name that is not one folder name; this is the same rule once more for a
    scenario built without them, so that the default can never point outside ``runs/``.
    """
    if not safe_name(name):
        raise WriteRefused(f"scenario name {name!r}: expected {SAFE_NAME_EXPECTS}; give --out")
    return Path("runs") / f"{name}{suffix}"


def _real(path: Path) -> Path:
    """The absolute path with symbolic links and ``..`` resolved as the system would (missing parts kept)."""
    return Path(os.path.realpath(path))


def _same(a: Path, b: Path) -> bool:
    """The same file or folder: one real path, or one inode (a hard link)."""
    if _real(a) == _real(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist
        return False


def _inside(inner: Path, outer: Path) -> bool:
    """``inner`` is strictly below ``outer`` (real paths)."""
    i, o = _real(inner), _real(outer)
    return i != o and i.is_relative_to(o)


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "a file" if stat.S_ISREG(mode) else "not a regular file"


def _lstat(path: Path, target: Target) -> os.stat_result | None:
    try:
        return os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as err:
        raise WriteRefused(f"{target.named}: cannot use {err.filename or path} ({err.strerror or err})") from None


def _lstat_regular(target: Target) -> None:
    """Refuse an existing target that is not a regular file (a link is not followed)."""
    st = _lstat(target.path, target)
    if st is not None and not stat.S_ISREG(st.st_mode):
        what = _kind(st.st_mode)
        hint = "give the file it points to" if stat.S_ISLNK(st.st_mode) else "expected a regular file name"
        raise WriteRefused(f"{target.named}: is {what}; {hint} (cdcl writes a new file and renames it there)")


def _check_file(target: Target) -> None:
    """An existing file target is a regular file; its deepest existing folder takes a new file (probed)."""
    _lstat_regular(target)
    _probe(target, Path(os.path.abspath(target.path)).parent)


def _check_folder(target: Target) -> None:
    """An existing folder target is a folder (a run folder not a link to one); its parents take new entries."""
    st = _lstat(target.path, target)
    if st is None:
        _probe(target, Path(os.path.abspath(target.path)).parent)
        return
    if stat.S_ISLNK(st.st_mode) and target.whole:
        raise WriteRefused(f"{target.named}: is a symbolic link; give the folder it points to")
    if not stat.S_ISDIR(os.stat(target.path).st_mode if stat.S_ISLNK(st.st_mode) else st.st_mode):
        detail = "the run's files go there" if target.whole else "its files go there"
        raise WriteRefused(f"{target.named}: is {_kind(st.st_mode)}; expected a folder (new or existing: {detail})")
    if target.whole:
        check_replaceable(target.path, force=target.force, flag=target.flag)
    else:
        for name in target.files:  # the files it will write, and those of a pattern there already (a journal)
            paths = sorted(target.path.glob(name)) if any(ch in name for ch in "*?[") else [target.path / name]
            for path in paths:
                _lstat_regular(Target(target.flag, path))
        _probe(target, Path(os.path.abspath(target.path)))


def _probe(target: Target, base: Path) -> None:
    """Refuse a target whose deepest existing folder cannot take a new file; nothing is left behind."""
    try:
        while not os.path.lexists(base):
            base = base.parent
        if not base.is_dir():
            raise WriteRefused(f"{target.named}: {base} is {_kind(os.lstat(base).st_mode)}, not a folder")
        fd, probe = tempfile.mkstemp(prefix=f".{target.path.name or 'out'}.", suffix=".probe", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        where = err.filename or base
        raise WriteRefused(f"{target.named}: cannot write in {where} ({err.strerror or err})") from None


def foreign_entries(folder: Path) -> list[str]:
    """Names in ``folder`` that no cdcl command writes there (:data:`RUN_FILES`), sorted; ``figures/`` is looked
    into (PNGs only). Symbolic links and entries of another kind than cdcl writes are foreign."""
    found = []
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        name = entry.name
        if name == "figures" and entry.is_dir(follow_symlinks=False):
            found += [f"figures/{n}" for n in sorted(os.listdir(entry.path))
                      if not any(fnmatch.fnmatchcase(n, p) for p in _FIGURE_PATTERNS)]  # fmt: skip
        elif entry.is_dir(follow_symlinks=False) and any(fnmatch.fnmatchcase(name, p) for p in _LEFTOVER_FOLDERS):
            continue
        elif not entry.is_file(follow_symlinks=False):
            found.append(name)
        elif name not in RUN_FILES and not any(fnmatch.fnmatchcase(name, p) for p in _RUN_PATTERNS):
            found.append(name)
    return found


def check_replaceable(out: Path, *, force: bool, flag: str = "--out") -> None:
    """Refuse to replace ``out`` unless it is missing, empty or a recognised cdcl run (module docstring).

    A cdcl run holds one of :data:`RUN_MARKERS` as a regular file. One that also holds foreign files is
    replaced only with ``force``; anything else, never.
    """
    named = f"{flag} {out}"
    try:
        if not os.path.isdir(out) or not os.listdir(out):
            return
        run = any(os.path.isfile(out / m) and not os.path.islink(out / m) for m in RUN_MARKERS)
        foreign = foreign_entries(out)
    except OSError as err:
        raise WriteRefused(f"{named}: cannot be read ({err.strerror or err})") from None
    shown = ", ".join(foreign[:_SHOWN]) + (", ..." if len(foreign) > _SHOWN else "")
    if run and (force or not foreign):
        return
    if run:
        raise WriteRefused(f"{named}: holds a cdcl run and files no cdcl command writes ({shown}); choose another "
                           "folder, or pass --force to replace it, those files included")  # fmt: skip
    raise WriteRefused(f"{named}: holds files that are not a cdcl run ({shown}); choose another folder (--force "
                       f"replaces only a folder holding a cdcl run: {', '.join(RUN_MARKERS[:2])}, ...)")  # fmt: skip


def _against_source(t: Target, s: Source) -> None:
    if _same(t.path, s.path):
        raise WriteRefused(f"{t.named}: is {s.what} this command reads ({s.path}); give another "
                           f"{'folder' if t.folder else 'file'}")  # fmt: skip
    if t.folder and t.whole and _inside(s.path, t.path):
        raise WriteRefused(f"{t.named}: holds {s.what} this command reads ({s.path}), and a run replaces its "
                           "folder whole; give another folder")  # fmt: skip
    if t.folder and not t.whole:
        for name in t.files:
            if _real(s.path).parent == _real(t.path) and fnmatch.fnmatchcase(_real(s.path).name, name):
                raise WriteRefused(f"{t.named}: {name} there is {s.what} this command reads ({s.path}); give "
                                   "another folder")  # fmt: skip
    if s.folder and (_inside(t.path, s.path) or _inside(s.path, t.path)):
        raise WriteRefused(f"{t.named}: overlaps {s.what} this command reads ({s.path}); write outside it")


def _against_target(a: Target, b: Target) -> None:
    """``b`` against an earlier target ``a``."""
    if _same(a.path, b.path):
        raise WriteRefused(f"{b.named}: is also {a.named}; give each output its own path")
    if a.folder and a.whole and _inside(b.path, a.path):
        raise WriteRefused(f"{b.named}: is inside the run folder {a.named}, which is written whole; give a path "
                           "outside it, or leave the flag out for the run's own file")  # fmt: skip
    if b.folder and b.whole and _inside(a.path, b.path):
        raise WriteRefused(f"{a.named}: is inside the run folder {b.named}, which is written whole; give a path "
                           "outside it, or leave the flag out for the run's own file")  # fmt: skip
    for outer, inner in ((a, b), (b, a)):
        if not outer.folder and _inside(inner.path, outer.path):
            raise WriteRefused(f"{inner.named}: is below {outer.named}, which is a file")
        if outer.folder and not outer.whole and _real(inner.path).parent == _real(outer.path) and any(
            fnmatch.fnmatchcase(_real(inner.path).name, n) for n in outer.files
        ):
            raise WriteRefused(f"{inner.named}: is a file {outer.named} writes; give another path")


def check_writes(targets: Sequence[Target], sources: Sequence[Source] = ()) -> None:
    """Refuse (:class:`WriteRefused`, one line) any of ``targets`` the policy forbids; nothing is written.

    Checked in this order: each target against the inputs, against the targets before it, then its own kind
    and folder (existing node, recognised run folder, writable parent).
    """
    for k, t in enumerate(targets):
        for s in sources:
            _against_source(t, s)
        for a in targets[:k]:
            _against_target(a, t)
    for t in targets:
        if t.folder:
            _check_folder(t)
        else:
            _check_file(t)
