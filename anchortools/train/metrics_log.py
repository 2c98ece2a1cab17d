"""``RUN/metrics.jsonl``: one JSON object per line, per logged step and per epoch, appended as
training goes (``pandas.read_json(path, lines=True)`` or ``polars.read_ndjson`` read it). The
progress lines off a terminal are :mod:`anchortools.progress`'s."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

__all__ = ["METRICS_FILE", "MetricsLog"]

METRICS_FILE = "metrics.jsonl"


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return v


class MetricsLog:
    """Append records to ``FOLDER/metrics.jsonl``; ``folder`` is read at every write (a run
    folder that moves from its temporary sibling into place keeps one file)."""

    def __init__(self, folder: Any) -> None:
        self._folder = folder

    def write(self, kind: str, record: dict[str, Any]) -> None:
        """One line ``{"type": kind, "time": unix seconds, **record}``."""
        path = Path(self._folder()) / METRICS_FILE
        line = json.dumps({"type": kind, "time": round(time.time(), 3), **_clean(record)})
        with path.open("a") as f:
            f.write(line + "\n")
