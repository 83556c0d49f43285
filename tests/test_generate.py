"""``cdcl generate`` (issue 13): every option, determinism, and ``cdcl check`` accepting what it writes.

The in-neighbour rule and the localization graph are checked against a second implementation written here
(brute force over the Delaunay link from scipy's simplices, and over all pairs of agents).
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import Delaunay

from sim.cli import main
from sim.scenario.generate import JITTER, GenerateOptions, generate, write_generated
from tests.conftest import ROOT


def agents_of(data):
    ids = np.array([a["id"] for a in data["agents"]])
    pos = np.array([a["position"] for a in data["agents"]], dtype=float)
    return ids, pos


def barycentric(p, tri):
    a, b, c = tri
    T = np.column_stack([b - a, c - a])
    wb, wc = np.linalg.solve(T, p - a)
    return np.array([1 - wb - wc, wb, wc])


@pytest.mark.parametrize("layout", ["lattice", "poisson"])
def test_check_accepts_every_file_generate_writes_over_50_seeds(tmp_path, layout, capsys):
    """25 seeds of each layout, 50 files in all."""
    for seed in range(25):
        n = 4 + (seed * 7) % 21  # 4 to 24 followers
        path = tmp_path / f"{layout}{seed}.toml"
        write_generated(path, GenerateOptions(followers=n, layout=layout, seed=seed))
        assert main(["check", str(path)]) == 0, (layout, seed)
        out = capsys.readouterr().out
        assert ": valid" in out.splitlines()[0], out


def test_the_same_seed_gives_the_same_file_and_another_seed_another(tmp_path):
    texts = []
    for seed in (5, 5, 6):
        path = tmp_path / f"s{len(texts)}.toml"
        write_generated(path, GenerateOptions(followers=20, seed=seed))
        texts.append(path.read_text())
    assert texts[0] == texts[1] and texts[0] != texts[2]


@pytest.mark.parametrize("layout", ["lattice", "poisson"])
def test_followers_are_inside_the_triangle_with_a_margin_and_spaced(layout):
    options = GenerateOptions(followers=60, layout=layout, spacing=2.5, seed=1)
    data = generate(options)
    ids, pos = agents_of(data)
    assert ids.tolist() == list(range(1, 64)) and [a["role"] for a in data["agents"]].count("leader") == 3
    tri, followers = pos[:3], pos[3:]
    side = np.linalg.norm(tri[1] - tri[0])
    np.testing.assert_allclose([np.linalg.norm(tri[2] - tri[1]), np.linalg.norm(tri[0] - tri[2])], side, rtol=1e-6)
    margin = max(0.5 * options.spacing, 2 * data["safety"]["epsilon"])
    for p in followers:  # distance to each edge line
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            e = b - a
            assert (e[0] * (p[1] - a[1]) - e[1] * (p[0] - a[0])) / np.linalg.norm(e) >= margin - 1e-3
    gaps = np.linalg.norm(followers[:, None] - followers[None], axis=-1) + np.eye(len(followers)) * 1e9
    least = options.spacing * (1 - 2 * np.sqrt(2) * JITTER) if layout == "lattice" else options.spacing
    assert gaps.min() >= least - 1e-3, gaps.min()


def test_in_neighbours_are_the_best_triangle_of_the_delaunay_link():
    data = generate(GenerateOptions(followers=40, seed=2))
    ids, pos = agents_of(data)
    row = {int(i): k for k, i in enumerate(ids)}
    simplices = Delaunay(pos).simplices
    link = {k: set() for k in range(len(ids))}
    for s in simplices:
        for u, v in itertools.permutations(s, 2):
            link[int(u)].add(int(v))
    for agent in data["agents"][3:]:
        k = row[agent["id"]]
        chosen = [row[j] for j in agent["in_neighbors"]]
        assert set(chosen) <= link[k]
        w = barycentric(pos[k], pos[chosen])
        assert (w > 0).all()
        best = max(
            barycentric(pos[k], pos[list(t)]).min()
            for t in itertools.combinations(sorted(link[k]), 3)
            if abs(np.linalg.det(np.column_stack([pos[t[1]] - pos[t[0]], pos[t[2]] - pos[t[0]]]))) > 1e-12
        )
        assert w.min() == pytest.approx(best, abs=1e-9)


def test_the_final_leader_map_is_the_rotation_stretch_and_shift_asked_for():
    data = generate(GenerateOptions(followers=10, rotation=-40.0, stretch=1.6, shift=(5.0, -3.0)))
    _, pos = agents_of(data)
    start, final = pos[:3], np.array(data["leaders"]["final_positions"])
    c0, c1 = start.mean(axis=0), final.mean(axis=0)
    np.testing.assert_allclose(c1 - c0, [5.0, -3.0], atol=1e-3)
    Q, *_ = np.linalg.lstsq(start - c0, final - c1, rcond=None)  # (start - c0) Q = final - c1
    Q = Q.T
    U, S, Vt = np.linalg.svd(Q)  # polar: Q = (U Vt)(V S Vt)
    rotation = U @ Vt
    assert np.degrees(np.arctan2(rotation[1, 0], rotation[0, 0])) == pytest.approx(-40.0, abs=0.01)
    np.testing.assert_allclose(sorted(S), [1 / 1.6, 1.6], rtol=1e-4)


def test_sensing_range_and_nearest_k_make_the_localization_graph():
    R = 4.0
    data = generate(GenerateOptions(followers=30, sensing_range=R, seed=3))
    ids, pos = agents_of(data)
    row = {int(i): k for k, i in enumerate(ids)}
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    for agent in data["agents"][3:]:
        k = row[agent["id"]]
        within = {int(ids[j]) for j in np.flatnonzero(d[k] <= R) if j != k}
        assert set(agent["measures"]) == within
    data = generate(GenerateOptions(followers=30, measure_nearest=2, seed=3))
    for agent in data["agents"][3:]:
        k = row[agent["id"]]
        nearest = {int(ids[j]) for j in np.argsort(d[k])[1:3]}
        assert set(agent["measures"]) == nearest
    assert "measures" not in data["agents"][0]  # leaders localise by GPS


def test_plant_estimator_and_travel_time_are_written():
    data = generate(GenerateOptions(followers=8, plant="mujoco", estimator="ci", travel_time=44.0))
    assert data["plant"]["kind"] == "mujoco" and "robot" in data["plant"] and data["estimator"]["kind"] == "ci"
    assert data["time"]["travel_time"] == 44.0
    small, big = (generate(GenerateOptions(followers=n))["time"]["travel_time"] for n in (4, 200))
    assert big > small  # the default travel time grows with the triangle


def test_the_cli_writes_a_file_check_accepts_and_refuses_bad_flags(tmp_path):
    out = tmp_path / "g.toml"
    command = [sys.executable, "-m", "sim.cli", "generate", str(out), "--followers", "12", "--layout", "poisson",
               "--spacing", "2.5", "--seed", "4", "--rotation", "10", "--stretch", "1.1", "--shift", "3", "4",
               "--travel-time", "20", "--measure-nearest", "2", "--plant", "point", "--estimator", "joint"]  # fmt: skip
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    data = tomllib.loads(out.read_text())
    assert len(data["agents"]) == 15 and data["estimator"]["kind"] == "joint" and data["time"]["travel_time"] == 20
    check = subprocess.run([sys.executable, "-m", "sim.cli", "check", str(out)], cwd=ROOT, capture_output=True,
                           text=True)  # fmt: skip
    assert check.returncode == 0 and ": valid" in check.stdout
    for bad, needle in [(["--followers", "0"], "--followers"), (["--followers", "5", "--layout", "hex"], "--layout"),
                        (["--followers", "5", "--spacing", "-1"], "--spacing"),
                        (["--followers", "5", "--sensing-range", "0.1"], "--sensing-range"),
                        (["--followers", "5", "--estimator", "magic"], "--estimator"),
                        (["--followers", "5"], "exists")]:  # fmt: skip
        target = out if needle == "exists" else tmp_path / "bad.toml"
        done = subprocess.run([sys.executable, "-m", "sim.cli", "generate", str(target), *bad], cwd=ROOT,
                              capture_output=True, text=True)  # fmt: skip
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and needle in done.stderr, (
            done.stderr
        )
        assert not (tmp_path / "bad.toml").exists()
    assert Path(out).read_text() == out.read_text()
