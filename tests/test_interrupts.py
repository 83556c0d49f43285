"""An interrupt is never lost: one whose exception a C callback drops still stops the run, nothing written.

Python raises ``KeyboardInterrupt`` in whatever code runs when a signal arrives; inside a ctypes callback
(numba's JIT calls them while it compiles) the exception is printed as "Exception ignored" and dropped. CI
met it: SIGTERM during the lidar kernels' compile, and the run went on to write its folder with exit 0.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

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
