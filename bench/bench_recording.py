"""Cost of recording and of the figures for a paper10 point-plant episode (issue 5).

Prints, as medians over interleaved repeats (so that a loaded machine slows both sides alike):

- the wall time of ``run_episode`` alone and of ``run_episode`` + ``record_episode`` (the ratio must stay
  at or below 1.25), the first recording of the process separately (it pays one-off set-up), and the one-off
  cost of importing ``sim.viz.recording`` (rerun, pyarrow);
- the size of ``run.rrd``;
- the time to draw the figures from the run folder (and the one-off matplotlib import);
- recordings at scale (issue 13): ``run.rrd`` size and recording time of paper10 and of generated formations
  of 100 and 1,000 followers (``cdcl generate``, seed 0), each with the ``decentralized`` filter (covariance
  ellipses) and ``truth``; the sizes as ratios to paper10's and the recording time per agent-step, with the
  sampling each run got (target: 1,000 agents under 100 MB).

Usage: ``.venv/bin/python bench/bench_recording.py [--repeats 15] [--estimator joint] [--scale-only]
[--followers 100 1000] [--scale-repeats 3]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.compose import RunOptions, Setup  # noqa: E402
from sim.core.atomic import write_json  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.runs.episode import summarize, write_trajectory  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402

TARGET_RATIO = 1.25  # recording may add at most 25% to an episode's wall time (issue 5)
TARGET_1000_MB = 100.0  # a recording of 1,000 agents stays under this (issue 13)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--estimator", default="joint")
    parser.add_argument("--scale-only", action="store_true", help="only the recordings at scale")
    parser.add_argument("--followers", type=int, nargs="+", default=[100, 1000], help="generated formations")
    parser.add_argument("--scale-repeats", type=int, default=3)
    args = parser.parse_args()
    if not args.scale_only:
        paper10(args)
    scale(args)
    return 0


def paper10(args: argparse.Namespace) -> None:

    setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10.toml"))
    options = RunOptions(seed=0, estimator=args.estimator)
    run_episode(setup, options)  # warm caches (plan scaling, BLAS) outside the measurement

    start = time.perf_counter()
    import sim.viz.recording as recording

    import_s = time.perf_counter() - start
    import sim.viz.viewer as viewer  # record_in_background (after the timed import: rerun is loaded by then)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        result = run_episode(setup, options)
        summary = summarize(setup, result)
        start = time.perf_counter()
        recording.record_episode(out / "first.rrd", setup, result, summary)
        first_s = time.perf_counter() - start

        episode, record, loop, episode_cpu, record_cpu = [], [], [], [], []
        for _ in range(args.repeats):
            start, start_cpu = time.perf_counter(), time.process_time()
            result = run_episode(setup, options)
            middle, middle_cpu = time.perf_counter(), time.process_time()
            summary = summarize(setup, result)
            summarised, summarised_cpu = time.perf_counter(), time.process_time()
            recording.record_episode(out / "run.rrd", setup, result, summary)
            end, end_cpu = time.perf_counter(), time.process_time()
            episode.append(middle - start)
            record.append(end - summarised)
            episode_cpu.append(middle_cpu - start_cpu)
            record_cpu.append(end_cpu - summarised_cpu)  # all threads of the process: rerun encodes in its own
            loop.append(result.wall_time_s)
        size = (out / "run.rrd").stat().st_size

        # what `cdcl run` pays: the other outputs written while the recording runs in a worker thread
        outputs, overlapped = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            write_trajectory(out / "trajectory.npz", setup, result)
            write_json(out / "summary.json", summary)
            middle = time.perf_counter()
            pending = viewer.record_in_background(out / "run.rrd", setup, result, summary)
            write_trajectory(out / "trajectory.npz", setup, result)
            write_json(out / "summary.json", summary)
            pending.result()
            outputs.append(middle - start)
            overlapped.append(time.perf_counter() - middle)

        write_trajectory(out / "trajectory.npz", setup, result)
        write_json(out / "summary.json", summary)
        start = time.perf_counter()
        import sim.viz.figures as figures

        mpl_import_s = time.perf_counter() - start
        start = time.perf_counter()
        paths = figures.draw_figures(out)
        figures_first_s = time.perf_counter() - start
        start = time.perf_counter()
        figures.draw_figures(out)
        figures_s = time.perf_counter() - start

    e, r = statistics.median(episode), statistics.median(record)
    ratio = (e + r) / e
    ec, rc = statistics.median(episode_cpu), statistics.median(record_cpu)
    print(f"paper10, point plant, {args.estimator} estimator, {result.t.size} steps, {args.repeats} repeats (medians)")
    print(f"  episode (run_episode)          {1e3 * e:7.1f} ms   (loop alone {1e3 * statistics.median(loop):.1f} ms)")
    print(f"  recording (record_episode)     {1e3 * r:7.1f} ms   (first of the process {1e3 * first_s:.1f} ms)")
    print(f"  ratio (episode + recording) / episode = {ratio:.3f}   target <= {TARGET_RATIO}: "
          f"{'met' if ratio <= TARGET_RATIO else 'NOT met'}")  # fmt: skip
    print(
        f"  CPU time: episode {1e3 * ec:.1f} ms, recording {1e3 * rc:.1f} ms (all threads), ratio {(ec + rc) / ec:.3f}"
    )
    o, ov = statistics.median(outputs), statistics.median(overlapped)
    print(f"  writing trajectory.npz + summary.json {1e3 * o:.1f} ms; with the recording in a worker thread meanwhile "
          f"{1e3 * ov:.1f} ms: the recording adds {1e3 * (ov - o):.1f} ms, ratio {(e + ov - o) / e:.3f}")  # fmt: skip
    print(f"  one-off import of sim.viz.recording (rerun, pyarrow): {1e3 * import_s:.0f} ms")
    print(f"  run.rrd: {size / 1e6:.2f} MB")
    print(f"  figures: {len(paths)} PNGs in {1e3 * figures_s:.0f} ms (first call {1e3 * figures_first_s:.0f} ms)")
    print(f"  one-off import of sim.viz.figures (matplotlib): {1e3 * mpl_import_s:.0f} ms")


def scale(args: argparse.Namespace) -> None:
    """``run.rrd`` of paper10 and of generated formations, each estimator: size, recording time, sampling."""
    import sim.viz.recording as recording
    from sim.scenario.generate import GenerateOptions, write_generated

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        scenarios = [("paper10", ROOT / "scenarios" / "paper10.toml")]
        for n in args.followers:
            path = out / f"g{n}.toml"
            write_generated(path, GenerateOptions(followers=n, seed=0))
            scenarios.append((f"generated {n}", path))
        for name, path in scenarios:
            setup = Setup.from_scenario(load_scenario(path))
            for estimator in ("decentralized", "truth"):
                start = time.perf_counter()
                result = run_episode(setup, RunOptions(seed=0, estimator=estimator))
                episode_s = time.perf_counter() - start
                summary = summarize(setup, result)
                times = []
                for _ in range(args.scale_repeats):
                    start = time.perf_counter()
                    recording.record_episode(out / "run.rrd", setup, result, summary)
                    times.append(time.perf_counter() - start)
                layout = recording.episode_sampling(setup, result)
                f = setup.formation
                rows.append(dict(name=name, estimator=estimator, agents=f.ids.size, steps=result.t.size,
                                 size=(out / "run.rrd").stat().st_size, record_s=statistics.median(times),
                                 episode_s=episode_s, layout=layout, ellipses=estimator != "truth"))  # fmt: skip

    print(f"\nrecordings at scale (point plant, seed 0; recording: median of {args.scale_repeats})")
    print("  run              estimator      agents steps   run.rrd  / paper10's  recording  per agent-step"
          "  / episode  map/paths/errors every, ellipse vertices, batched")  # fmt: skip
    base = {r["estimator"]: r for r in rows if r["name"] == "paper10"}
    for r in rows:
        L, ref = r["layout"], base[r["estimator"]]
        per_ns = 1e9 * r["record_s"] / (r["agents"] * r["steps"])
        size = f"{r['size'] / 1e6:7.1f} MB {r['size'] / ref['size']:9.1f}x"
        cost = f"{r['record_s']:8.2f} s {per_ns:10.0f} ns {r['record_s'] / r['episode_s']:9.2f}"
        vertices = L.ellipse_points - 1 if r["ellipses"] else "-"
        what = f"{L.map_stride}/{L.path_stride}/{L.plot_stride}, {vertices}, {'yes' if L.batched else 'no'}"
        print(f"  {r['name']:16s} {r['estimator']:13s} {r['agents']:6d} {r['steps']:5d} {size} {cost}  {what}")
    for r in rows:
        if r["agents"] >= 1000:
            mb = r["size"] / 1e6
            print(
                f"  {r['name']}, {r['estimator']}: {mb:.1f} MB, target < {TARGET_1000_MB:.0f} MB: "
                f"ratio {mb / TARGET_1000_MB:.2f}, {'met' if mb < TARGET_1000_MB else 'NOT met'}"
            )


if __name__ == "__main__":
    sys.exit(main())
