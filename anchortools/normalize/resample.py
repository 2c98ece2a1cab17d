"""Resampling primitives: poses at times, the ego frame, polylines at arc lengths.

Positions are interpolated linearly in time (error at most ``a h^2 / 8`` for an acceleration
``a`` and pose spacing ``h``, e.g. 2.5 mm for 2 m/s^2 at 10 Hz); yaw is interpolated on the
unwrapped angle so a turn through +-pi never jumps.
"""

from __future__ import annotations

import numpy as np

from anchortools.geometry import to_ego

__all__ = ["arc_length", "decimate", "resample_polyline", "to_ego"]


def arc_length(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cumulative arc length of a polyline, starting at 0."""
    out = np.zeros(len(x))
    if len(x) > 1:
        out[1:] = np.cumsum(np.hypot(np.diff(x), np.diff(y)))
    return out


def decimate(x: np.ndarray, y: np.ndarray, min_step: float) -> np.ndarray:
    """Indices of the poses kept when each must lie ``min_step`` from the previous kept one.

    The first pose is always kept, and the last one (unless it repeats the last kept one).
    This removes the zig-zag that position noise draws while a vehicle stands still, which
    would otherwise add metres of phantom arc length.
    """
    n = len(x)
    if n == 0:
        return np.zeros(0, np.int64)
    if min_step <= 0:
        steps = np.hypot(np.diff(x), np.diff(y))
        return np.concatenate([[0], np.nonzero(steps > 0)[0] + 1]).astype(np.int64)
    keep = [0]
    lx, ly = float(x[0]), float(y[0])
    m2 = min_step * min_step
    xs, ys = np.asarray(x, np.float64).tolist(), np.asarray(y, np.float64).tolist()
    for i in range(1, n):
        dx, dy = xs[i] - lx, ys[i] - ly
        if dx * dx + dy * dy >= m2:
            keep.append(i)
            lx, ly = xs[i], ys[i]
    if keep[-1] != n - 1 and (xs[-1], ys[-1]) != (xs[keep[-1]], ys[keep[-1]]):
        keep.append(n - 1)  # the polyline ends where the vehicle ended
    return np.asarray(keep, np.int64)


def resample_polyline(
    x: np.ndarray, y: np.ndarray, spacing: float, n: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """``n`` points at arc lengths ``0, spacing, ... (n-1) spacing`` along a polyline.

    Beyond the polyline's end the last point repeats. Returns ``(x, y, length)``.
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    s = arc_length(x, y)
    q = np.arange(n, dtype=np.float64) * spacing
    if len(x) == 1 or s[-1] <= 0:
        return np.full(n, x[0]), np.full(n, y[0]), 0.0
    keep = np.concatenate([[True], np.diff(s) > 0])  # np.interp needs strictly rising lengths
    s, x, y = s[keep], x[keep], y[keep]
    return np.interp(q, s, x), np.interp(q, s, y), float(s[-1])
