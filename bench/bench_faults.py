"""What [faults] costs per step (issue 16): the loop with each fault against the same loop without, in one run.

Cases, each a ratio of wall times measured back to back (the machine is shared; ratios, not seconds):

- paper10, joint: 30% dropouts with bursts; latency uniform on [0, 0.3] s (the re-runs); a GPS outage;
  follower 5 stopping at 6 s with reconfiguration (the NIS detector every update);
- a generated 300-follower lattice, decentralized: 10% dropouts with 30% of broadcasts lost and 0.2 s late
  (the channel's per-pair draws and the filter's predicted copies).

Printed, never asserted; figures in ``bench/README.md``.

    .venv/bin/python bench/bench_faults.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.compose import RunOptions, Setup  # noqa: E402
from sim.episode import run_episode  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402
from sim.scenario.schema import parse_scenario  # noqa: E402

PAPER10 = {
    "30% dropouts, bursts": {
        "dropout_probability": 0.3,
        "burst_enter_probability": 0.05,
        "burst_exit_probability": 0.5,
    },
    "latency 0-0.3 s": {"latency_s": [0.0, 0.3]},
    "GPS outage 4-14 s": {"gps_outages": [{"agent": 2, "start_s": 4.0, "end_s": 14.0}]},
    "5 stops, reconfigure": {"failures": [{"agent": 5, "time_s": 6.0, "mode": "stop"}], "reconfigure": True},
}
LATTICE = {
    "10% dropouts, 30% broadcasts lost, 0.2 s late": {
        "dropout_probability": 0.1, "broadcast_loss_probability": 0.3, "broadcast_delay_s": 0.2,
    },
}  # fmt: skip


def with_faults(path: Path, kind: str | None, faults: dict) -> Setup:
    data = load_scenario(path).to_dict()
    if kind is not None:
        data["estimator"]["kind"] = kind
    data["faults"] = faults
    return Setup.from_scenario(parse_scenario(data, path.name))


def loop_seconds(setup: Setup, repeat: int) -> float:
    """The best of ``repeat`` loop wall times (outputs excluded)."""
    return min(run_episode(setup, RunOptions(seed=0)).wall_time_s for _ in range(repeat))


def compare(title: str, path: Path, kind: str | None, cases: dict, repeat: int) -> None:
    base = loop_seconds(with_faults(path, kind, {}), repeat)
    print(f"{title}: no faults {base:.3f} s per episode (loop only, best of {repeat})")
    for name, faults in cases.items():
        start = time.perf_counter()
        t = loop_seconds(with_faults(path, kind, faults), repeat)
        again = loop_seconds(with_faults(path, kind, {}), repeat)  # back to back: a ratio of one run
        print(f"  {name:48s} {t:.3f} s  x{t / min(base, again):.2f}  ({time.perf_counter() - start:.0f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    compare("paper10, joint", ROOT / "scenarios" / "paper10.toml", None, PAPER10, args.repeat)
    with tempfile.TemporaryDirectory() as tmp:
        lattice = Path(tmp) / "g300.toml"
        subprocess.run([sys.executable, "-m", "sim.cli", "generate", str(lattice), "--followers", "300",
                        "--estimator", "decentralized", "--anchors", "0", "--force"],
                       cwd=ROOT, check=True, capture_output=True)  # fmt: skip
        compare("300-follower lattice, decentralized", lattice, None, LATTICE, max(1, args.repeat // 2))


if __name__ == "__main__":
    main()
