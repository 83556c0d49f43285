"""The resumable run journal of ``cdcl tstar`` and ``cdcl montecarlo`` (``OUT/runs-<job key>.jsonl``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sim.runs import RunFolderError


class Journal:
    """Append-only record of finished runs of one job, ``OUT/runs-<job key>.jsonl`` (one JSON line a run).

    ``job_key`` is the digest of everything that fixes the runs' results (``sim.studies.montecarlo.Job.key``);
    ``folder`` None keeps the journal in memory only.

    A line is written whole and flushed as soon as its run finishes; a torn last line (an interrupted write)
    is ignored on reading. Per-step arrays are not journaled.
    """

    def __init__(self, folder: Path | None, job_key: str) -> None:
        self.path = None if folder is None else Path(folder) / f"runs-{job_key}.jsonl"
        self.done: dict[tuple[str, int], dict[str, Any]] = {}
        if self.path is not None and self.path.exists():
            if not self.path.is_file():
                raise RunFolderError(f"journal {self.path}: is not a file")
            for number, raw in enumerate(self.path.read_bytes().splitlines(), start=1):
                try:
                    line = raw.decode("utf-8")
                except UnicodeDecodeError:
                    raise RunFolderError(
                        f"journal {self.path}, line {number}: not UTF-8 text (not written by cdcl); "
                        "delete the file to start the job afresh"
                    ) from None
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a torn line (an interrupted write): that run is simply run again
                try:
                    self.done[(_tkey(rec["travel_time"]), int(rec["m"]))] = rec
                except (TypeError, KeyError, ValueError):
                    raise RunFolderError(
                        f"journal {self.path}, line {number}: expected a run record with travel_time and m; "
                        "delete the file to start the job afresh"
                    ) from None
        self.resumed = len(self.done)

    def get(self, travel_time: float, m: int) -> dict[str, Any] | None:
        return self.done.get((_tkey(travel_time), m))

    def add(self, record: dict[str, Any]) -> None:
        rec = {k: v for k, v in record.items() if k != "arrays"}
        self.done[(_tkey(rec["travel_time"]), int(rec["m"]))] = rec
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as f:
                f.write(json.dumps(rec) + "\n")
                f.flush()


def _tkey(travel_time: float) -> str:
    return f"{float(travel_time):.9g}"
