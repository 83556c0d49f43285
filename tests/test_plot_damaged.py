"""`cdcl plot` and `cdcl view` on damaged run folders (issue 29, item 5): refused before anything is touched.

A real run folder of paper10 (point plant, as ``cdcl run`` writes it, recording included) is made once; each
case copies it, damages the copy, and checks exit 2, one line on stderr naming the file, and that every byte
of the folder is as it was (``sim/runs/verify.py``). Figures are drawn into a staging folder and swapped in
whole (``sim/viz/figures.py``): a figure that fails midway leaves the old figures, and a good re-draw
replaces every one of them.
"""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from sim.runs import RunFolderError
from sim.runs.mrclam import TRAJECTORY_KEYS, MrclamRun, write_mrclam_run
from sim.viz import figures, viewer
from tests.conftest import PAPER10, ROOT

EPISODE_FIGURES = sorted(f"{name}.png" for name in figures.FIGURES)
MRCLAM_FIGURES = sorted(f"{name}.png" for name in figures.MRCLAM_FIGURES)


def fingerprint(folder: Path) -> dict[str, str]:
    """Every entry below ``folder`` (hidden ones included) -> the SHA-256 of its bytes, or "dir"."""
    return {str(p.relative_to(folder)): "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*"))}  # fmt: skip


@pytest.fixture(scope="module")
def made_run(tmp_path_factory) -> Path:
    """A whole ``cdcl run`` folder of paper10 (summary, trajectory, run.rrd, figures/), made once."""
    out = tmp_path_factory.mktemp("plot") / "paper10"
    assert main(["run", str(PAPER10), "--out", str(out), "--seed", "1"]) == 0
    assert sorted(p.name for p in (out / "figures").iterdir()) == EPISODE_FIGURES
    return out


@pytest.fixture
def run_copy(made_run, tmp_path) -> Path:
    copy = tmp_path / "run"
    shutil.copytree(made_run, copy)
    return copy


def rewrite_npz(path: Path, change) -> None:
    """Load every array of ``path``, let ``change(arrays)`` edit the dict, write it back (uncompressed)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def refused(capsys, argv: list[str], folder: Path, needles: tuple[str, ...]) -> str:
    """Run the command in-process; check exit 2, one stderr line holding every needle, folder unchanged."""
    before = fingerprint(folder)
    capsys.readouterr()
    assert main(argv) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and out == "", err
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert "RunFolderError" not in lines[0], lines[0]  # the readers' own message, not wrapped in another
    assert fingerprint(folder) == before
    return lines[0]


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def set_value(name: str, index: tuple, value: float):
    def change(a):
        a[name] = a[name].copy()
        a[name][index] = value

    return change


DAMAGE = {
    # id: (damage(folder), what the line must name)
    "truncated-trajectory": (lambda d: truncate(d / "trajectory.npz"), ("trajectory.npz", "not a readable archive")),
    "trajectory-not-a-zip": (lambda d: (d / "trajectory.npz").write_bytes(b"garbage"),
                             ("trajectory.npz", "not an .npz archive")),  # fmt: skip
    "nan-in-r_hat": (lambda d: rewrite_npz(d / "trajectory.npz", set_value("r_hat", (40, 5, 1), np.nan)),
                     ("trajectory.npz", "r_hat", "not finite")),  # fmt: skip
    "inf-in-r": (lambda d: rewrite_npz(d / "trajectory.npz", set_value("r", (7, 0, 0), np.inf)),
                 ("trajectory.npz", "r:", "(7, 0, 0)")),  # fmt: skip
    "time-going-back": (lambda d: rewrite_npz(d / "trajectory.npz", set_value("t", (10,), 0.0)),
                        ("trajectory.npz", "t:", "increasing")),  # fmt: skip
    "partly-nan-covariance": (lambda d: rewrite_npz(d / "trajectory.npz", set_value("P", (3, 4, 0, 0), np.nan)),
                              ("trajectory.npz", "P:", "partly NaN")),  # fmt: skip
    "missing-array": (lambda d: rewrite_npz(d / "trajectory.npz", lambda a: a.pop("r_ht")),
                      ("trajectory.npz", "r_ht")),  # fmt: skip
    "inconsistent-shape": (lambda d: rewrite_npz(d / "trajectory.npz", lambda a: a.update(r_hat=a["r_hat"][:, :-1])),
                           ("trajectory.npz", "r_hat", "expected")),  # fmt: skip
    "summary-garbage": (lambda d: (d / "summary.json").write_text("{not json"), ("summary.json", "not JSON")),
    "summary-a-list": (lambda d: (d / "summary.json").write_text("[1, 2]"), ("summary.json", "JSON object")),
    "summary-wrong-type": (
        lambda d: (d / "summary.json").write_text('{"scenario": "paper10", "travel_time": "twelve"}'),
        ("summary.json", "travel_time", "finite number"),
    ),
    "summary-nan-threshold": (
        lambda d: (d / "summary.json").write_text('{"thresholds": {"delta_m": NaN}}'),
        ("summary.json", "thresholds.delta_m"),
    ),
}


@pytest.mark.parametrize("case", DAMAGE, ids=list(DAMAGE))
def test_plot_refuses_a_damaged_folder_and_changes_nothing(run_copy, capsys, case):
    damage, needles = DAMAGE[case]
    damage(run_copy)
    refused(capsys, ["plot", str(run_copy)], run_copy, needles)


def test_figures_a_file_is_refused(run_copy, capsys):
    shutil.rmtree(run_copy / "figures")
    (run_copy / "figures").write_bytes(b"a file where the figures go")
    refused(capsys, ["plot", str(run_copy)], run_copy, ("figures",))
    before = fingerprint(run_copy)
    with pytest.raises(RunFolderError, match=r"figures: is a file"):  # the library's own check, below the CLI's
        figures.draw_run_figures(run_copy)
    assert fingerprint(run_copy) == before


def test_a_foreign_file_in_figures_is_refused_not_lost(run_copy, capsys):
    """figures/ is replaced whole, so a file the plot does not write there would be lost: refused instead."""
    (run_copy / "figures" / "notes.txt").write_text("mine")
    refused(capsys, ["plot", str(run_copy)], run_copy, ("figures", "notes.txt"))


def test_a_damaged_folder_is_refused_end_to_end_without_a_traceback(run_copy):
    truncate(run_copy / "trajectory.npz")
    before = fingerprint(run_copy)
    done = subprocess.run([sys.executable, "-m", "sim.cli", "plot", str(run_copy)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "trajectory.npz" in lines[0] and "Traceback" not in done.stderr, done.stderr
    assert fingerprint(run_copy) == before


def test_a_figure_failing_midway_leaves_the_old_figures(run_copy, monkeypatch):
    """All or nothing: the figures drawn before the failure are not swapped in, and no staging folder stays."""
    before = fingerprint(run_copy)

    def boom(run):
        raise RuntimeError("drawing failed")

    monkeypatch.setitem(figures.FIGURES, "tracking_error", boom)  # the third of five: two are drawn before it
    with pytest.raises(RuntimeError, match="drawing failed"):
        main(["plot", str(run_copy)])
    assert fingerprint(run_copy) == before
    assert sorted(p.name for p in run_copy.parent.rglob(".*")) == []


def test_a_good_redraw_replaces_every_figure(run_copy, capsys):
    for name in EPISODE_FIGURES:
        (run_copy / "figures" / name).write_bytes(b"old")
    (run_copy / "figures" / ".paths.png.123.tmp").write_bytes(b"left by a killed write")
    assert main(["plot", str(run_copy)]) == 0
    assert "wrote 5 figures" in capsys.readouterr().out
    drawn = run_copy / "figures"
    assert sorted(p.name for p in drawn.iterdir()) == EPISODE_FIGURES  # the temporary file went with the old
    assert all((drawn / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in EPISODE_FIGURES)
    assert [p.name for p in run_copy.iterdir() if p.name.startswith(".")] == []


# ----------------------------------------------------------------------------------------------------------
# cdcl view: the same check, before any viewer starts


@pytest.fixture
def no_viewer(monkeypatch):
    """Record viewer starts instead of making them; a display is pretended so that it is not what refuses."""
    started = []
    monkeypatch.setenv("DISPLAY", ":99")

    def run(command, **kwargs):
        started.append(command)
        return subprocess.CompletedProcess(command, 0)

    monkeypatch.setattr(viewer.subprocess, "run", run)
    return started


def test_view_refuses_a_damaged_folder_before_starting_a_viewer(run_copy, capsys, no_viewer):
    rewrite_npz(run_copy / "trajectory.npz", set_value("r_hat", (0, 4, 0), np.nan))
    refused(capsys, ["view", str(run_copy)], run_copy, ("trajectory.npz", "r_hat"))
    (run_copy / "summary.json").write_text("{")
    refused(capsys, ["view", str(run_copy)], run_copy, ("summary.json",))
    assert no_viewer == []


def test_view_refuses_a_recording_that_is_not_one(run_copy, capsys, no_viewer):
    (run_copy / "run.rrd").write_bytes(b"")
    refused(capsys, ["view", str(run_copy)], run_copy, ("run.rrd", "not a Rerun recording"))
    assert no_viewer == []


def test_view_of_a_whole_folder_starts_the_viewer_on_its_recording(run_copy, no_viewer):
    assert main(["view", str(run_copy)]) == 0
    (command,) = no_viewer
    assert command[-1] == str(run_copy / "run.rrd")


# ----------------------------------------------------------------------------------------------------------
# cdcl mrclam folders: the same checks, on a small made-up replay (no dataset needed)


@pytest.fixture
def mrclam_folder(tmp_path) -> Path:
    K, N, L, M = 30, 3, 4, 12
    rng = np.random.default_rng(0)
    t = np.arange(K) * 0.1
    r = np.cumsum(rng.normal(0.0, 0.05, (K, N, 2)), axis=0)
    a = {k: np.zeros(0) for k in TRAJECTORY_KEYS}
    a.update(t=t, ids=np.arange(1, N + 1), r=r, r_hat=r + 0.01, theta=np.zeros((K, N)), theta_hat=np.full((K, N), 0.02),
             P=np.broadcast_to(np.eye(2) * 1e-3, (K, N, 2, 2)).copy(), nees=rng.chisquare(2, (K, N)),
             meas_t=np.linspace(0, 2.9, M), meas_observer=np.ones(M, int), meas_subject=np.full(M, 2),
             meas_z=np.ones((M, 2)), meas_accepted=np.ones(M, bool), landmark_ids=np.arange(6, 6 + L),
             landmarks=rng.uniform(-2, 2, (L, 2)), gps_z=np.zeros((0, 2)), gps_accepted=np.zeros(0, bool))  # fmt: skip
    summary = {"dataset": "made-up", "duration_s": 3.0, "estimator": "joint", "measurement_set": "all",
               "rmse_m": {"1": 0.01, "2": 0.01, "3": 0.01}, "mean_rmse_m": 0.01, "nees_bounds": [0.5, 1.6]}  # fmt: skip
    folder = tmp_path / "mrclam"
    folder.mkdir()
    write_mrclam_run(MrclamRun(summary, a), folder)
    return folder


def test_plot_draws_an_mrclam_folder(mrclam_folder, capsys):
    assert main(["plot", str(mrclam_folder)]) == 0
    assert sorted(p.name for p in (mrclam_folder / "figures").iterdir()) == MRCLAM_FIGURES


@pytest.mark.parametrize(
    ("damage", "needles"),
    [
        (lambda d: rewrite_npz(d / "trajectory.npz", set_value("nees", (3, 1), np.inf)), ("trajectory.npz", "nees")),
        (lambda d: rewrite_npz(d / "trajectory.npz", set_value("theta_hat", (3, 1), np.nan)),
         ("trajectory.npz", "theta_hat")),  # fmt: skip
        (lambda d: truncate(d / "trajectory.npz"), ("trajectory.npz",)),
        (lambda d: (d / "summary.json").write_text('{"dataset": "x", "rmse_m": {"1": "low"}}'),
         ("summary.json", "rmse_m")),  # fmt: skip
    ],
    ids=["inf-nees", "nan-heading", "truncated", "summary-wrong-type"],
)
def test_plot_refuses_a_damaged_mrclam_folder(mrclam_folder, capsys, damage, needles):
    assert main(["plot", str(mrclam_folder)]) == 0  # figures to keep
    damage(mrclam_folder)
    refused(capsys, ["plot", str(mrclam_folder)], mrclam_folder, needles)
