"""A run folder holds one whole run: staged in a hidden sibling, swapped into place when complete.

``cdcl run``, ``cdcl montecarlo`` and ``cdcl mrclam`` write every output of a run into a staging folder
``.<name>.staging-<pid>-<token>`` beside ``--out``, created before anything is simulated (so a folder that
cannot be written is refused at once, and nothing is computed for nothing). When every file is written, the
staging folder replaces ``--out``: by an atomic exchange of the two names (Linux ``renameat2`` with
``RENAME_EXCHANGE``), else by two renames (a reader then sees the old run, briefly no folder, then the new
run). A reader never sees a mix of two runs; an interrupted run (Ctrl-C, an error) leaves the old folder as
it was and removes its staging folder. A killed run (SIGKILL) leaves its staging folder behind: the next run
into the same ``--out`` removes the staging and old folders of processes that no longer exist.

``--out`` must be a new folder, an empty one or a previous run's (a folder holding one of
:data:`RUN_MARKERS`); one that also holds files no cdcl command writes is replaced only with ``force``
(``--force``), and a folder that is no cdcl run never is: the rule is ``sim/runs/writes.py``'s
(:func:`~sim.runs.writes.check_replaceable`), which the commands also check before any work starts.
"""

from __future__ import annotations

import ctypes
import errno
import os
import secrets
import shutil
import signal
import threading
from pathlib import Path
from types import TracebackType

from sim.core import interrupts
from sim.runs import RunFolderError
from sim.runs.writes import RUN_MARKERS, check_replaceable

__all__ = ["RUN_MARKERS", "RunFolder", "clean_stale"]
_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap the names ``a`` and ``b`` atomically (Linux renameat2); False where the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # somebody else's process
        return True
    return True


def clean_stale(out: Path) -> list[Path]:
    """Remove the staging and old folders that killed runs into ``out`` left beside it; returns them.

    An old folder whose run was killed between the two renames of the fallback swap, with ``out`` missing,
    is the last whole run: it is put back as ``out`` rather than removed.
    """
    removed = []
    if not out.parent.is_dir():
        return removed
    for kind in ("old", "staging"):
        for path in sorted(out.parent.glob(f".{out.name}.{kind}-*-*")):
            pid = path.name.removeprefix(f".{out.name}.{kind}-").split("-")[0]
            if not (pid.isdigit() and not _alive(int(pid))):
                continue
            if path.is_symlink() or not path.is_dir():
                path.unlink(missing_ok=True)
            elif kind == "old" and not os.path.lexists(out):
                os.rename(path, out)
                continue
            else:
                shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


class _SignalsDeferred:
    """Hold SIGINT and SIGTERM (main thread) for the few system calls that must not be split."""

    def __enter__(self) -> None:
        self.mask = threading.current_thread() is threading.main_thread() and hasattr(signal, "pthread_sigmask")
        if self.mask:
            self.old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})

    def __exit__(self, *exc: object) -> None:
        if self.mask:
            signal.pthread_sigmask(signal.SIG_SETMASK, self.old)


class RunFolder:
    """Context manager staging one run of ``out`` (module docstring).

    Parameters
    ----------
    out : path
        The run folder.
    force : bool
        Replace ``out`` when it is a cdcl run that also holds files no cdcl command writes (never a folder
        that is no cdcl run: ``sim/runs/writes.py``).
    flag : str
        How the user named ``out``, for messages (``--out``).

    Attributes
    ----------
    staging : Path
        Where to write the run's files (valid inside the ``with`` block).
    """

    def __init__(self, out: str | Path, *, force: bool = False, flag: str = "--out") -> None:
        self.given = Path(out)
        self.out = Path(os.path.abspath(out))  # "." and "x/.." name their folder: the swap needs a real name
        self.force = bool(force)
        self.flag = flag
        self.staging: Path | None = None
        self._made: list[Path] = []  # parent folders this run created, removed again if it is abandoned

    def _refuse(self, why: str) -> RunFolderError:
        return RunFolderError(f"{self.flag} {self.given}: {why}")

    def open(self) -> Path:
        """Check ``out`` and create the staging folder; raises RunFolderError (one line) when it cannot."""
        try:
            return self._open()
        except OSError as err:  # a folder on the way that cannot be searched, a full disk, ...
            where = err.filename or self.out
            raise self._refuse(f"cannot use {where} ({err.strerror or err})") from None

    def _open(self) -> Path:
        out = self.out
        if out.is_symlink():
            raise self._refuse("is a symbolic link; give the folder it points to")
        cwd = Path(os.getcwd())
        if out == cwd or out in cwd.parents:
            raise self._refuse("is the current folder or one above it; give a folder below it")
        if out.exists() and not out.is_dir():
            raise self._refuse("is a file; expected a folder (new, empty, or a previous run's)")
        check_replaceable(self.given, force=self.force, flag=self.flag)
        if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
            raise self._refuse("is not writable")
        try:
            missing = [p for p in [out.parent, *out.parent.parents] if not p.exists()]
            out.parent.mkdir(parents=True, exist_ok=True)
            self._made = missing  # deepest first
            clean_stale(out)
            staging = out.parent / f".{out.name}.staging-{os.getpid()}-{secrets.token_hex(4)}"
            staging.mkdir()
        except OSError as err:
            where = err.filename or out.parent
            raise self._refuse(f"cannot write in {where} ({err.strerror or err})") from None
        self.staging = staging
        return staging

    def commit(self) -> Path:
        """Put the staged run in place of ``out`` (old run removed); returns ``out``."""
        staging, out = self.staging, self.out
        if staging is None:
            raise RuntimeError("commit() before open()")
        try:
            with _SignalsDeferred():  # a Ctrl-C waits until the names are consistent again
                if interrupts.pending():  # one whose exception was dropped on the way: the run is not whole
                    self.abort()
                    raise KeyboardInterrupt
                self._swap(staging, out)
        except OSError as err:
            self.abort()
            raise self._refuse(f"cannot replace it ({err.strerror or err})") from None
        self.staging = None
        self._made = []
        return out

    @staticmethod
    def _swap(staging: Path, out: Path) -> None:
        if not os.path.lexists(out):
            try:
                os.rename(staging, out)
                return
            except OSError as err:  # another run put a folder there meanwhile: swap with it instead
                if err.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
        if _exchange(staging, out):
            shutil.rmtree(staging, ignore_errors=True)  # now the old run
            return
        old = out.parent / f".{out.name}.old-{os.getpid()}-{secrets.token_hex(4)}"
        os.rename(out, old)
        try:
            os.rename(staging, out)
        except OSError:
            os.rename(old, out)  # the old run goes back: never neither
            raise
        shutil.rmtree(old, ignore_errors=True)

    def abort(self) -> None:
        """Remove the staging folder; ``out`` stays as it was."""
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None
        for folder in self._made:  # the parents this run created, deepest first, while empty
            try:
                folder.rmdir()
            except OSError:
                break
        self._made = []

    def __enter__(self) -> Path:
        return self.open()

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        if kind is None:
            self.commit()
            return
        if isinstance(value, OSError) and self.staging is not None:  # name the output, not its staging copy
            value.filename, value.filename2 = (self._outside(n) for n in (value.filename, value.filename2))
        self.abort()

    def _outside(self, name: object) -> object:
        """A path inside the staging folder said as the same path inside ``out``; anything else as it is."""
        if self.staging is None or not isinstance(name, str | os.PathLike):
            return name
        path = Path(os.path.abspath(name))
        if not path.is_relative_to(self.staging):
            return name
        return str(self.given / path.relative_to(self.staging))


def swap_in(staging: str | Path, out: str | Path) -> None:
    """Put the folder ``staging`` in place of ``out`` (whose old contents are removed), as a run's commit does.

    An atomic exchange where the system has one, else two renames (never neither folder); SIGINT and SIGTERM
    wait until the names are consistent again. For a folder inside a run that is re-made whole on its own
    (``cdcl plot`` re-draws ``figures/``, ``sim/viz/figures.py``), where ``staging`` is a sibling of ``out``
    named ``.<name>.staging-<pid>-<token>`` so that :func:`clean_stale` removes it after a kill.
    """
    with _SignalsDeferred():
        RunFolder._swap(Path(staging), Path(out))
