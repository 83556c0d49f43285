"""One table of every pose filter on an MRCLAM dataset, under both protocols, with checks against the targets.

    .venv/bin/python bench/bench_mrclam_table.py DATASET_DIR [--kinds k1,k2] [--json FILE] [--markdown]

DATASET_DIR is any UTIAS MRCLAM dataset in its folder format (e.g. MRCLAM_Dataset7; no default). Rows, one per
(protocol, measurement set, kind):

- ``standard``: the first 600 s (start 0), all robots see landmarks; measurement sets ``all`` and ``landmarks``;
- ``colo``: CoLo's benchmark (start 5 s, 600 s, robots 4 and 5 landmark-blind); ``all`` and ``landmarks``;
- dead reckoning (``odometry``) once per protocol: it uses no measurement (``-``);
- the message-loss block: ``decentralized``, ``ci`` and ``joint`` under both protocols, ``all`` measurements,
  half the robot-to-robot messages lost (``message_loss=0.5``, seed 0), with the growth of the mean RMSE over
  the loss-free row in percent.

Columns: position RMSE of each robot (id order) and their mean [m], ANEES with its 95% band if all NEES
values were independent (they are not: correlated in time), the fraction of (sample, robot) NEES values above
the chi-square(2) 95% quantile (0.05 for a consistent filter), the replay's wall time (loading excluded) and
the replayed duration over it (x real time; the machine is shared, so this one moves).

Then the checks (PASS/FAIL with the numbers): CoLo accuracy, consistency of the non-reference filters,
robot measurements helping, decentralized's tolerance of message loss, decentralized's speed. The naive filter
is overconfident on purpose (the reference of what ignoring cross-correlations does): its check is printed,
labelled, and not counted. ``--markdown`` prints the table as Markdown instead (for the README); ``--json FILE``
writes all rows and checks. The exit code is 0 whatever the checks say (this is a report), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


from estimator import registry  # noqa: E402
from sim.datasets.mrclam import loader, replay  # noqa: E402
from sim.datasets.mrclam.loader import MrclamError  # noqa: E402
from sim.datasets.mrclam.protocols import PROTOCOLS  # noqa: E402

USAGE = "bench/bench_mrclam_table.py DATASET_DIR [--kinds k1,k2] [--json FILE] [--markdown]"
STANDARD_DURATION = 600.0  # [s] from the start of the common ground-truth span
MEASUREMENT_SETS = ("all", "landmarks")
LOSS_KINDS = ("decentralized", "ci", "joint")
LOSS = 0.5
SEED = 0
REFERENCE = "naive"  # overconfident on purpose: its checks are printed, labelled, and not counted

COLO_MEAN_TARGET = {"joint": 0.15, "decentralized": 0.20, "ci": 0.25}  # [m]
COLO_BLIND_TARGET = 0.30  # [m] each landmark-blind robot
ANEES_TARGET = 3.0
ABOVE_TARGET = 0.10
LOSS_GROWTH_TARGET = 20.0  # [%]
REAL_TIME_TARGET = 100.0  # x real time, decentralized, standard 600 s


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"bench_mrclam_table: {message} (usage: {USAGE})", file=sys.stderr)
        sys.exit(2)


def _usage_error(message: str) -> None:
    print(f"bench_mrclam_table: {message} (usage: {USAGE})", file=sys.stderr)
    sys.exit(2)


def parse(argv: list[str]) -> argparse.Namespace:
    p = _Parser(prog="bench_mrclam_table.py", description=__doc__.splitlines()[0], usage=USAGE)
    p.add_argument("dataset", type=Path, help="an MRCLAM dataset folder (e.g. MRCLAM_Dataset7)")
    p.add_argument("--kinds", default=None, help="comma-separated pose filter kinds (default: all)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write all rows and checks as JSON")
    p.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    args = p.parse_args(argv)
    if not args.dataset.is_dir():
        _usage_error(f"{args.dataset}: not a folder")
    valid = registry.pose_filter_names()
    if args.kinds is None:
        args.kinds = list(valid)
    else:
        kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
        bad = [k for k in kinds if k not in valid]
        if not kinds or bad:
            _usage_error(f"--kinds: unknown {', '.join(bad) or '(none given)'}; valid: {', '.join(valid)}")
        args.kinds = [k for k in valid if k in kinds]  # registry order, no repeats
    if args.json is not None and not args.json.parent.is_dir():
        _usage_error(f"--json: no folder {args.json.parent}")
    return args


# ----------------------------------------------------------------------------------------------------------
# rows


def plan(kinds: list[str]) -> list[tuple[str, str, str, float]]:
    """(protocol, measurement set or "-", kind, message loss) of every row, in table order."""
    rows: list[tuple[str, str, str, float]] = []
    for protocol in ("standard", "colo"):
        for measurements in MEASUREMENT_SETS:
            rows += [(protocol, measurements, k, 0.0) for k in kinds if registry.pose_filter_measures(k)]
        rows += [(protocol, "-", k, 0.0) for k in kinds if not registry.pose_filter_measures(k)]
    for protocol in ("standard", "colo"):
        rows += [(protocol, "all", k, LOSS) for k in LOSS_KINDS if k in kinds]
    return rows


def run_row(data: loader.Dataset, protocol: str, measurements: str, kind: str, loss: float) -> dict[str, Any]:
    row: dict[str, Any] = {"protocol": protocol, "measurements": measurements, "kind": kind,
                           "message_loss": loss, "seed": SEED}  # fmt: skip
    try:
        s = replay.run_mrclam(
            data, kind, "all" if measurements == "-" else measurements,
            start=0.0 if protocol == "standard" else None,
            duration=STANDARD_DURATION if protocol == "standard" else None,
            protocol=None if protocol == "standard" else protocol,
            message_loss=loss, seed=SEED, keep_arrays=False,
        ).summary  # fmt: skip
    except MrclamError as e:
        row["error"] = str(e)
        return row
    wall = s["wall_time_s"]
    row.update(
        rmse_m={int(i): v for i, v in s["rmse_m"].items()},
        mean_rmse_m=s["mean_rmse_m"],
        anees=s["anees"],
        anees_band=list(s["anees_band"]),
        nees_above_95_fraction=s["nees_above_95_fraction"],
        wall_time_s=wall,
        duration_s=s["duration_s"],
        real_time_factor=s["duration_s"] / wall if wall > 0 else float("inf"),
        start_s=s["start_s"],
        landmark_blind=list(s["landmark_blind"]),
        messages=s["messages"],
        growth_percent=None,
    )
    return row


def find(rows: list[dict[str, Any]], protocol: str, measurements: str, kind: str, loss: float = 0.0):
    for r in rows:
        if (r["protocol"], r["measurements"], r["kind"], r["message_loss"]) == (protocol, measurements, kind, loss):
            return r if "error" not in r else None
    return None


def add_growth(rows: list[dict[str, Any]]) -> None:
    for r in rows:
        if r["message_loss"] > 0 and "error" not in r:
            base = find(rows, r["protocol"], r["measurements"], r["kind"])
            if base is not None and base["mean_rmse_m"] > 0:
                r["growth_percent"] = 100.0 * (r["mean_rmse_m"] / base["mean_rmse_m"] - 1.0)


# ----------------------------------------------------------------------------------------------------------
# table


def _cells(r: dict[str, Any], ids: list[int]) -> list[str]:
    head = [r["protocol"], r["measurements"], r["kind"], f"{r['message_loss']:g}"]
    if "error" in r:
        return head + [f"error: {r['error']}"]
    per = [f"{r['rmse_m'][i]:.3f}" if i in r["rmse_m"] else "-" for i in ids]
    lo, hi = r["anees_band"]
    growth = "" if r["growth_percent"] is None else f"{r['growth_percent']:+.1f}%"
    return head + per + [
        f"{r['mean_rmse_m']:.3f}", f"{r['anees']:.2f} [{lo:.2f}, {hi:.2f}]", f"{r['nees_above_95_fraction']:.3f}",
        f"{r['wall_time_s']:.2f}", f"{r['real_time_factor']:.0f}", growth,
    ]  # fmt: skip


def _header(ids: list[int]) -> list[str]:
    return (["protocol", "meas.", "kind", "loss"] + [f"r{i} [m]" for i in ids]
            + ["mean [m]", "ANEES [95% band]", ">95%", "wall [s]", "x real", "growth"])  # fmt: skip


WIDTHS_LEFT = 3  # protocol, measurements, kind: left-aligned


def print_row(cells: list[str], widths: list[int]) -> None:
    out = []
    for k, (c, w) in enumerate(zip(cells, widths, strict=False)):
        out.append(c.ljust(w) if k < WIDTHS_LEFT or c.startswith("error") else c.rjust(w))
    print("  ".join(out).rstrip(), flush=True)


def widths_of(ids: list[int]) -> list[int]:
    return [8, 9, 13, 4] + [max(5, len(f"r{i} [m]")) for i in ids] + [8, 18, 5, 8, 6, 7]


def markdown(rows: list[dict[str, Any]], ids: list[int]) -> None:
    header = _header(ids)
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" if k < WIDTHS_LEFT else "---:" for k in range(len(header))) + "|")
    for r in rows:
        cells = _cells(r, ids)
        cells += [""] * (len(header) - len(cells))
        print("| " + " | ".join(cells) + " |")


# ----------------------------------------------------------------------------------------------------------
# checks


def checks(rows: list[dict[str, Any]], kinds: list[str], ids: list[int]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []

    def add(name: str, passed: bool | None, detail: str, reference: bool = False) -> None:
        out.append({"check": name, "result": "SKIP" if passed is None else ("PASS" if passed else "FAIL"),
                    "detail": detail, "reference": reference})  # fmt: skip

    def missing(protocol: str, measurements: str, kind: str, loss: float = 0.0) -> str:
        return f"no row {protocol}/{measurements}/{kind}" + (f"/loss {loss:g}" if loss else "")

    estimating = [k for k in kinds if registry.pose_filter_measures(k) and k != REFERENCE]

    # 1. CoLo accuracy
    for kind, target in COLO_MEAN_TARGET.items():
        r = find(rows, "colo", "all", kind)
        name = f"colo {kind} mean RMSE <= {target:.2f} m"
        if r is None:
            add(name, None, missing("colo", "all", kind))
        else:
            add(name, r["mean_rmse_m"] <= target, f"{r['mean_rmse_m']:.3f} m")
    blind = [i for i in (4, 5) if i in ids]
    for kind in estimating:
        r = find(rows, "colo", "all", kind)
        name = f"colo {kind} robots {', '.join(map(str, blind))} RMSE each <= {COLO_BLIND_TARGET:.2f} m"
        if r is None or not blind:
            add(name, None, missing("colo", "all", kind) if r is None else "no robot 4 or 5")
        else:
            vals = [r["rmse_m"][i] for i in blind]
            add(name, all(v <= COLO_BLIND_TARGET for v in vals),
                ", ".join(f"r{i} {v:.3f} m" for i, v in zip(blind, vals, strict=True)))  # fmt: skip

    # 2. consistency
    for protocol in ("standard", "colo"):
        for kind in estimating:
            r = find(rows, protocol, "all", kind)
            for name, key, target in (
                (f"{protocol} {kind} ANEES <= {ANEES_TARGET:g}", "anees", ANEES_TARGET),
                (f"{protocol} {kind} fraction above 95% <= {ABOVE_TARGET:.2f}", "nees_above_95_fraction",
                 ABOVE_TARGET),
            ):  # fmt: skip
                if r is None:
                    add(name, None, missing(protocol, "all", kind))
                else:
                    lo, hi = r["anees_band"]
                    extra = f" (independent-NEES band [{lo:.2f}, {hi:.2f}])" if key == "anees" else ""
                    add(name, r[key] <= target, f"{r[key]:.3f}{extra}")

    # 3. robot measurements help (standard protocol)
    for kind in [k for k in kinds if registry.pose_filter_measures(k)]:
        a, b = find(rows, "standard", "all", kind), find(rows, "standard", "landmarks", kind)
        reference = kind == REFERENCE
        name = f"standard {kind} mean RMSE all < landmarks"
        if reference:
            name += " [reference: naive is overconfident on purpose, not counted]"
        if a is None or b is None:
            add(name, None, missing("standard", "all" if a is None else "landmarks", kind), reference)
        else:
            add(name, a["mean_rmse_m"] < b["mean_rmse_m"],
                f"all {a['mean_rmse_m']:.3f} m, landmarks {b['mean_rmse_m']:.3f} m "
                f"({100.0 * (a['mean_rmse_m'] / b['mean_rmse_m'] - 1.0):+.1f}%)", reference)  # fmt: skip

    # 4. message loss
    for protocol in ("standard", "colo"):
        r = find(rows, protocol, "all", "decentralized", LOSS)
        name = f"{protocol} decentralized {LOSS:.0%} message loss: mean RMSE growth <= {LOSS_GROWTH_TARGET:g}%"
        if r is None or r["growth_percent"] is None:
            add(name, None, missing(protocol, "all", "decentralized", LOSS if r is None else 0.0))
        else:
            base = find(rows, protocol, "all", "decentralized")
            m = r["messages"]
            add(name, r["growth_percent"] <= LOSS_GROWTH_TARGET,
                f"{base['mean_rmse_m']:.3f} -> {r['mean_rmse_m']:.3f} m ({r['growth_percent']:+.1f}%; "
                f"{m['broadcasts_lost']} broadcasts and {m['measurements_lost']} measurements lost of "
                f"{m['robot_measurements']})")  # fmt: skip

    # 5. speed
    r = find(rows, "standard", "all", "decentralized")
    name = f"standard decentralized {STANDARD_DURATION:g} s at least {REAL_TIME_TARGET:g}x real time"
    if r is None:
        add(name, None, missing("standard", "all", "decentralized"))
    else:
        add(name, r["real_time_factor"] >= REAL_TIME_TARGET,
            f"{r['real_time_factor']:.0f}x ({r['duration_s']:.0f} s in {r['wall_time_s']:.2f} s)")  # fmt: skip
    return out


def main(argv: list[str]) -> int:
    args = parse(argv)
    try:
        data = loader.load_dataset(args.dataset)
    except MrclamError as e:
        _usage_error(str(e).splitlines()[0])
    ids = [r.id for r in data.robots]
    todo = plan(args.kinds)
    colo = PROTOCOLS["colo"]
    print(f"{data.name}: {len(todo)} replays; standard = first {STANDARD_DURATION:g} s, colo = start {colo.start:g} s, "
          f"{colo.duration:g} s, robots {', '.join(map(str, colo.landmark_blind))} landmark-blind; loss block: "
          f"message_loss {LOSS:g}, seed {SEED}", flush=True)  # fmt: skip
    widths = widths_of(ids)
    rows: list[dict[str, Any]] = []
    if not args.markdown:
        print_row(_header(ids), widths)
    for k, (protocol, measurements, kind, loss) in enumerate(todo):
        rows.append(run_row(data, protocol, measurements, kind, loss))
        if loss > 0:
            add_growth(rows)
        if not args.markdown:
            if loss > 0 and todo[k - 1][3] == 0.0:
                print(f"-- message loss {LOSS:g} (growth: mean RMSE over the loss-free row)", flush=True)
            print_row(_cells(rows[-1], ids), widths)
    if args.markdown:
        markdown(rows, ids)

    results = checks(rows, args.kinds, ids)
    print()
    print("checks")
    for c in results:
        print(f"   {c['result']:4s}  {c['check']}: {c['detail']}")
    counted = [c for c in results if not c["reference"] and c["result"] != "SKIP"]
    n_pass = sum(c["result"] == "PASS" for c in counted)
    skipped = sum(c["result"] == "SKIP" for c in results)
    print(f"   {n_pass} of {len(counted)} pass" + (f", {skipped} skipped" if skipped else "")
          + f" ({REFERENCE} reference not counted)")  # fmt: skip

    if args.json is not None:
        doc = {"dataset": data.name, "path": str(data.path), "kinds": args.kinds, "robots": ids,
               "standard_duration_s": STANDARD_DURATION, "rows": rows, "checks": results}  # fmt: skip
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
