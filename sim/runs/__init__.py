"""Run folders: one write/read pair per format, typed results, atomic writes.

``episode`` (``cdcl run``: summary.json, trajectory.npz), ``montecarlo`` (montecarlo.json, envelope.npz),
``mrclam`` (``cdcl mrclam``: summary.json, trajectory.npz), ``journal`` (the resumable run journal of
``tstar``/``montecarlo``) and ``atomic`` (the write-then-rename helpers all of them use); ``folder`` (a run
folder appears whole) and ``writes`` (the write policy: which paths a command may write, checked before it works).
"""

from __future__ import annotations

from typing import Any

from sim.core.errors import CdclError


class RunFolderError(CdclError, ValueError):
    """A folder does not hold the run files a reader expects (one line naming the file)."""


class SummaryLookup:
    """Looks values up in the ``summary`` attribute of a run read back from its folder."""

    summary: dict[str, Any] | None

    def get(self, *keys: str) -> Any:
        """A value of the summary by its key path, or None (no summary, or no such key)."""
        value: Any = self.summary
        for key in keys:
            if not isinstance(value, dict) or key not in value:
                return None
            value = value[key]
        return value
