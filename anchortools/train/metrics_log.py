"""``RUN/metrics.jsonl``: one JSON object per line, per logged step and per epoch, appended as
training goes (``pandas.read_json(path, lines=True)`` or ``polars.read_ndjson`` read it), and a
plain progress line every few seconds on a stream that is not a terminal, so a CI or pipeline
log is never silent for minutes."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any, TextIO

__all__ = ["METRICS_FILE", "MetricsLog", "ProgressLines"]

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


class ProgressLines:
    """``stage 1 epoch 2/30: 120/825 steps, 14.2 steps/s, loss 2.31`` every ``every_s`` seconds
    on ``stream`` when it is not a terminal (a terminal has the tqdm bar instead)."""

    def __init__(self, every_s: float = 10.0, stream: TextIO | None = None,
                 enabled: bool = True) -> None:
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self.enabled = enabled and not getattr(self.stream, "isatty", lambda: False)()
        self._last = self._t0 = time.monotonic()

    def start(self, what: str, total: int) -> None:
        self.what, self.total = what, total
        self._t0 = self._last = time.monotonic()

    def update(self, done: int, loss: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < self.every_s:
            return
        rate = done / max(now - self._t0, 1e-9)
        self.stream.write(f"{self.what}: {done}/{self.total} steps, {rate:.1f} steps/s, "
                          f"loss {loss:.4f}\n")
        self.stream.flush()
        self._last = now
