"""A run's metrics.jsonl: one JSON object per line, appended as training goes.

Lines are {"kind": "train" | "eval" | "event", "step": int, ...}: a train record per call (the
means of its good steps), an eval record per held-out evaluation, and events ("compiled",
"data", "checkpoint", "best", "diverged", "heldout_changed"). Only process 0 writes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from contactjax import parallel
from contactjax._files import atomic_write_text

METRICS_FILE = "metrics.jsonl"  # in every run directory


def _json_value(v: Any) -> Any:
    v = np.asarray(v)
    if v.dtype == bool:
        return bool(v)
    if np.issubdtype(v.dtype, np.integer):
        return int(v)
    f = float(v)
    return f if math.isfinite(f) else str(f)  # JSON has no NaN/Inf: write "nan", "inf"


class MetricsLog:
    """metrics.jsonl of one run; `truncate_after(step)` drops the lines past a resumed step."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def truncate_after(self, step: int) -> None:
        if not parallel.is_primary() or not self.path.exists():  # one writer, as in `write`
            return
        keep = [ln for ln in self.path.read_text().splitlines()
                if ln.strip() and json.loads(ln).get("step", 0) <= step]
        atomic_write_text(self.path, "".join(ln + "\n" for ln in keep))

    def write(self, record: dict[str, Any]) -> None:
        if not parallel.is_primary():  # one writer in a multi-host run
            return
        # strings and plain containers (an event's details) are written as they are
        rec = {k: (v if isinstance(v, str | dict | list) else _json_value(v))
               for k, v in record.items()}
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()

    def event(self, step: int, event: str, **details: Any) -> None:
        """Appends {"kind": "event", "step", "event", **details}."""
        self.write({"kind": "event", "step": step, "event": event, **details})

    def read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        return [json.loads(ln) for ln in self.path.read_text().splitlines() if ln.strip()]


def read_metrics(path: str | Path, kind: str | None = "train") -> list[dict[str, Any]]:
    """The records of a metrics.jsonl (of one kind, or all when kind is None)."""
    recs = MetricsLog(Path(path)).read()
    return recs if kind is None else [r for r in recs if r.get("kind") == kind]


__all__ = ["METRICS_FILE", "MetricsLog", "read_metrics"]
