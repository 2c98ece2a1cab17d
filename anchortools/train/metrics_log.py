"""``RUN/metrics.jsonl``: one JSON object per line, per logged step and per epoch, appended as
training goes (``pandas.read_json(path, lines=True)`` or ``polars.read_ndjson`` read it). The
progress lines off a terminal are :mod:`anchortools.progress`'s.

With ``log="tensorboard"`` the same values also go to ``RUN/tensorboard/`` as TensorBoard
scalars (``torch.utils.tensorboard.SummaryWriter``): ``step/loss`` at every logged step (the
global step), ``epoch/train_loss`` and ``epoch/val_loss`` at every epoch (the epoch number).
That needs the ``tensorboard`` package (``pip install 'anchortools[tensorboard]'``)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from anchortools.defaults import LOG_TARGETS
from anchortools.errors import AnchortoolsError

__all__ = ["LOG_TARGETS", "METRICS_FILE", "TENSORBOARD_DIR", "MetricsLog", "MissingPackage",
           "require_tensorboard"]

METRICS_FILE = "metrics.jsonl"
#: The run's TensorBoard folder (``RUN/tensorboard/``) with ``log="tensorboard"``.
TENSORBOARD_DIR = "tensorboard"


class MissingPackage(AnchortoolsError):
    """An optional package a requested feature needs is not installed."""


def require_tensorboard() -> Any:
    """``torch.utils.tensorboard.SummaryWriter``.

    Raises:
        MissingPackage: the ``tensorboard`` package cannot be imported.
    """
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise MissingPackage(
            "--log tensorboard needs the 'tensorboard' package, which is not installed "
            "(pip install tensorboard, or pip install 'anchortools[tensorboard]')") from None
    return SummaryWriter


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return v


class _TensorBoard:
    """The scalars of the metrics records in ``FOLDER/tensorboard/``; a folder that moved
    (the run's temporary sibling into place) gets a new writer there, the old one closed."""

    def __init__(self, writer_class: Any) -> None:
        self._writer_class = writer_class
        self._writer: Any = None
        self._dir: Path | None = None

    def write(self, folder: Path, kind: str, record: dict[str, Any]) -> None:
        logdir = folder / TENSORBOARD_DIR
        if self._writer is None or logdir != self._dir:
            self.close()
            self._writer, self._dir = self._writer_class(log_dir=str(logdir)), logdir
        if kind == "step" and _number(record.get("loss")):
            self._writer.add_scalar("step/loss", record["loss"], int(record["step"]))
        elif kind == "epoch":
            for key in ("train_loss", "val_loss"):
                if _number(record.get(key)):
                    self._writer.add_scalar(f"epoch/{key}", record[key], int(record["epoch"]))
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._writer = None


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class MetricsLog:
    """Append records to ``FOLDER/metrics.jsonl``; ``folder`` is read at every write (a run
    folder that moves from its temporary sibling into place keeps one file).

    Args:
        folder: a callable returning the run folder's current path.
        log: None, or ``"tensorboard"``: the same scalars into ``FOLDER/tensorboard/`` too
            (raises :class:`MissingPackage` without the ``tensorboard`` package).
    """

    def __init__(self, folder: Any, log: str | None = None) -> None:
        self._folder = folder
        if log is not None and log not in LOG_TARGETS:
            raise ValueError(f"log must be one of {LOG_TARGETS} or None, got {log!r}")
        self._tb = _TensorBoard(require_tensorboard()) if log == "tensorboard" else None

    def write(self, kind: str, record: dict[str, Any]) -> None:
        """One line ``{"type": kind, "time": unix seconds, **record}`` (and its scalars)."""
        folder = Path(self._folder())
        path = folder / METRICS_FILE
        clean = _clean(record)
        line = json.dumps({"type": kind, "time": round(time.time(), 3), **clean})
        with path.open("a") as f:
            f.write(line + "\n")
        if self._tb is not None:
            self._tb.write(folder, kind, clean)

    def close(self) -> None:
        """Flush and close the TensorBoard writer (nothing to do without one)."""
        if self._tb is not None:
            self._tb.close()
