"""The write policy (issue 29, ``sim/runs/writes.py``): every file or folder a command writes is one the user
named or its documented default below the current folder, never an input of the same command, never a file
inside the run folder being written, never a node that is not a regular file, and ``--force`` replaces only a
folder that is a cdcl run.

Each refusal is checked as a user meets it: exit 2, one line on stderr naming the flag or key, and the scratch
folder byte for byte as it was (:func:`state`, hidden files included). The commands run in this process
(``sim.cli.main``) from a scratch current folder; almost every case is refused before anything is simulated,
so the file costs a few seconds.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

import sim
from sim.cli import main
from sim.runs.writes import WriteRefused, check_replaceable, default_run_folder, foreign_entries
from tests.conftest import PAPER10

QUICK = ("--no-rrd", "--no-figures")


def state(folder: Path) -> dict[str, object]:
    """Everything below ``folder``: each path with its kind, and a file's bytes (a FIFO is never opened)."""
    found: dict[str, object] = {}
    for path in sorted(folder.rglob("*")):
        key = str(path.relative_to(folder))
        if path.is_symlink():
            found[key] = ("link", os.readlink(path))
        elif path.is_fifo():
            found[key] = "fifo"
        elif path.is_dir():
            found[key] = "folder"
        else:
            found[key] = path.read_bytes()
    return found


def refused(capsys, *argv: object, needle: str) -> str:
    """Run ``cdcl argv``; it must exit 2 with one line on stderr that holds ``needle``. Returns the line."""
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 2, (code, captured.err)
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def here(tmp_path, monkeypatch) -> Path:
    """A scratch current folder holding ``S.toml`` (paper10) and a previous run ``D`` (known bytes)."""
    shutil.copy(PAPER10, tmp_path / "S.toml")
    (tmp_path / "D").mkdir()
    (tmp_path / "D" / "summary.json").write_text('{"scenario": "paper10", "old": true}\n')
    (tmp_path / "D" / "trajectory.npz").write_bytes(b"old arrays")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def named(here: Path, name: str) -> Path:
    """paper10 with ``name = <name>``, written as ``here/named.toml``."""
    text = (here / "S.toml").read_text()
    assert text.count('name = "paper10"') == 1
    path = here / "named.toml"
    path.write_text(text.replace('name = "paper10"', f"name = {name!r}".replace("'", '"')))
    return path


# ------------------------------------------------------------------------------------------------------------
# Inputs are never outputs


def test_the_scenario_as_rrd_is_refused(here, capsys):
    (here / "link.rrd").symlink_to("S.toml")  # by another name: the same file
    os.link(here / "S.toml", here / "hard.rrd")  # a hard link: the same inode
    before = state(here)
    for rrd in ("S.toml", "link.rrd", "hard.rrd"):
        refused(capsys, "run", "S.toml", "--rrd", rrd, needle=f"--rrd {rrd}: is the scenario file")
        assert state(here) == before


@pytest.mark.parametrize("command", ["run", "montecarlo"])
def test_a_run_folder_holding_the_scenario_is_refused(here, capsys, command):
    shutil.copy(here / "S.toml", here / "D" / "S.toml")
    before = state(here)
    extra = ["--runs", "2"] if command == "montecarlo" else []
    refused(capsys, command, "D/S.toml", "--out", "D", *extra, needle="--out D: holds the scenario file")
    refused(capsys, command, "S.toml", "--out", "S.toml", *extra, needle="--out S.toml: is the scenario file")
    assert state(here) == before


def test_render_and_tstar_never_write_over_the_scenario(here, capsys):
    shutil.copy(here / "S.toml", here / "s.png")  # a scenario file may have any name
    shutil.copy(here / "S.toml", here / "D" / "tstar.json")
    before = state(here)
    refused(capsys, "render", "s.png", "s.png", needle="OUT s.png: is the scenario file")
    refused(capsys, "tstar", "D/tstar.json", "--out", "D", needle="--out D: tstar.json there is the scenario file")
    assert state(here) == before


def test_mrclam_writes_neither_into_nor_over_its_dataset(here, capsys):
    (here / "data").mkdir()
    (here / "data" / "Robot1_Groundtruth.dat").write_text("# time x y heading\n")
    before = state(here)
    refused(capsys, "mrclam", "data", "--out", "data", needle="--out data: is the dataset folder")
    refused(capsys, "mrclam", "data", "--out", "data/run", needle="--out data/run: overlaps the dataset folder")
    assert state(here) == before


# ------------------------------------------------------------------------------------------------------------
# Outputs do not overlap


@pytest.mark.parametrize("inside", ["summary.json", "trajectory.npz", "sub/x.rrd"])
def test_rrd_inside_the_run_folder_is_refused(here, capsys, inside):
    before = state(here)
    refused(capsys, "run", "S.toml", "--out", "D", "--rrd", f"D/{inside}", needle=f"--rrd D/{inside}: is inside the "
            "run folder --out D")  # fmt: skip
    assert state(here) == before


@pytest.mark.parametrize("exists", [True, False])
def test_rrd_equal_to_out_is_refused(here, capsys, exists):
    out = "D" if exists else "new"
    before = state(here)
    refused(capsys, "run", "S.toml", "--out", out, "--rrd", out, needle=f"--rrd {out}: is also --out {out}")
    refused(capsys, "run", "S.toml", "--out", f"{out}/sub", "--rrd", out, needle=f"--out {out}/sub")  # below a file
    assert state(here) == before


# ------------------------------------------------------------------------------------------------------------
# Only regular files are replaced


def test_rrd_a_fifo_is_refused_and_left_a_fifo(here, capsys):
    os.mkfifo(here / "pipe")
    before = state(here)
    refused(capsys, "run", "S.toml", "--out", "new", "--rrd", "pipe", needle="--rrd pipe: is a FIFO")
    assert state(here) == before and (here / "pipe").is_fifo()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["render", "S.toml", "pipe.png"], "OUT pipe.png: is a FIFO"),
        (["generate", "pipe.toml", "--followers", "4", "--force"], "OUT pipe.toml: is a FIFO"),
        (["tstar", "S.toml", "--out", "pipe"], "--out pipe: is a FIFO"),
        (["montecarlo", "S.toml", "--runs", "2", "--out", "pipe"], "--out pipe: is a FIFO"),
        (["run", "S.toml", "--out", "pipe"], "--out pipe: is a FIFO"),
    ],
)
def test_every_command_refuses_a_fifo_target(here, capsys, argv, needle):
    for name in ("pipe", "pipe.png", "pipe.toml"):
        os.mkfifo(here / name)
    before = state(here)
    refused(capsys, *argv, needle=needle)
    assert state(here) == before


@pytest.mark.parametrize("name", ["tstar.json", "runs-0123abcd.jsonl"])
def test_tstar_refuses_a_fifo_where_it_writes_in_its_folder(here, capsys, name):
    os.mkfifo(here / "D" / name)  # tstar.json is replaced, a journal appended to: either would block or clobber
    before = state(here)
    refused(capsys, "tstar", "S.toml", "--out", "D", needle=f"--out D/{name}: is a FIFO")
    assert state(here) == before


def test_plot_refuses_a_figures_file(here, capsys):
    (here / "D" / "figures").write_text("not a folder\n")
    before = state(here)
    refused(capsys, "plot", "D", needle="RUN_DIR D/figures: is a file")
    assert state(here) == before


# ------------------------------------------------------------------------------------------------------------
# Scenario names are one folder name


@pytest.mark.parametrize("name", ["../../x", "/abs", "a/b", "..", ".hidden", "-flag"])
@pytest.mark.parametrize("command", [["check"], ["run", "--force"], ["montecarlo", "--runs", "2", "--force"]])
def test_a_name_that_is_not_one_folder_name_is_refused(here, capsys, monkeypatch, name, command):
    deep = here / "a" / "b"
    deep.mkdir(parents=True)
    scenario = named(here, name)
    monkeypatch.chdir(deep)  # "../../x" would be here/x
    before = state(here)
    line = refused(capsys, command[0], scenario, *command[1:], needle="named.toml: name: expected one folder name")
    assert repr(name).replace("'", '"') in line
    assert state(here) == before


def test_the_default_run_folder_is_below_runs(here):
    assert default_run_folder("paper10", "-montecarlo") == Path("runs/paper10-montecarlo")
    for name in ("../x", "/abs", "a/b", "", ".."):  # a scenario built around the rules meets them here
        with pytest.raises(WriteRefused, match="scenario name"):
            default_run_folder(name)


# ------------------------------------------------------------------------------------------------------------
# --force replaces a cdcl run only


@pytest.mark.parametrize(
    "command",
    [["run", "S.toml", *QUICK], ["montecarlo", "S.toml", "--runs", "2"], ["mrclam", "data"]],
)
@pytest.mark.parametrize("force", [True, False])
def test_a_folder_that_is_no_cdcl_run_is_never_replaced(here, capsys, command, force):
    (here / "data").mkdir()
    (here / "notes").mkdir()
    (here / "notes" / "thesis.tex").write_text("precious\n")
    before = state(here)
    refused(capsys, *command, "--out", "notes", *(["--force"] if force else []), needle="--out notes: holds files "
            "that are not a cdcl run (thesis.tex)")  # fmt: skip
    assert state(here) == before


def test_a_default_folder_that_is_no_cdcl_run_is_never_replaced(here, capsys):
    (here / "runs" / "paper10").mkdir(parents=True)
    (here / "runs" / "paper10" / "thesis.tex").write_text("precious\n")
    before = state(here)
    refused(capsys, "run", "S.toml", "--force", *QUICK, needle="--out runs/paper10: holds files that are not a cdcl")
    assert state(here) == before


def test_a_run_with_foreign_files_is_replaced_only_with_force(here, capsys):
    (here / "D" / "notes.txt").write_text("mine\n")
    before = state(here)
    refused(capsys, "run", "S.toml", "--out", "D", *QUICK, needle="--out D: holds a cdcl run and files no cdcl "
            "command writes (notes.txt)")  # fmt: skip
    assert state(here) == before
    assert main(["run", "S.toml", "--out", "D", "--force", *QUICK]) == 0
    assert sorted(p.name for p in (here / "D").iterdir()) == ["summary.json", "trajectory.npz"]
    assert '"old"' not in (here / "D" / "summary.json").read_text()


def test_foreign_entries_know_every_file_a_run_writes(tmp_path):
    run = tmp_path / "run"
    (run / "figures").mkdir(parents=True)
    for name in ("summary.json", "trajectory.npz", "run.rrd", "montecarlo.json", "envelope.npz", "tstar.json",
                 "runs-abc.jsonl", ".summary.json.x1.tmp", "figures/paths.png", "figures/.nees.png.x.tmp"):  # fmt: skip
        (run / name).write_bytes(b"")
    assert foreign_entries(run) == []
    check_replaceable(run, force=False)
    (run / "figures" / "notes.txt").write_text("")
    os.symlink(tmp_path, run / "envelope.npz.link")
    assert foreign_entries(run) == ["envelope.npz.link", "figures/notes.txt"]
    with pytest.raises(WriteRefused, match="holds a cdcl run and files"):
        check_replaceable(run, force=False)
    check_replaceable(run, force=True)
    (run / "summary.json").unlink()
    for marker in ("montecarlo.json", "tstar.json"):
        (run / marker).unlink()
    with pytest.raises(WriteRefused, match="not a cdcl run"):  # the markers gone: no cdcl run, force or not
        check_replaceable(run, force=True)


def test_generate_force_replaces_only_a_file_generate_wrote(here, capsys):
    before = state(here)
    refused(capsys, "generate", "S.toml", "--followers", "4", "--force", needle="OUT: S.toml was not written by cdcl "
            "generate")  # fmt: skip
    assert state(here) == before
    assert main(["generate", "g.toml", "--followers", "4"]) == 0
    assert main(["generate", "g.toml", "--followers", "5", "--force"]) == 0
    assert "generated_lattice_5f" in (here / "g.toml").read_text()


def test_the_library_save_refuses_a_folder_holding_the_scenario(here):
    shutil.copy(here / "S.toml", here / "D" / "S.toml")
    run = sim.run(sim.load(here / "D" / "S.toml"), duration=0.5)
    before = state(here)
    with pytest.raises(WriteRefused, match="out D: holds the scenario file"):
        run.save("D", rrd=False, figures=False)
    assert state(here) == before
