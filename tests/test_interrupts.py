"""An interrupt is never lost: one whose exception a C callback drops still stops the run, nothing written.

Python raises ``KeyboardInterrupt`` in whatever code runs when a signal arrives; inside a ctypes callback
(numba's JIT calls them while it compiles) the exception is printed as "Exception ignored" and dropped. CI
met it: SIGTERM during the lidar kernels' compile, and the run went on to write its folder with exit 0.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from tests.conftest import ROOT

# A SIGTERM (or SIGINT) delivered inside a ctypes callback, the way numba's compiler meets it.
DROPPED = """
import ctypes, os, signal, sys
from sim.core import interrupts
interrupts.install()
callback = ctypes.CFUNCTYPE(None)(lambda: signal.raise_signal(signal.{sig}))
callback()  # the KeyboardInterrupt raised in here is dropped by ctypes
print("went on", flush=True)
"""


def _run(body: str, tmp_path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(body)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)  # fmt: skip


def test_a_dropped_interrupt_stops_a_run_folder_from_committing(tmp_path):
    out = tmp_path / "out"
    body = DROPPED.format(sig="SIGTERM") + f"""
from sim.runs.folder import RunFolder
try:
    with RunFolder({str(out)!r}) as staging:
        (staging / "summary.json").write_text("{{}}")
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(130)
"""
    done = _run(body, tmp_path)
    assert done.returncode == 130, done.stderr
    assert done.stdout.split() == ["went", "on", "interrupted"]
    assert "Exception ignored" not in done.stderr  # the unraisable hook stays quiet: the flag carries it
    assert list(tmp_path.iterdir()) == []  # neither the run nor its staging folder


def test_without_an_interrupt_the_same_folder_commits(tmp_path):
    out = tmp_path / "out"
    body = f"""
from sim.core import interrupts
interrupts.install()
from sim.runs.folder import RunFolder
with RunFolder({str(out)!r}) as staging:
    (staging / "summary.json").write_text("{{}}")
"""
    done = _run(body, tmp_path)
    assert done.returncode == 0, done.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["out"] and (out / "summary.json").is_file()


def test_a_dropped_interrupt_stops_the_episode_loop(tmp_path):
    body = DROPPED.format(sig="SIGINT") + """
import sim
try:
    sim.run(sim.load("scenarios/paper10.toml"), seed=0)
except KeyboardInterrupt:
    sys.exit(130)
print("the episode ran to its end", flush=True)
"""
    done = _run(body, tmp_path)
    assert done.returncode == 130, (done.stdout, done.stderr)
    assert "ran to its end" not in done.stdout


def test_other_unraisable_exceptions_are_still_reported(tmp_path):
    body = """
import ctypes
from sim.core import interrupts
interrupts.install()
def bad():
    raise ValueError("a real bug in a callback")
ctypes.CFUNCTYPE(None)(bad)()
"""
    done = _run(body, tmp_path)
    assert done.returncode == 0 and "a real bug in a callback" in done.stderr


def test_after_an_interrupt_the_fallout_of_half_built_objects_is_quiet(tmp_path):
    body = DROPPED.format(sig="SIGTERM") + """
import ctypes
def bad():
    raise AttributeError("a destructor of an object the interrupt left half built")
ctypes.CFUNCTYPE(None)(bad)()
"""
    done = _run(body, tmp_path)
    assert "half built" not in done.stderr and "Exception ignored" not in done.stderr, done.stderr


def _has_the_3_11_mark() -> bool:
    import ctypes

    try:
        ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt")
    except ValueError:
        return False
    return True


@pytest.mark.skipif(not _has_the_3_11_mark(), reason="the interpreter keeps no _Py_UnhandledKeyboardInterrupt")
def test_an_interrupt_met_inside_exec_of_a_string_still_exits_130(tmp_path):
    """CPython 3.11 kills a ``python -m`` process with SIGINT (exit -2) when a KeyboardInterrupt ever left an
    ``exec`` of a string, even one caught later; numba compiles its generated functions that way, and CI met
    it (SIGTERM while the lidar kernels compiled). ``main`` tells the interpreter the interrupt was handled."""
    package = tmp_path / "fake_command"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "__main__.py").write_text(textwrap.dedent("""
        import sys
        from sim import cli
        def interrupted_in_generated_code(args):
            exec("raise KeyboardInterrupt")  # what numba's exec of generated source meets
        cli.COMMANDS["check"] = interrupted_in_generated_code
        sys.exit(cli.main(["check", "x.toml"]))
    """))
    env_path = f"{tmp_path}:{ROOT}"
    done = subprocess.run([sys.executable, "-m", "fake_command"], cwd=ROOT, capture_output=True, text=True,
                          env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"}, timeout=120)  # fmt: skip
    assert (done.returncode, done.stderr) == (130, "interrupted\n")
