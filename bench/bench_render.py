"""Cost of MuJoCo camera views (``cdcl run --render``) on paper10_mujoco, measured in one run.

    .venv/bin/python bench/bench_render.py [--rate 5] [--size 640x480]

Runs the whole 45-s paper10_mujoco episode without and with rendering (top and chase cameras at ``--rate``
Hz, JPEG) and prints: the loop's wall time in both (rendering happens after the loop, so the ratio should be
about 1), the rendering time and its cost per frame, with and without shadows, and the size of ``run.rrd``
with the frames (target: under 30 MB for a 45-s run at 5 Hz).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.compose import RenderOptions, RunOptions, Setup  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.runs.episode import summarize  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.viz.recording import record_episode  # noqa: E402

SIZE_TARGET_MB = 30.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=5.0)
    parser.add_argument("--size", default="640x480")
    args = parser.parse_args()
    w, h = (int(p) for p in args.size.split("x"))
    setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10_mujoco.toml"))
    bare = run_episode(setup, RunOptions(seed=0))
    print(f"paper10_mujoco, {bare.t[-1]:g} s simulated; cameras top + chase at {args.rate:g} Hz, {w}x{h}")
    print(f"  loop without rendering: {bare.wall_time_s:.2f} s")
    for shadows in (False, True):
        result = run_episode(setup, RunOptions(seed=0, render=RenderOptions(args.rate, w, h, shadows=shadows)))
        stats = result.frames.stats()
        label = "with shadows" if shadows else "no shadows (the default)"
        print(f"  {label}: loop {result.wall_time_s:.2f} s ({result.wall_time_s / bare.wall_time_s:.2f}x the bare "
              f"loop), rendering {stats['seconds']:.1f} s for {stats['frames']} frames = {stats['ms_per_frame']:.1f} "
              f"ms per frame")  # fmt: skip
        if not shadows:
            with tempfile.TemporaryDirectory() as tmp:
                path = record_episode(Path(tmp) / "run.rrd", setup, result, summarize(setup, result))
                mb = path.stat().st_size / 1e6
            print(f"  run.rrd with the frames: {mb:.1f} MB ({stats['encoded_bytes'] / 1e6:.1f} MB of JPEG; "
                  f"{mb / SIZE_TARGET_MB:.2f} of the {SIZE_TARGET_MB:g} MB target)")  # fmt: skip


if __name__ == "__main__":
    main()
