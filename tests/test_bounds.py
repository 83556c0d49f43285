"""Bounds checked before any work (issue 29, item 2): every size a user can ask for is refused, in one line
naming the key, flag or file and exit code 2, before anything is allocated, blocked on or written.

Physics steps per control step and lidar rays (``sim/scenario/rules.py``, bounds in
``sim/plants/mujoco/config.py``), runs of ``tstar`` and ``montecarlo`` (``sim/compose/run.py``'s
``MAX_RUNS``; their futures are submitted a window at a time, ``sim/studies/montecarlo.py``), the memory of
``generate`` (the Delaunay link weighed in chunks, ``control/formation.py``) and of ``check`` (the dense
eigenvalues of A, ``sim/studies/check.py``), scenario and MRCLAM file sizes and kinds (``sim/core/files.py``)
and MRCLAM time spans (``sim/datasets/mrclam/loader.py``). The cases that would block or allocate without
their bound run the command line in a process, with a timeout or an address-space limit.
"""

from __future__ import annotations

import _thread
import hashlib
import itertools
import os
import re
import resource
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from tests.conftest import ROOT

PAPER10 = ROOT / "scenarios" / "paper10.toml"
MUJOCO = ROOT / "scenarios" / "paper10_mujoco.toml"


def one_line_exit_2(capsys, args: list[str], pattern: str) -> str:
    """Run ``cdcl args`` in this process: exit 2 and one line on stderr matching ``pattern``."""
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert re.search(pattern, err), err
    return err


def with_key(tmp_path: Path, source: Path, key: str, value: str) -> Path:
    """``source`` with the line ``key = ...`` set to ``value`` (the key must be on a line of its own)."""
    text = source.read_text(encoding="utf-8")
    changed, n = re.subn(rf"(?m)^{key} = [^\n]*$", f"{key} = {value}", text)
    assert n == 1, key
    path = tmp_path / "bad.toml"
    path.write_text(changed, encoding="utf-8")
    return path


def limited(gigabytes: float):
    """A ``preexec_fn`` limiting the child's address space: an allocation beyond it fails at once."""

    def limit() -> None:
        size = int(gigabytes * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (size, size))

    return limit


def cli_process(args: list[str], timeout: float = 60.0, gigabytes: float | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *args], capture_output=True, text=True, timeout=timeout, env=env,
        cwd=ROOT, preexec_fn=None if gigabytes is None else limited(gigabytes),
    )  # fmt: skip


# --- physics steps and lidar rays ---------------------------------------------------------------------------


def test_a_physics_rate_that_would_hang_mj_step_is_refused_before_the_run(tmp_path, capsys):
    path = with_key(tmp_path, MUJOCO, "physics_rate_hz", "1e9")
    out = tmp_path / "out"
    one_line_exit_2(capsys, ["run", str(path), "--out", str(out)],
                    r"^error: bad\.toml: plant\.physics_rate_hz: expected at most 1000 physics steps per control "
                    r"step \(time\.dt = 0\.1 s\), i\.e\. physics_rate_hz <= 10000 Hz, got 1e\+09 Hz")  # fmt: skip
    assert not out.exists()
    # the bound itself is accepted (10,000 Hz at dt 0.1 s: 1,000 steps; 200 per 50-Hz tick)
    assert main(["check", str(with_key(tmp_path, MUJOCO, "physics_rate_hz", "10000.0"))]) == 0
    capsys.readouterr()


def test_the_settle_counts_when_dt_is_shorter_than_it(tmp_path, capsys):
    """dt = 0.05 s: the 0.1-s settle at construction is the longest call, so it sets the bound."""
    text = MUJOCO.read_text(encoding="utf-8")
    text = re.sub(r"(?m)^dt = .*$", "dt = 0.05", text)
    text = re.sub(r"(?m)^measurement_period = .*$", "measurement_period = 0.1", text)
    text = re.sub(r"(?m)^control_rate_hz = .*$", "control_rate_hz = 100.0", text)
    text = re.sub(r"(?m)^physics_rate_hz = .*$", "physics_rate_hz = 15000.0", text)  # 750 per dt, 1,500 settling
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    one_line_exit_2(capsys, ["check", str(path)], r"plant\.physics_rate_hz: .*\(the plant's 0\.1 s settle\)")


def test_a_point_plant_does_not_bound_the_physics_keys_but_plant_mujoco_does(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(PAPER10.read_text(encoding="utf-8") + "physics_rate_hz = 1e9\n")  # [plant] is the last section
    assert main(["check", str(path)]) == 0  # no physics runs
    capsys.readouterr()
    out = tmp_path / "out"
    one_line_exit_2(capsys, ["run", str(path), "--plant", "mujoco", "--out", str(out)], r"plant\.physics_rate_hz:")
    assert not out.exists()


def test_lidar_rays_that_would_not_fit_are_refused_without_allocating(tmp_path):
    """In a process limited to 1.5 GB of address space: the old code died there of a MemoryError traceback
    (1e8 rays are 2.4 GB of ring directions alone); the bound refuses the file as it is read."""
    path = with_key(tmp_path, MUJOCO, "lidar_rays", "100000000")
    out = tmp_path / "out"
    p = cli_process(["run", str(path), "--out", str(out), "--no-rrd", "--no-figures"], gigabytes=1.5)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    assert "bad.toml: plant.lidar_rays: expected at most 36000 rays per scan (0.01 deg), got 100000000" in p.stderr
    assert not out.exists()


def test_lidar_rays_times_robots_are_bounded_by_the_scan_memory():
    from sim.plants.mujoco.config import LIDAR_BYTES_PER_RAY_SCANNED, LIDAR_SCAN_BYTES, PlantConfig
    from sim.scenario import ScenarioError
    from sim.scenario.rules import check_plant_size

    plant = PlantConfig(kind="mujoco", lidar_rays=36_000)
    most = LIDAR_SCAN_BYTES // (LIDAR_BYTES_PER_RAY_SCANNED * 36_000)  # 116 robots
    check_plant_size((None,) * most, {"plant": plant}, "f.toml")
    with pytest.raises(ScenarioError, match=rf"^f\.toml: plant\.lidar_rays: expected at most 116 rays for "
                       rf"{most * 310} robots, got 36000: a scan would take about"):  # fmt: skip
        check_plant_size((None,) * (most * 310), {"plant": plant}, "f.toml")
    with pytest.raises(ScenarioError, match=r"plant\.lidar_rays: expected at most \d+ rays for 117 robots"):
        check_plant_size((None,) * (most + 1), {"plant": plant}, "f.toml")
    check_plant_size((None,) * 10**6, {"plant": PlantConfig(kind="point", lidar_rays=36_000)}, "f.toml")


# --- runs of tstar and montecarlo ---------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["tstar", "montecarlo"])
@pytest.mark.parametrize("runs", ["1e9", "1000000000", "100001", "0"])
def test_runs_beyond_the_maximum_are_refused_by_the_flag(tmp_path, capsys, command, runs):
    out = tmp_path / "out"
    one_line_exit_2(capsys, [command, str(PAPER10), "--runs", runs, "--out", str(out)],
                    rf"^error: cdcl {command}: argument --runs: expected an integer in \[1, 100000\], "
                    rf"got '{runs}'")  # fmt: skip
    assert not out.exists()


def test_runs_beyond_the_maximum_are_refused_by_the_library():
    import sim
    from sim.api import ApiError

    for study in (sim.tstar, sim.montecarlo):
        with pytest.raises(ApiError, match=r"^runs: expected at most 100000, got 1000000000$"):
            study(PAPER10, runs=10**9)


class Pulled:
    """An endless stream of tasks that counts how many were taken."""

    def __init__(self) -> None:
        self.taken = 0

    def __iter__(self):
        for m in itertools.count():
            self.taken = m + 1
            yield (m,)


def test_the_local_pool_submits_a_bounded_window_of_runs():
    """An endless task stream: eager submission would never return; a window takes a few more than it yields."""
    from sim.studies.montecarlo import IN_FLIGHT_PER_WORKER, LocalExecutor

    executor = LocalExecutor(workers=2)
    tasks = Pulled()
    try:
        seen = []
        for i, value in executor.run(abs, tasks, stop=lambda: len(seen) >= 30):
            assert value == i
            seen.append(i)
            assert tasks.taken <= len(seen) + IN_FLIGHT_PER_WORKER * 2  # never more than the window ahead
    finally:
        executor.close()
    assert len(set(seen)) == 30 and max(seen) < 30 + IN_FLIGHT_PER_WORKER * 2  # in the order runs finish


def test_the_dask_executor_submits_a_bounded_window_of_runs():
    from distributed import Client, LocalCluster

    from sim.studies.montecarlo import DASK_MIN_WINDOW, DaskExecutor

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            executor = DaskExecutor(client)
            tasks, seen = Pulled(), []
            for i, value in executor.run(abs, tasks, stop=lambda: len(seen) >= 40):
                assert value == i
                seen.append(i)
                assert tasks.taken <= len(seen) + DASK_MIN_WINDOW
    assert len(set(seen)) == 40 and max(seen) < 40 + DASK_MIN_WINDOW


# --- generate and check ------------------------------------------------------------------------------------


def test_the_delaunay_link_is_weighed_in_chunks_of_bounded_memory(monkeypatch):
    """20,000 followers: the link's (F, C, ...) arrays all at once peaked at 1.3 GB; in chunks, under 300 MB.
    The chunked result is the same as in one chunk."""
    from control import formation
    from sim.scenario.generate import GenerateOptions, place_followers

    triangle, followers = place_followers(GenerateOptions(followers=20_000), margin=1.5)
    points = np.vstack([triangle, followers])
    rows = np.arange(3, points.shape[0])
    tracemalloc.start()
    try:
        chunked = formation.best_link_triples(points, rows)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 300 * 2**20, f"{peak / 2**20:.0f} MiB"
    monkeypatch.setattr(formation, "LINK_CANDIDATES", 10**12)  # one chunk
    whole = formation.best_link_triples(points[:3003], rows[:3000])
    monkeypatch.setattr(formation, "LINK_CANDIDATES", 7)  # a follower at a time
    np.testing.assert_array_equal(formation.best_link_triples(points[:3003], rows[:3000])[0], whole[0])
    assert chunked[0].shape == (20_000, 3) and (chunked[1] > formation.INSIDE_TOL).all()


@pytest.mark.slow
def test_generate_writes_the_advertised_maximum_within_two_gigabytes(tmp_path):
    """100,000 followers (the maximum of --followers) in a process limited to 2 GB of address space: about
    360 MB resident and 2 minutes on a loaded 2-core machine; all at once the link took over 6 GB. Above
    20,000 followers the safe-defaults rule does not run (sim/studies/defaults.py): the choices are given."""
    out = tmp_path / "g.toml"
    p = cli_process(["generate", str(out), "--followers", "100000", "--anchors", "0", "--travel-time", "900"],
                    timeout=1200, gigabytes=2.0)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "(100003 agents," in p.stdout and out.stat().st_size > 10**7


def test_too_many_followers_are_refused_by_generate(tmp_path, capsys):
    out = tmp_path / "g.toml"
    one_line_exit_2(capsys, ["generate", str(out), "--followers", "100001"],
                    r"^error: --followers: expected an integer in \[1, 100000\], got 100001$")  # fmt: skip
    assert not out.exists()


def test_the_spectral_radius_from_the_modes_of_a_is_that_of_the_loop_matrix(paper10_formation):
    from control.laws import follower_loop_matrix, spectral_radius
    from sim.compose import Setup
    from sim.scenario.generate import GenerateOptions, generate
    from sim.scenario.schema import parse_scenario

    big = Setup.from_scenario(parse_scenario(generate(GenerateOptions(followers=150, seed=3)), "g.toml")).formation
    for f, (g1, g2, dt) in ((paper10_formation, (6.0, 9.0, 0.1)), (big, (6.0, 9.0, 0.1)), (big, (2.0, 30.0, 0.3))):
        dense = float(np.max(np.abs(np.linalg.eigvals(follower_loop_matrix(f, g1, g2, dt)))))
        assert spectral_radius(f, g1, g2, dt) == pytest.approx(dense, rel=1e-9)
        assert spectral_radius(f, g1, g2, dt, f.eig_A()) == pytest.approx(dense, rel=1e-9)


def test_check_skips_the_dense_eigenvalues_over_the_memory_limit(paper10_setup, monkeypatch):
    from sim.studies.check import check_report

    dense = check_report(paper10_setup)
    assert dense["agents"] == 10 and len(dense["eig_A"]) == 7
    assert dense["spectral_radius_method"] == "dense eigenvalues of A"
    monkeypatch.setenv("CDCL_MAX_MEMORY_GB", "3e-6")  # 40 x 10² bytes = 4e-6 GB
    sparse = check_report(paper10_setup)
    assert "eig_A" not in sparse
    assert sparse["eig_A_skipped"] == ("the eigenvalues of A were not computed: they need about 4e-06 GB, over "
                                       "the limit of 3e-06 GB (CDCL_MAX_MEMORY_GB)")  # fmt: skip
    assert sparse["spectral_radius_method"].startswith("ARPACK")
    assert sparse["spectral_radius"] == pytest.approx(dense["spectral_radius"], rel=1e-12)


def slow_c_call() -> float:
    """A call into C that neither checks for signals nor is short: PBKDF2 of a million rounds (seconds)."""
    return len(hashlib.pbkdf2_hmac("sha256", b"cdcl", b"bounds", 1_000_000))


def test_an_interrupt_stops_the_wait_for_a_long_c_call():
    from sim.core import interrupts
    from sim.core.blocking import interruptible

    start = time.perf_counter()
    assert interruptible(slow_c_call) == 32
    alone = time.perf_counter() - start
    assert alone > 0.3  # long enough that an interrupt at 0.05 s is seen well before it ends
    timer = threading.Timer(0.05, _thread.interrupt_main)  # SIGINT's handler, as if Ctrl-C were pressed
    start = time.perf_counter()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            interruptible(slow_c_call)
        assert time.perf_counter() - start < 0.05 + alone / 2
    finally:
        timer.join()
        interrupts.clear()  # main() of an earlier test installed the handler that raises the flag
    with pytest.raises(ZeroDivisionError):  # the call's own error comes back to the caller
        interruptible(divmod, 1, 0)


# --- files ----------------------------------------------------------------------------------------------------


def test_a_fifo_scenario_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    p = cli_process(["check", str(fifo)], timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr == f"error: {fifo}: is a FIFO (named pipe), not a scenario file\n"


@pytest.mark.parametrize(("path", "kind"), [("/dev/zero", "a character device"), ("DIR", "a directory")])
def test_a_device_or_a_folder_is_refused_without_opening_it(tmp_path, capsys, monkeypatch, path, kind):
    path = str(tmp_path) if path == "DIR" else path
    out = tmp_path / "out"

    def no_open(*args, **kwargs):
        raise AssertionError(f"opened {args[0]}")

    monkeypatch.setattr(os, "open", no_open)  # the stat alone refuses it
    pattern = rf"^error: {re.escape(path)}: is {kind}, not a scenario file$"
    one_line_exit_2(capsys, ["run", path, "--out", str(out)], pattern)
    assert not out.exists()


def test_a_scenario_over_the_size_limit_is_refused_before_reading(tmp_path, capsys):
    from sim.scenario.config import MAX_SCENARIO_BYTES

    path = tmp_path / "huge.toml"
    with open(path, "wb") as f:  # sparse: no disk used, and reading it would be 9 MiB of zeros
        f.truncate(MAX_SCENARIO_BYTES + 1)
    one_line_exit_2(capsys, ["check", str(path)],
                    r"huge\.toml: 8,388,609 bytes, over the limit of 8,388,608 bytes \(8 MiB\) for a scenario file$")
    path.write_bytes(PAPER10.read_bytes().ljust(MAX_SCENARIO_BYTES, b"\n"))  # at the limit: read
    assert main(["check", str(path)]) == 0
    capsys.readouterr()


# --- MRCLAM ---------------------------------------------------------------------------------------------------


def write_dataset(folder: Path, t0: float = 1248272272.0, rows: int = 50) -> Path:
    """A small MRCLAM-shaped dataset: barcodes of subjects 1-20, 15 landmarks, 5 robots standing still,
    each measuring landmark 6 every 0.5 s."""
    folder.mkdir()
    (folder / "Barcodes.dat").write_text("".join(f"{s} {100 + s}\n" for s in range(1, 21)))
    (folder / "Landmark_Groundtruth.dat").write_text("".join(f"{s} {s}.0 1.0 0.001 0.001\n" for s in range(6, 21)))
    t = t0 + 0.1 * np.arange(rows)
    for r in range(1, 6):
        (folder / f"Robot{r}_Groundtruth.dat").write_text("".join(f"{x:.3f} {r}.0 0.0 0.0\n" for x in t))
        (folder / f"Robot{r}_Odometry.dat").write_text("".join(f"{x:.3f} 0.0 0.0\n" for x in t))
        (folder / f"Robot{r}_Measurement.dat").write_text("".join(f"{x:.3f} 106 2.0 0.1\n" for x in t[::5]))
    return folder


def test_mrclam_times_spanning_more_than_a_day_are_refused(tmp_path, capsys):
    from sim.datasets.mrclam import loader

    data = write_dataset(tmp_path / "set")
    assert loader.load_dataset(data).duration > 0  # the dataset is valid as written
    odo = data / "Robot3_Odometry.dat"
    odo.write_text(odo.read_text() + "2248272272.000 0.0 0.0\n")  # 1e9 s after the start
    out = tmp_path / "out"
    one_line_exit_2(capsys, ["mrclam", str(data), "--out", str(out)],
                    rf"^error: {re.escape(str(odo))}: times span 1e\+09 s \(from 1248272272 s in "
                    r"Robot1_Groundtruth\.dat to 2248272272 s here\); expected at most 86400 s")  # fmt: skip
    assert not out.exists()


def test_a_mrclam_table_that_is_a_fifo_or_too_large_is_refused(tmp_path):
    from sim.datasets.mrclam import loader

    data = write_dataset(tmp_path / "set")
    table = data / "Robot2_Measurement.dat"
    table.unlink()
    os.mkfifo(table)
    out = tmp_path / "out"
    p = cli_process(["mrclam", str(data), "--out", str(out)], timeout=60)
    assert p.returncode == 2
    assert p.stderr == f"error: {table}: is a FIFO (named pipe), not a table file of an MRCLAM dataset\n"
    assert not out.exists()
    table.unlink()
    with open(table, "wb") as f:
        f.truncate(loader.MAX_FILE_BYTES + 1)
    pattern = rf"^{re.escape(str(table))}: 67,108,865 bytes, over the limit of 67,108,864 bytes \(64 MiB\) for a table"
    with pytest.raises(loader.DatasetError, match=pattern):
        loader.load_dataset(data)


@pytest.mark.parametrize(("source", "key", "value", "most"), [
    (ROOT / "scenarios" / "paper10.toml", "range_std", "1e308", r"1e\+06 \[m\]"),
    (ROOT / "scenarios" / "paper10.toml", "process_accel_std", "2e6", r"1e\+06 \[m/s\^2\]"),
    (ROOT / "scenarios" / "paper10.toml", "azimuth_std", "3.2", r"3\.14159 \[rad\]"),
    (MUJOCO, "compass_std", "1e160", r"3\.14159 \[rad\]"),
])  # fmt: skip
def test_a_standard_deviation_whose_variance_would_overflow_is_refused(tmp_path, capsys, source, key, value, most):
    """The fuzzer's finds: a std of 1e160 or more squared to inf inside the filters and crashed the run after
    check had accepted it. The ceiling (1e6 of its unit, π for an angle) is one line naming the key."""
    path = with_key(tmp_path, source, key, value)
    one_line_exit_2(capsys, ["check", str(path)], rf"^error: bad\.toml: [a-z]+\.{key}: expected .*<= {most}, got ")


def test_a_standard_deviation_at_its_ceiling_is_accepted(tmp_path, capsys):
    path = with_key(tmp_path, ROOT / "scenarios" / "paper10.toml", "azimuth_std", "3.141592653589793")
    assert main(["check", str(path)]) == 0, capsys.readouterr().err


def test_the_agent_limit_takes_ten_thousand_followers_and_refuses_more_in_one_line(capsys, monkeypatch, tmp_path):
    from sim.compose import run_limit

    assert run_limit("agents") >= 10_003  # issue 28's 10,000 followers with 1,500 anchors
    monkeypatch.setenv("CDCL_MAX_AGENTS", "9")
    one_line_exit_2(capsys, ["run", str(PAPER10), "--no-rrd", "--no-figures", "--out", str(tmp_path / "o")],
                    r"^error: .*paper10\.toml: 10 agents, over the limit of 9 \(set CDCL_MAX_AGENTS to raise it\)$")


def test_the_largest_runs_log_float32_and_agree_with_float64(paper10_setup, monkeypatch):
    from sim.compose import RunOptions, run_size
    from sim.compose import run as run_module
    from sim.episode import run_episode

    options = RunOptions(seed=3, estimator="decentralized", duration=8.0)
    full = run_episode(paper10_setup, options)
    size64 = run_size(paper10_setup, options.resolved(paper10_setup.scenario))[2]
    monkeypatch.setattr(run_module, "LOG_FLOAT32_ABOVE", 1.0)
    assert run_size(paper10_setup, options.resolved(paper10_setup.scenario))[2] == size64 / 2
    half = run_episode(paper10_setup, options)
    assert full.r.dtype == np.float64 and half.r.dtype == half.P.dtype == half.r_ht.dtype == np.float32
    # the loop itself is float64 either way: only the logs are rounded
    for name in ("r", "v", "r_hat", "v_hat", "r_ht", "v_ht", "u", "P"):
        np.testing.assert_allclose(getattr(half, name), getattr(full, name), rtol=1e-6, atol=1e-6)
    assert half.safety.safe == full.safety.safe
    np.testing.assert_allclose(half.safety.max_deviation, full.safety.max_deviation, rtol=1e-4, atol=1e-5)


def test_the_monitor_and_the_certificate_in_blocks_agree_with_all_at_once(paper10_setup, monkeypatch):
    from control import safety
    from sim.compose import RunOptions
    from sim.episode import run_episode

    result = run_episode(paper10_setup, RunOptions(seed=1, estimator="decentralized", duration=6.0))
    f, plan = paper10_setup.formation, paper10_setup.plan
    r, r_ht, K = result.r, result.r_ht, result.t.size
    deviation = np.linalg.norm(r - r_ht, axis=-1)
    worst = int(np.argmax(deviation.max(axis=0)))
    exempt = np.full(f.n_agents, K)
    exempt[worst] = K // 3  # the worst agent exempt from a third of the run on (a failed robot)
    deviation[K // 3 :, worst] = 0.0  # what the monitor must do with it, all steps at once
    containment = f.containment(r)
    containment[K // 3 :, f.contained_index == worst] = np.inf  # an exempt agent leaves containment too
    Q, _ = f.transform.solve(plan.state(np.linspace(0.0, plan.travel_time, 101))[0])
    Q = Q[::-1]  # the tightest containment (t = 0 on paper10) in the last block
    _, distance = safety.containment_lower_bound(f.reference[f.leader_index], f.reference[f.contained_index], Q, 0.5)
    t, row, k = np.unravel_index(np.argmin(distance), distance.shape)
    monkeypatch.setattr(safety, "MONITOR_BUDGET", 7 * f.n_agents)  # blocks of 7 steps, of 2 plan samples
    report = safety.monitor(f, r, r_ht, 0.5, 0.5, exempt)
    np.testing.assert_array_equal(report.max_deviation, deviation.max(axis=-1))
    np.testing.assert_array_equal(report.worst_deviation, deviation.argmax(axis=-1))
    np.testing.assert_array_equal(report.min_containment, containment.min(axis=-1))
    np.testing.assert_array_equal(report.worst_containment, f.contained_index[containment.argmin(axis=-1)])
    cert = safety.certificate(f, Q, 0.5, 0.5)
    assert cert.containment_distance == distance[t, row, k] and t > 90
    assert cert.worst == (int(f.contained_index[row]), int(k), int(t))
    assert cert.d_min == np.min(safety.pairwise_distances(f.reference))
