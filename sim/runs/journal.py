"""The resumable run journal of ``cdcl tstar`` and ``cdcl montecarlo`` (``OUT/runs-<job key>.jsonl``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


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
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                self.done[(_tkey(rec["travel_time"]), int(rec["m"]))] = rec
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
