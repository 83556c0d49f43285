"""Cost of recording and of the figures for a paper10 point-plant episode (issue 5).

Prints, as medians over interleaved repeats (so that a loaded machine slows both sides alike):

- the wall time of ``run_episode`` alone and of ``run_episode`` + ``record_episode`` (the ratio must stay
  at or below 1.25), the first recording of the process separately (it pays one-off set-up), and the one-off
  cost of importing ``sim.viz.recording`` (rerun, pyarrow);
- the size of ``run.rrd``;
- the time to draw the figures from the run folder (and the one-off matplotlib import).

Usage: ``.venv/bin/python bench/bench_recording.py [--repeats 15] [--estimator joint]``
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

from sim.episode import run_episode  # noqa: E402
from sim.runs.atomic import write_json  # noqa: E402
from sim.runs.episode import summarize, write_trajectory  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.scenario.build import RunOptions, Setup  # noqa: E402

TARGET_RATIO = 1.25  # recording may add at most 25% to an episode's wall time (issue 5)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--estimator", default="joint")
    args = parser.parse_args()

    setup = Setup.from_scenario(load_scenario(ROOT / "scenarios" / "paper10.toml"))
    options = RunOptions(seed=0, estimator=args.estimator)
    run_episode(setup, options)  # warm caches (plan scaling, BLAS) outside the measurement

    start = time.perf_counter()
    import sim.viz.recording as recording

    import_s = time.perf_counter() - start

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
            pending = recording.record_in_background(out / "run.rrd", setup, result, summary)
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
