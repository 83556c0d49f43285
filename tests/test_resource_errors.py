"""What the machine cannot give ends a command with exit 2 and one line, and leaves nothing half written.

``sim/cli.py`` ``main()`` maps MemoryError and the resource errnos of OSError (disk full, over quota, no
permission, a file vanished during the run) to ``error: <what> (<strerror>): <path>``; the run folder being
written is removed and the old run kept (``sim/runs/folder.py``). A full disk is real when the machine lets
us mount a 64 KiB tmpfs (root), else that case is skipped; the other errors are raised in-process by
patching the one function that would meet them. Runs are paper10 with 1 s of settling (131 steps, ~1 s).
"""

from __future__ import annotations

import errno
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sim.api
from sim.cli import main
from tests.conftest import PAPER10

OLD_SUMMARY = '{"scenario": "the old run"}\n'


@pytest.fixture
def short(tmp_path: Path) -> Path:
    """paper10 with 1 s of settling: a whole run in about a second."""
    text = PAPER10.read_text(encoding="utf-8")
    assert "settle_time = 15.0" in text
    path = tmp_path / "short.toml"
    path.write_text(text.replace("settle_time = 15.0", "settle_time = 1.0", 1), encoding="utf-8")
    return path


def old_run(out: Path) -> Path:
    """A previous run's folder at ``out`` (its marker, summary.json), which a failed run must leave as it is."""
    out.mkdir(parents=True)
    (out / "summary.json").write_text(OLD_SUMMARY, encoding="utf-8")
    return out


def assert_nothing_left(out: Path) -> None:
    """The old run intact, and no staging or old folder beside it."""
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert (out / "summary.json").read_text(encoding="utf-8") == OLD_SUMMARY
    assert sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")) == []


def one_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err  # the house rule: one line (the brief allows three)
    return lines[0]


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A 64 KiB tmpfs, too small for a run's trajectory.npz; unmounted afterwards."""
    where = tmp_path / "disk"
    where.mkdir()
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(where)], capture_output=True,
                              text=True, timeout=30)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"cannot mount a tmpfs here ({err})")
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode} (needs root)")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=True, timeout=30)


def test_a_full_disk_is_one_line_and_keeps_the_old_run(tiny_disk: Path, short: Path, capsys) -> None:
    out = old_run(tiny_disk / "out")
    code = main(["run", str(short), "--out", str(out), "--no-rrd", "--no-figures"])
    line = one_line(capsys.readouterr().err)
    assert code == 2
    # named as the output it would have been, not as its (removed) staging copy
    assert line == f"error: disk full ({os.strerror(errno.ENOSPC)}): {out / 'trajectory.npz'}"
    assert_nothing_left(out)


@pytest.mark.parametrize(
    ("code", "what"),
    [
        (errno.ENOSPC, "disk full"),
        (errno.EDQUOT, "disk quota exceeded"),
        (errno.EACCES, "permission denied"),
        (errno.EPERM, "operation not permitted"),
        (errno.ENOENT, "a file vanished during the run"),
    ],
)
def test_resource_errors_while_writing_are_one_line(
    tmp_path: Path, short: Path, monkeypatch, capsys, code: int, what: str
) -> None:
    # summary.json is written after trajectory.npz: the staging folder holds a file when the error comes
    written = []

    def failing_write_json(path, obj):
        written.extend(p.name for p in Path(path).parent.iterdir())
        raise OSError(code, os.strerror(code), str(path))

    monkeypatch.setattr(sim.api, "write_json", failing_write_json)
    out = old_run(tmp_path / "runs" / "out")
    assert main(["run", str(short), "--out", str(out), "--no-rrd", "--no-figures"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line == f"error: {what} ({os.strerror(code)}): {out / 'summary.json'}"
    assert "trajectory.npz" in written
    assert_nothing_left(out)


def test_out_of_memory_is_one_line_and_keeps_the_old_run(tmp_path: Path, short: Path, monkeypatch, capsys) -> None:
    def greedy(resolved):  # a real allocation failure: numpy's _ArrayMemoryError is a MemoryError
        return np.ones(2**56)  # 512 PiB

    monkeypatch.setattr(sim.api, "run_episode", greedy)
    out = old_run(tmp_path / "out")
    assert main(["run", str(short), "--out", str(out), "--no-rrd", "--no-figures"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("error: out of memory (")
    assert_nothing_left(out)


def test_a_permission_refused_while_drawing_is_one_line(tmp_path: Path, short: Path, monkeypatch, capsys) -> None:
    # root may write anywhere, so the refusal is raised where the figures read the run back
    def refused(run_dir, out_dir=None):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(Path(run_dir) / "trajectory.npz"))

    import sim.viz.figures

    monkeypatch.setattr(sim.viz.figures, "draw_figures", refused)
    out = old_run(tmp_path / "out")
    assert main(["run", str(short), "--out", str(out), "--no-rrd"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line == f"error: permission denied ({os.strerror(errno.EACCES)}): {out / 'trajectory.npz'}"
    assert_nothing_left(out)


def test_a_new_folder_is_not_left_behind(tmp_path: Path, short: Path, monkeypatch, capsys) -> None:
    def full(path, obj):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # no file named: the line has no path

    monkeypatch.setattr(sim.api, "write_json", full)
    out = tmp_path / "new" / "deeper" / "out"
    assert main(["run", str(short), "--out", str(out), "--no-rrd", "--no-figures"]) == 2
    assert one_line(capsys.readouterr().err) == f"error: disk full ({os.strerror(errno.ENOSPC)})"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["short.toml"]  # the parents it made are gone too


def test_other_errors_are_not_swallowed(tmp_path: Path, short: Path, monkeypatch) -> None:
    # an OSError of another kind, or any other exception, is a bug: it keeps its traceback (exit 1)
    for error in (OSError(errno.EINVAL, os.strerror(errno.EINVAL), "x"), ValueError("a bug")):

        def broken(path, obj, error=error):
            raise error

        monkeypatch.setattr(sim.api, "write_json", broken)
        out = old_run(tmp_path / f"out{type(error).__name__}")
        with pytest.raises(type(error)):
            main(["run", str(short), "--out", str(out), "--no-rrd", "--no-figures"])
        assert_nothing_left(out)  # the run folder is aborted all the same


def test_with_room_to_write_the_same_run_succeeds(tmp_path: Path, short: Path) -> None:
    # the same command with room to write succeeds: the cases above fail for the reason they inject
    out = old_run(tmp_path / "out")
    assert main(["run", str(short), "--out", str(out), "--no-rrd", "--no-figures"]) == 0
    assert json.loads((out / "summary.json").read_text(encoding="utf-8"))["scenario"] == "paper10"


@pytest.mark.slow
def test_out_of_memory_under_an_address_space_limit(tmp_path: Path) -> None:
    # a real shortage: 4e6 steps of paper10 (about 5.8 GB of arrays in float64, under the 8 GB run limit;
    # logs over 1 GB are kept in float32, 2.9 GB) in a process allowed 3 GiB of address space; about 14 s on a
    # busy machine, most of it importing
    text = PAPER10.read_text(encoding="utf-8").replace("settle_time = 15.0", "settle_time = 400000.0", 1)
    (tmp_path / "long.toml").write_text(text, encoding="utf-8")
    out = old_run(tmp_path / "out")

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, 3 * 2**30))

    done = subprocess.run([sys.executable, "-m", "sim.cli", "run", "long.toml", "--out", str(out), "--no-rrd",
                           "--no-figures"], cwd=tmp_path, preexec_fn=limit, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 2, done.stderr[-2000:]
    assert one_line(done.stderr).startswith("error: out of memory (")
    assert done.stdout == ""
    assert_nothing_left(out)
