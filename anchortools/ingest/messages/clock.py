"""Header stamps or log (receive) time: which clock a pose stream is read on."""

from __future__ import annotations

import numpy as np

__all__ = ["choose_clock", "header_stamps_valid"]


def header_stamps_valid(h: np.ndarray, jitter_s: float = 0.05) -> tuple[bool, str]:
    """Whether header stamps can serve as the clock, and why not.

    Valid: all non-zero, not all equal, non-decreasing apart from small jitter (backward
    steps of at most ``jitter_s`` seconds, on at most 5 % of the steps).
    """
    h = np.asarray(h, dtype=np.int64)
    if len(h) == 0:
        return False, "no header stamps"
    if np.any(h <= 0):
        return False, f"{int(np.sum(h <= 0))} zero or negative header stamps"
    if len(h) > 1 and np.all(h == h[0]):
        return False, "all header stamps are equal"
    d = np.diff(h)
    back = d < 0
    if np.any(d < -int(jitter_s * 1e9)):
        return False, f"header stamps go back by up to {-d.min() / 1e9:.3f} s"
    if back.sum() > 0.05 * max(len(d), 1):
        return False, f"header stamps go back on {int(back.sum())} of {len(d)} steps"
    return True, "header stamps valid"


def choose_clock(
    header_ns: np.ndarray, log_ns: np.ndarray, clock: str = "auto"
) -> tuple[str, str | None]:
    """``("header" | "log", warning or None)`` for a pose stream."""
    if clock == "log":
        return "log", None
    if clock == "header":
        ok, why = header_stamps_valid(header_ns)
        return "header", None if ok else f"clock=header requested but {why}"
    ok, why = header_stamps_valid(header_ns)
    if ok:
        return "header", None
    return "log", f"{why}; using log (receive) time"
