"""One progress display for every long loop: a tqdm bar on a terminal, and where stderr is not a
terminal (a CI log, a pipeline's log file, ``nohup``) a plain line every few seconds, so such a
log is never silent for minutes::

    make-dataset: 12,000/33,698 samples (35.6 %), 812.4 samples/s, 15 s, eta 27 s

The interval is ``ANCHORTOOLS_PROGRESS_EVERY`` seconds (default 10; ``0`` prints no lines).
A loop shorter than the interval prints nothing, and a closing line is written only when an
earlier line was.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from typing import Any, TextIO

__all__ = ["EVERY_ENV", "LineProgress", "PhaseProgress", "progress_bar"]

#: Environment variable: seconds between progress lines off a terminal.
EVERY_ENV = "ANCHORTOOLS_PROGRESS_EVERY"
_DEFAULT_EVERY_S = 10.0


def _every_s() -> float:
    raw = os.environ.get(EVERY_ENV, "")
    try:
        every = float(raw) if raw.strip() else _DEFAULT_EVERY_S
    except ValueError:
        return _DEFAULT_EVERY_S
    return every if every >= 0 and every == every else _DEFAULT_EVERY_S


def _is_tty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class LineProgress:
    """The subset of tqdm's interface the package uses (iterate, ``update``, ``set_postfix``,
    ``set_postfix_str``, ``close``, context manager), printing a line every ``every_s``."""

    def __init__(self, iterable: Iterable[Any] | None = None, *, total: int | None = None,
                 desc: str = "", unit: str = "it", stream: TextIO | None = None,
                 every_s: float | None = None) -> None:
        self.iterable = iterable
        if total is None and iterable is not None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except TypeError:
                total = None
        self.total = total
        self.desc, self.unit = desc, unit
        self.stream = stream or sys.stderr
        self.every_s = _every_s() if every_s is None else float(every_s)
        self.n = 0
        self.postfix = ""
        self._t0 = self._last = time.monotonic()
        self._printed = False
        self._closed = False

    def __iter__(self) -> Iterator[Any]:
        if self.iterable is None:
            raise TypeError("LineProgress built without an iterable")
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_postfix(self, ordered_dict: dict[str, Any] | None = None, refresh: bool = True,
                    **kwargs: Any) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = str(s)

    def line(self) -> str:
        """The current progress line (no newline)."""
        el = max(time.monotonic() - self._t0, 1e-9)
        rate = self.n / el
        done = f"{self.n:,}" if self.total is None else f"{self.n:,}/{self.total:,}"
        parts = [f"{done} {self.unit}"]
        if self.total:
            parts[0] += f" ({100.0 * self.n / self.total:.1f} %)"
        parts.append(f"{rate:,.1f} {self.unit}/s")
        parts.append(f"{el:.0f} s")
        if self.total and rate > 0 and self.n < self.total:
            parts.append(f"eta {(self.total - self.n) / rate:.0f} s")
        if self.postfix:
            parts.append(self.postfix)
        return f"{self.desc}: " + ", ".join(parts) if self.desc else ", ".join(parts)

    def _emit(self) -> None:
        self.stream.write(self.line() + "\n")
        self.stream.flush()
        self._printed = True
        self._last = time.monotonic()

    def update(self, n: int | float = 1) -> None:
        self.n += int(n)
        if self.every_s > 0 and time.monotonic() - self._last >= self.every_s:
            self._emit()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._printed:
            self._emit()


def progress_bar(iterable: Iterable[Any] | None = None, *, total: int | None = None,
                 desc: str = "", unit: str = "it", enabled: bool | None = True,
                 leave: bool = False, stream: TextIO | None = None) -> Any:
    """A progress display over ``iterable`` (or updated by hand with ``total``).

    ``enabled``: False shows nothing (e.g. ``--json``); True or None: a tqdm bar when
    ``stream`` (default stderr) is a terminal, else :class:`LineProgress` lines.
    """
    stream = stream or sys.stderr
    if enabled is not False and not _is_tty(stream):
        return LineProgress(iterable, total=total, desc=desc, unit=unit, stream=stream)
    from tqdm.auto import tqdm  # only where a bar is drawn (or disabled): ~0.1 s to import

    if enabled is False:
        return tqdm(iterable, total=total, desc=desc, unit=unit, disable=True)
    return tqdm(iterable, total=total, desc=desc, unit=unit, leave=leave, file=stream)


class PhaseProgress:
    """A progress display of work in phases, each counted against its own total: call it as
    ``progress(phase, done, total)`` with how far the phase is (e.g. ``("init", 3, 12)`` after
    the third of 12 seeding runs, then ``("lloyd", 5, 300)`` after 5 of at most 300 Lloyd
    iterations). A new phase closes the previous phase's display and opens one of its own
    (:func:`progress_bar`), so a log reads ``k-means init: 3/12 runs (25.0 %), ...`` then
    ``k-means: 5/300 iterations (1.7 %), ...``.

    Args:
        phases: ``{phase: (description, unit)}``; a phase not named shows as
            ``"PHASE"`` counted in ``"it"``.
        enabled, stream: as :func:`progress_bar`.
    """

    def __init__(self, phases: Mapping[str, tuple[str, str]], *, enabled: bool | None = True,
                 stream: TextIO | None = None) -> None:
        self.phases = dict(phases)
        self.enabled, self.stream = enabled, stream
        self.phase: str | None = None
        self.bar: Any = None

    def __call__(self, phase: str, done: int, total: int | None = None) -> None:
        if phase != self.phase or self.bar is None:
            self.close()
            desc, unit = self.phases.get(phase, (phase, "it"))
            self.bar = progress_bar(total=total, desc=desc, unit=unit, enabled=self.enabled,
                                    stream=self.stream)
            self.phase = phase
        if done > self.bar.n:
            self.bar.update(done - self.bar.n)

    def close(self) -> None:
        """Close the current phase's display (its closing line, where it printed one)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> PhaseProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
