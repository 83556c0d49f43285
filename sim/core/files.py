"""Reading an input file within a stated size, and only if it is a regular file.

A path the user names may be a FIFO (reading blocks until a writer comes, possibly forever), a device
(``/dev/zero`` never ends) or a folder; and a regular file may be far larger than any input the loader could
hold in memory. :func:`read_regular` therefore looks at the path with ``stat`` before opening it, refuses
anything but a regular file without opening it, opens it non-blocking (so a FIFO swapped in between the
``stat`` and the ``open`` cannot block either), checks again on the open descriptor, and reads at most
``limit`` bytes: a file that grew past the limit since the ``stat`` is refused too, never read whole.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Callable
from pathlib import Path

from sim.core.errors import CdclError


def _kind(mode: int) -> str:
    """What a non-regular file is, for the message."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):  # fmt: skip
        if test(mode):
            return name
    return "not a regular file"


def _megabytes(n: float) -> str:
    return f"{n:,} bytes ({n / 2**20:.3g} MiB)"


def read_regular(path: str | Path, limit: int, what: str, error: Callable[[str], CdclError] = CdclError) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit`` bytes long.

    Parameters
    ----------
    path : str or Path
    limit : int
        Largest size accepted [bytes].
    what : str
        What the file should be ("scenario file"), for the messages.
    error : callable
        Makes the error raised from its one-line message (a :class:`CdclError` subclass, or a function).

    Raises
    ------
    CdclError
        ``error(message)``, one line starting with ``path``, for a missing, unreadable, non-regular or too large file.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as err:
        raise error(f"{path}: cannot read {what} ({err.strerror or err})") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: is {_kind(st.st_mode)}, not a {what}")
    if st.st_size > limit:
        raise error(f"{path}: {st.st_size:,} bytes, over the limit of {_megabytes(limit)} for a {what}")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise error(f"{path}: cannot read {what} ({err.strerror or err})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # replaced between the stat and the open
            raise error(f"{path}: is {_kind(st.st_mode)}, not a {what}")
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as err:
        raise error(f"{path}: cannot read {what} ({err.strerror or err})") from None
    finally:
        os.close(fd)
    if size > limit:  # it grew since the stat
        raise error(f"{path}: over the limit of {_megabytes(limit)} for a {what}")
    return b"".join(chunks)
