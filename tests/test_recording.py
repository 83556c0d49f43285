"""Rerun recordings (issue 5): read ``run.rrd`` back and compare what it holds with ``trajectory.npz``.

Also the property that a run without recording and figures never imports rerun or matplotlib.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from sim.compose import RunOptions, Setup, localization_pairs
from sim.core.atomic import write_json
from sim.episode import run_episode
from sim.runs.episode import summarize, write_trajectory
from sim.scenario.schema import revise
from sim.viz import viewer
from sim.viz.recording import record_episode
from sim.viz.recording_common import CHI2_2DOF_95, covariance_ellipses
from sim.viz.viewer import RecordingError
from tests.conftest import PAPER10, ROOT

SEED = 3
STEP = 100  # the step whose values are compared (t = 10 s)


def write_run(folder: Path, setup: Setup, options: RunOptions, **streams) -> tuple[Path, object]:
    """A run folder as ``cdcl run`` writes it: trajectory.npz, summary.json, run.rrd."""
    result = run_episode(setup, options)
    summary = summarize(setup, result)
    write_trajectory(folder / "trajectory.npz", setup, result)
    write_json(folder / "summary.json", summary)
    record_episode(folder / "run.rrd", setup, result, summary, **streams)
    return folder, result


@pytest.fixture(scope="module")
def run(tmp_path_factory, paper10_setup):
    folder, result = write_run(tmp_path_factory.mktemp("joint"), paper10_setup, RunOptions(seed=SEED))
    with np.load(folder / "trajectory.npz") as z:
        traj = {k: z[k] for k in z.files}
    return folder, result, traj, read_rrd(folder / "run.rrd")


def read_rrd(path: Path) -> dict[str, dict]:
    """Entity path -> {"static": {column: value of the single row}, "temporal": {column: list over rows}}.

    Rows of an entity's temporal chunks are concatenated and sorted by ``step``.
    """
    static: dict[str, dict] = defaultdict(dict)
    temporal: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        if chunk.is_static:
            for name in batch.schema.names:
                static[chunk.entity_path][name] = batch.column(name).to_pylist()[-1]
        else:
            temporal[chunk.entity_path].append(batch)
    out: dict[str, dict] = {}
    for entity in set(static) | set(temporal):
        columns: dict[str, list] = defaultdict(list)
        for batch in temporal.get(entity, []):
            for name in batch.schema.names:
                columns[name].extend(batch.column(name).to_pylist())
        if "step" in columns:
            order = np.argsort(columns["step"], kind="stable")
            columns = {k: [v[i] for i in order] for k, v in columns.items()}
        out[entity.lstrip("/")] = {"static": static.get(entity, {}), "temporal": dict(columns)}
    return out


def at_step(entity: dict, column: str, step: int):
    steps = entity["temporal"]["step"]
    return entity["temporal"][column][steps.index(step)]


def test_contract_entity_paths_exist(run):
    _, _, traj, rrd = run
    followers = [int(i) for i, role in zip(traj["ids"], traj["roles"], strict=True) if role == "follower"]
    expected = {
        "world/agents/true", "world/agents/estimated",
        "world/paths/true", "world/paths/estimated", "world/paths/desired",
        "world/leading_triangle/actual", "world/leading_triangle/desired",
        "world/graph/communication", "world/graph/localization",
        "plots/nees", "plots/safety/min_separation", "plots/safety/min_containment", "plots/safety/max_deviation",
        "run/scenario", "run/summary",
        *(f"world/covariance/{i}" for i in followers),
        *(f"plots/tracking_error/{int(i)}" for i in traj["ids"]),
        *(f"plots/estimation_error/{i}" for i in followers),
    }  # fmt: skip
    missing = expected - set(rrd)
    assert not missing, f"missing entities: {sorted(missing)}"
    assert not {f"world/covariance/{i}" for i in (1, 2, 3)} & set(rrd), "leaders have no estimated covariance"


def test_both_timelines_cover_every_step(run):
    _, _, traj, rrd = run
    true = rrd["world/agents/true"]["temporal"]
    assert true["step"] == list(range(traj["t"].size))
    sim_time_s = np.array([d.total_seconds() for d in true["sim_time"]])
    np.testing.assert_allclose(sim_time_s, traj["t"], atol=1e-6)


def test_agent_7_position_equals_trajectory(run):
    _, _, traj, rrd = run
    row = int(np.flatnonzero(traj["ids"] == 7)[0])
    agents = rrd["world/agents/true"]
    positions = np.array(at_step(agents, "Points2D:positions", STEP))
    # float32 in the recording: ~2e-6 m at 30 m
    np.testing.assert_allclose(positions[row], traj["r"][STEP, row], rtol=0, atol=1e-5)
    np.testing.assert_allclose(positions, traj["r"][STEP], rtol=0, atol=1e-5)
    assert agents["static"]["Points2D:labels"][row] == "7"
    estimated = np.array(at_step(rrd["world/agents/estimated"], "Points2D:positions", STEP))
    np.testing.assert_allclose(estimated, traj["r_hat"][STEP], rtol=0, atol=1e-5)


def _rgb(packed: int) -> tuple[int, int, int]:
    """Rerun's packed 0xRRGGBBAA colour as (r, g, b)."""
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def test_one_colour_per_agent_on_the_map_and_in_the_plots(run, paper10_setup):
    """Each agent's ε-disk, estimate, trail, ellipse and error series carry its own colour, distinct from
    every other agent's; the leaders have a halo in the role colour."""
    from sim.core.colors import LEADER, agent_colors

    _, _, traj, rrd = run
    static = rrd["world/agents/true"]["static"]
    assert static["Points2D:radii"] == pytest.approx([paper10_setup.scenario.safety.epsilon])
    expected = [tuple(int(c) for c in rgb) for rgb in agent_colors(traj["ids"].size)]
    assert len(set(expected)) == traj["ids"].size
    for entity in ("world/agents/true", "world/agents/estimated", "world/paths/true"):
        colors = rrd[entity]["static"][entity.split("/")[1] == "paths" and "LineStrips2D:colors" or "Points2D:colors"]
        assert [_rgb(c) for c in colors] == expected, entity
    for k, i in enumerate(traj["ids"]):
        names = rrd[f"plots/tracking_error/{int(i)}"]["static"]["SeriesLines:names"]
        assert names == [f"agent {int(i)} x [m]", f"agent {int(i)} y [m]", f"agent {int(i)} [m]"]
        assert _rgb(rrd[f"plots/tracking_error/{int(i)}"]["static"]["SeriesLines:colors"][2]) == expected[k]
        assert rrd[f"plots/tracking_error/{int(i)}"]["static"]["SeriesLines:visible_series"] == [False, False, True]
        if traj["roles"][k] == "follower":
            assert _rgb(rrd[f"world/covariance/{int(i)}"]["static"]["LineStrips2D:colors"][0]) == expected[k]
    assert _rgb(rrd["world/agents/leaders"]["static"]["Points2D:colors"][0]) == LEADER
    halos = np.array(at_step(rrd["world/agents/leaders"], "Points2D:positions", STEP))  # (3, 2)
    np.testing.assert_allclose(halos, traj["r"][STEP, traj["roles"] == "leader"], atol=1e-5)
    assert rrd["world/agents/leaders"]["static"]["Points2D:radii"] > static["Points2D:radii"]


def test_the_map_is_mirrored_for_display_and_its_data_stay_in_world_coordinates(run):
    _, _, traj, rrd = run
    assert rrd["world"]["static"]["Transform3D:scale"] == [pytest.approx([1.0, -1.0, 1.0])]
    true = np.array(at_step(rrd["world/agents/true"], "Points2D:positions", STEP))
    np.testing.assert_allclose(true, traj["r"][STEP], atol=1e-5)  # y as in the world, not flipped


def test_error_series_equal_trajectory(run):
    _, _, traj, rrd = run
    row = int(np.flatnonzero(traj["ids"] == 7)[0])
    e = traj["r_hat"][STEP, row] - traj["r"][STEP, row]
    logged = at_step(rrd["plots/estimation_error/7"], "Scalars:scalars", STEP)
    np.testing.assert_allclose(logged, [e[0], e[1], np.linalg.norm(e)], rtol=1e-12, atol=1e-12)
    d = traj["r"][STEP, row] - traj["r_ht"][STEP, row]
    logged = at_step(rrd["plots/tracking_error/7"], "Scalars:scalars", STEP)
    np.testing.assert_allclose(logged, [d[0], d[1], np.linalg.norm(d)], rtol=1e-12, atol=1e-12)
    names = rrd["plots/tracking_error/7"]["static"]["SeriesLines:names"]
    assert names == ["agent 7 x [m]", "agent 7 y [m]", "agent 7 [m]"]


def test_paths_grow_by_one_segment_per_step(run):
    _, _, traj, rrd = run
    for name, key in (("true", "r"), ("estimated", "r_hat"), ("desired", "r_ht")):
        segments = np.array(at_step(rrd[f"world/paths/{name}"], "LineStrips2D:strips", STEP))  # (N, 2, 2)
        np.testing.assert_allclose(segments[:, 0], traj[key][STEP - 1], atol=1e-5)
        np.testing.assert_allclose(segments[:, 1], traj[key][STEP], atol=1e-5)
    assert rrd["world/paths/true"]["temporal"]["step"] == list(range(1, traj["t"].size))


def test_covariance_ellipse_is_the_95_percent_contour(run):
    _, _, traj, rrd = run
    row = int(np.flatnonzero(traj["ids"] == 7)[0])
    strip = np.array(at_step(rrd["world/covariance/7"], "LineStrips2D:strips", STEP))[0]  # (n, 2)
    np.testing.assert_array_equal(strip[0], strip[-1])  # closed
    d = strip - traj["r_hat"][STEP, row]
    q = np.einsum("ni,ij,nj->n", d, np.linalg.inv(traj["P"][STEP, row]), d)
    np.testing.assert_allclose(q, CHI2_2DOF_95, rtol=2e-3)  # float32 vertices, ellipse ~5 cm across
    followers = [int(i) for i, role in zip(traj["ids"], traj["roles"], strict=True) if role == "follower"]
    big = np.array(at_step(rrd["world/covariance_x10"], "LineStrips2D:strips", STEP))[followers.index(7)]
    d = big - traj["r_hat"][STEP, row]
    q = np.einsum("ni,ij,nj->n", d, np.linalg.inv(traj["P"][STEP, row]), d)
    np.testing.assert_allclose(q, 100 * CHI2_2DOF_95, rtol=2e-3)  # ten times the size about the estimate


def test_safety_series_carry_constant_thresholds(run):
    _, result, _, rrd = run
    s = result.safety
    for name, values, threshold in (
        ("min_separation", s.min_separation, 2 * s.epsilon),
        ("max_deviation", s.max_deviation, s.delta),
        ("min_containment", s.min_containment, 0.0),
    ):
        logged = np.array(rrd[f"plots/safety/{name}"]["temporal"]["Scalars:scalars"])
        np.testing.assert_allclose(logged[:, 0], values)
        np.testing.assert_array_equal(logged[:, 1], threshold)


def test_nees_series_with_its_interval(run, paper10_setup):
    _, _, traj, rrd = run
    from estimator.consistency import average_bounds, nees

    F = np.flatnonzero(traj["roles"] == "follower")
    logged = np.array(rrd["plots/nees"]["temporal"]["Scalars:scalars"])
    mean = nees(traj["r_hat"][:, F] - traj["r"][:, F], traj["P"][:, F]).mean(axis=1)
    np.testing.assert_allclose(logged[:, 0], mean, rtol=1e-10)
    np.testing.assert_allclose(logged[0, 1:], average_bounds(F.size, 2))
    summary = json.loads((run[0] / "summary.json").read_text())
    np.testing.assert_allclose(logged[0, 1:], summary["nees_bounds"])


def test_communication_edges_every_step(run, paper10_setup):
    _, _, traj, rrd = run
    f = paper10_setup.formation
    arrows = rrd["world/graph/communication"]["temporal"]
    assert {len(v) for v in arrows["Arrows2D:vectors"]} == {3 * f.follower_index.size}
    origins = np.array(at_step(rrd["world/graph/communication"], "Arrows2D:origins", STEP))
    vectors = np.array(at_step(rrd["world/graph/communication"], "Arrows2D:vectors", STEP))
    row7 = int(np.flatnonzero(f.ids == 7)[0])
    heads = origins + vectors
    # agent 7 receives from 1, 5 and 6: three arrows end at agent 7
    assert np.sum(np.all(np.abs(heads - traj["r"][STEP, row7]) < 1e-4, axis=1)) == 3


def test_documents_explain_the_run(run):
    folder, _, _, rrd = run
    (scenario,) = rrd["run/scenario"]["static"]["TextDocument:text"]
    assert 'name = "paper10"' in scenario and "[[agents]]" in scenario
    (summary_text,) = rrd["run/summary"]["static"]["TextDocument:text"]
    logged = json.loads(summary_text.split("```json\n", 1)[1].rsplit("```", 1)[0])
    assert logged == json.loads((folder / "summary.json").read_text())


def test_default_blueprint_shows_paths_as_trails(run):
    reader = RrdReader(run[0] / "run.rrd")
    assert reader.blueprints(), "the recording carries its default blueprint"
    trails = [
        chunk.entity_path
        for chunk in reader.stream(store=reader.blueprints()[0])
        if "VisibleTimeRanges:ranges" in chunk.to_record_batch().schema.names and "/overrides/" in chunk.entity_path
    ]
    assert sorted(p.split("/overrides/")[1].split("/visualizers")[0] for p in trails) == [
        "world/paths/desired", "world/paths/estimated", "world/paths/true"
    ]  # fmt: skip


def test_recording_is_written_atomically(run):
    folder = run[0]
    assert not list(folder.glob(".*.tmp"))


def test_localization_edges_only_when_a_measurement_arrived(tmp_path, paper10_setup):
    s = paper10_setup.scenario
    scenario = revise(s, noise=dataclasses.replace(s.noise, measurement_period=0.3))
    setup = Setup(scenario, paper10_setup.formation, paper10_setup.plan)
    folder, result = write_run(tmp_path, setup, RunOptions(seed=SEED))
    rrd = read_rrd(folder / "run.rrd")
    loc = rrd["world/graph/localization"]["temporal"]
    counts = np.array([len(v) for v in loc["Arrows2D:vectors"]])
    steps = np.array(loc["step"])
    M = localization_pairs(setup).shape[0]
    np.testing.assert_array_equal(counts[steps % 3 == 0], M)
    np.testing.assert_array_equal(counts[steps % 3 != 0], 0)
    # observer -> target: follower 4 measures leader 1
    k = 3 * 10
    origins, vectors = np.array(loc["Arrows2D:origins"][k]), np.array(loc["Arrows2D:vectors"][k])
    np.testing.assert_allclose(origins[0], result.r[k, 3], atol=1e-5)
    np.testing.assert_allclose(origins[0] + vectors[0], result.r[k, 0], atol=1e-4)


def test_a_given_measurement_mask_and_lidar_stream(tmp_path, paper10_setup):
    result = run_episode(paper10_setup, RunOptions(seed=SEED, travel_time=5.0))
    K, M = result.t.size, localization_pairs(paper10_setup).shape[0]
    measured = np.zeros((K, M), dtype=bool)
    measured[10, 2] = True
    hits = np.full((K, 4, 2), np.nan)
    hits[:, :2] = result.r[:, 6:7] + np.array([[1.0, 0.0], [0.0, 1.0]])  # two hits around agent 7
    hits[20, 1] = np.nan  # a miss
    path = record_episode(
        tmp_path / "run.rrd",
        paper10_setup,
        result,
        summarize(paper10_setup, result),
        measured=measured,
        lidar={7: hits},
    )
    rrd = read_rrd(path)
    counts = [len(v) for v in rrd["world/graph/localization"]["temporal"]["Arrows2D:vectors"]]
    assert counts[10] == 1 and sum(counts) == 1
    lidar = rrd["world/lidar/7"]["temporal"]
    assert [len(v) for v in lidar["Points2D:positions"]] == [2] * 20 + [1] + [2] * (K - 21)
    np.testing.assert_allclose(lidar["Points2D:positions"][5], hits[5, :2], atol=1e-5)


def test_bad_stream_shapes_raise_and_leave_no_file(tmp_path, paper10_setup):
    result = run_episode(paper10_setup, RunOptions(seed=SEED, travel_time=5.0))
    summary = summarize(paper10_setup, result)
    K = result.t.size
    with pytest.raises(ValueError, match=r"measured: expected \(K=\d+, M=9\)"):
        record_episode(tmp_path / "a.rrd", paper10_setup, result, summary, measured=np.zeros((K, 3), dtype=bool))
    with pytest.raises(ValueError, match="lidar of agent 7: expected"):
        record_episode(tmp_path / "b.rrd", paper10_setup, result, summary, lidar={7: np.zeros((K, 2))})
    assert list(tmp_path.iterdir()) == []


def test_truth_estimator_has_no_covariance_nees_or_localization(tmp_path, paper10_setup):
    folder, _ = write_run(tmp_path, paper10_setup, RunOptions(seed=SEED, estimator="truth", noise=False))
    rrd = read_rrd(folder / "run.rrd")
    assert not [e for e in rrd if e.startswith("world/covariance/")]
    assert "plots/nees" not in rrd
    assert {len(v) for v in rrd["world/graph/localization"]["temporal"]["Arrows2D:vectors"]} == {0}


def test_covariance_ellipses_closed_form():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 3, 2, 2))
    P = A @ np.swapaxes(A, -1, -2) + 1e-3 * np.eye(2)
    centre = rng.normal(size=(5, 3, 2))
    e = covariance_ellipses(centre, P, n_points=33)
    assert e.shape == (5, 3, 33, 2)
    d = e - centre[..., None, :]
    q = np.einsum("abni,abij,abnj->abn", d, np.linalg.inv(P), d)
    np.testing.assert_allclose(q, CHI2_2DOF_95, rtol=1e-10)
    np.testing.assert_allclose(e[..., 0, :], e[..., -1, :], atol=1e-12)
    # the vertices go all the way round: the polygon's area approaches the ellipse's π χ² sqrt(det P)
    x, y = e[..., 0], e[..., 1]
    area = 0.5 * np.abs(np.sum(x[..., :-1] * y[..., 1:] - x[..., 1:] * y[..., :-1], axis=-1))
    np.testing.assert_allclose(area, np.pi * CHI2_2DOF_95 * np.sqrt(np.linalg.det(P)), rtol=0.01)
    with pytest.raises(ValueError, match=r"centre \(\.\.\., 2\) and P \(\.\.\., 2, 2\) expected"):
        covariance_ellipses(centre, P[..., 0])


def test_view_errors_are_one_line(tmp_path, monkeypatch):
    with pytest.raises(RecordingError, match="no recording"):
        viewer.view(tmp_path)
    (tmp_path / "alone.rrd").write_bytes(viewer.RRD_MAGIC + b"2")  # a recording given alone: its header is checked
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RecordingError, match="no display") as err:
        viewer.view(tmp_path / "alone.rrd")
    assert "\n" not in str(err.value)


def test_spawn_without_display_is_a_clear_error(monkeypatch, paper10_setup):
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = run_episode(paper10_setup, RunOptions(seed=SEED, travel_time=5.0))
    with pytest.raises(RecordingError, match="--spawn: no display"):
        viewer.spawn_episode(paper10_setup, result, summarize(paper10_setup, result))


def test_viewer_command_opens_the_file():
    command = viewer.viewer_command("/some/run.rrd")
    assert command[-1] == "/some/run.rrd"
    assert Path(command[0]).name.startswith(("rerun", "python"))


NO_IMPORT = """
import sys
import sim.episode, sim.runs.episode, sim.cli
from sim.cli import main
code = main(["run", sys.argv[1], "--travel-time", "5", "--out", sys.argv[2], "--no-rrd", "--no-figures"])
assert code == 0, code
heavy = sorted(m for m in ("rerun", "matplotlib") if m in sys.modules)
print(",".join(heavy) or "none")
"""


def test_a_run_without_recording_or_figures_imports_neither(tmp_path):
    """``cdcl run --no-rrd --no-figures`` imports neither rerun nor matplotlib."""
    done = subprocess.run(
        [sys.executable, "-c", NO_IMPORT, str(PAPER10), str(tmp_path / "out")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "none"
    assert not (tmp_path / "out" / "run.rrd").exists() and not (tmp_path / "out" / "figures").exists()
