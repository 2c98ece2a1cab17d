"""Optional smoothing of a segment's positions before resampling."""

from __future__ import annotations

import numpy as np

__all__ = ["savgol_window_poses", "smooth_xy"]


def savgol_window_poses(t_ns: np.ndarray, window_s: float, polyorder: int) -> int:
    """The odd number of poses spanning about ``window_s`` at the segment's median rate.

    Returns 0 when the segment is too short (or too sparse) for a window longer than
    ``polyorder``; the caller then leaves it unsmoothed.
    """
    if len(t_ns) < 3:
        return 0
    step = float(np.median(np.diff(t_ns))) / 1e9
    if step <= 0:
        return 0
    n = round(window_s / step)
    n = n + 1 if n % 2 == 0 else n
    smallest = polyorder + 1 if polyorder % 2 == 0 else polyorder + 2  # odd and > polyorder
    n = max(n, smallest)
    return n if n <= len(t_ns) else 0


def smooth_xy(
    t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, window_s: float, polyorder: int
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Savitzky-Golay filter on x and y of one gap-free segment.

    The filter treats the poses as evenly spaced (true within a segment of a steady-rate log);
    it is linear and reproduces polynomials up to ``polyorder``, so rigid motions of the log and
    clock shifts commute with it. Returns ``(x, y, applied)``; ``applied`` is false when the
    segment is shorter than one window.
    """
    n = savgol_window_poses(t_ns, window_s, polyorder)
    if n == 0:
        return x, y, False
    from scipy.signal import savgol_filter  # heavy (~0.6 s): only when smoothing

    xs = savgol_filter(np.asarray(x, np.float64), n, polyorder, mode="interp")
    ys = savgol_filter(np.asarray(y, np.float64), n, polyorder, mode="interp")
    return xs, ys, True
