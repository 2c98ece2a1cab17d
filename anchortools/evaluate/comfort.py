"""Bench2Drive comfort bounds applied to a planned trajectory.

The trajectory is ``T`` waypoints at ``k dt`` (t0 excluded) in the ego frame at t0; the ego's
position at t0 (the origin) is prepended. Two ways to get its kinematics:

- ``"savgol"`` (:func:`kinematics_savgol`, Bench2Drive's definition, the report's ``comfort``):
  the plan is resampled to Bench2Drive's 10 Hz (cubic spline), then Savitzky-Golay filtered,
  window 7 (0.7 s), order 2, ``delta = 0.1 s`` (``scipy.signal.savgol_filter``). Velocity =
  the filter's first derivative of the positions, the acceleration vector = its first
  derivative of the velocity; heading from the velocity (held while nearly still); lon / lat
  acceleration = the acceleration along / across the heading, smoothed; ``jerk`` = derivative
  of the smoothed acceleration magnitude (Bench2Drive's "magnitude jerk") and ``lon_jerk`` of
  the lon acceleration; yaw rate = derivative of the unwrapped heading, smoothed; yaw
  acceleration = derivative of the yaw rate (Bench2Drive's script checks its smoothed yaw
  *rate* against the yaw-acceleration bound; this uses the derivative, as nuPlan does).
  Bench2Drive applies it to 20-frame CARLA segments of measured acceleration and angular
  velocity; here the plan's positions are all there is.
- ``"finite"`` (:func:`kinematics`): plain finite differences, no filter: ``T + 1`` points give
  ``T`` velocities, ``T - 1`` accelerations and ``T - 2`` jerks. Stricter on noisy plans.
"""

from __future__ import annotations

import numpy as np

__all__ = ["COMFORT_BOUNDS", "METHODS", "SAVGOL_DT", "SAVGOL_ORDER", "SAVGOL_WINDOW",
           "comfort_pass", "kinematics", "kinematics_savgol"]

#: Bench2Drive's bounds (notes/simlingo.md): (name, lower, upper); open intervals.
COMFORT_BOUNDS: tuple[tuple[str, float, float], ...] = (
    ("lon_acc", -4.05, 2.40),
    ("lat_acc", -4.89, 4.89),
    ("jerk", -8.37, 8.37),
    ("lon_jerk", -4.13, 4.13),
    ("yaw_acc", -1.93, 1.93),
    ("yaw_rate", -0.95, 0.95),
)

#: How :func:`comfort_pass` gets the kinematics.
METHODS = ("savgol", "finite")
#: Bench2Drive's Savitzky-Golay filter (notes/simlingo.md section 4).
SAVGOL_WINDOW, SAVGOL_ORDER, SAVGOL_DT = 7, 2, 0.1

#: Below this speed (m/s) the heading of a segment is undefined; the previous one is kept.
STILL_SPEED = 0.2


def _held_heading(vel: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Heading of ``vel (N, P, 2)``, the previous one kept below :data:`STILL_SPEED`, unwrapped."""
    raw = np.arctan2(vel[..., 1], vel[..., 0])
    heading = np.empty_like(raw)
    prev = np.zeros(raw.shape[0])
    for k in range(raw.shape[1]):
        cur = np.where(speed[:, k] > STILL_SPEED, raw[:, k], prev)
        heading[:, k] = cur
        prev = cur
    return np.unwrap(heading, axis=1)


def kinematics(traj: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Finite-difference kinematics of ``(N, T, 2)`` trajectories (float64).

    Returns ``speed (N, T)`` and ``heading (N, T)`` per segment, ``lon_acc``, ``lat_acc``,
    ``yaw_rate`` ``(N, T-1)``, ``yaw_acc`` and ``lon_jerk`` ``(N, T-2)`` and ``jerk (N, T-2)``
    (magnitude of the jerk vector, hence >= 0).
    """
    p = np.asarray(traj, np.float64)
    n = p.shape[0]
    pts = np.concatenate([np.zeros((n, 1, 2)), p], axis=1)
    vel = np.diff(pts, axis=1) / dt  # (N, T, 2)
    speed = np.linalg.norm(vel, axis=-1)
    heading = _held_heading(vel, speed)
    yaw_rate = np.diff(heading, axis=1) / dt
    lon_acc = np.diff(speed, axis=1) / dt
    lat_acc = 0.5 * (speed[:, 1:] + speed[:, :-1]) * yaw_rate
    acc_vec = np.diff(vel, axis=1) / dt
    jerk = np.linalg.norm(np.diff(acc_vec, axis=1), axis=-1) / dt
    return {
        "speed": speed,
        "heading": heading,
        "lon_acc": lon_acc,
        "lat_acc": lat_acc,
        "yaw_rate": yaw_rate,
        "yaw_acc": np.diff(yaw_rate, axis=1) / dt,
        "lon_jerk": np.diff(lon_acc, axis=1) / dt,
        "jerk": jerk,
    }


def kinematics_savgol(
    traj: np.ndarray, dt: float, window: int = SAVGOL_WINDOW, order: int = SAVGOL_ORDER,
    rate_dt: float = SAVGOL_DT,
) -> dict[str, np.ndarray]:
    """Savitzky-Golay kinematics of ``(N, T, 2)`` trajectories, Bench2Drive style (float64).

    The plan (origin prepended) is first resampled to ``rate_dt`` (Bench2Drive's 10 Hz) by a
    not-a-knot cubic spline in time, exact for paths up to cubic, so that the filter's window
    spans the same 0.7 s as Bench2Drive's (7 samples of a 4 Hz plan would span 1.75 s and
    smooth a 1 m zigzag away). Every array is ``(N, P)``, one value per resampled point:
    ``speed``, ``heading``, ``lon_acc``, ``lat_acc``, ``jerk``, ``lon_jerk``, ``yaw_rate``,
    ``yaw_acc``. ``window`` is clipped to ``P`` (and made odd); it must exceed ``order``.
    """
    from scipy.interpolate import CubicSpline
    from scipy.signal import savgol_filter

    p = np.asarray(traj, np.float64)
    n, steps = p.shape[0], p.shape[1]
    pts = np.concatenate([np.zeros((n, 1, 2)), p], axis=1)
    t = np.arange(steps + 1) * dt
    m = int(np.floor(steps * dt / rate_dt + 1e-9)) + 1
    if steps >= 3 and abs(rate_dt - dt) > 1e-12:
        pts = CubicSpline(t, pts, axis=1)(np.arange(m) * rate_dt)
        h = rate_dt
    else:
        h = dt
    w = min(window, pts.shape[1])
    w -= 1 - w % 2
    if w <= order:
        raise ValueError(f"{pts.shape[1]} points are too few for a Savitzky-Golay filter of "
                         f"order {order}")

    def sg(x: np.ndarray, deriv: int = 0) -> np.ndarray:
        return savgol_filter(x, w, order, deriv=deriv, delta=h, axis=1)

    vel = sg(pts, 1)  # (N, P, 2)
    acc = sg(vel, 1)
    speed = np.linalg.norm(vel, axis=-1)
    heading = _held_heading(vel, speed)
    fwd = np.stack([np.cos(heading), np.sin(heading)], -1)
    left = np.stack([-np.sin(heading), np.cos(heading)], -1)
    lon_acc = sg((acc * fwd).sum(-1))
    lat_acc = sg((acc * left).sum(-1))
    mag_acc = sg(np.linalg.norm(acc, axis=-1))
    yaw_rate = sg(heading, 1)
    return {
        "speed": speed,
        "heading": heading,
        "lon_acc": lon_acc,
        "lat_acc": lat_acc,
        "jerk": sg(mag_acc, 1),
        "lon_jerk": sg(lon_acc, 1),
        "yaw_rate": sg(yaw_rate),
        "yaw_acc": sg(yaw_rate, 1),
    }


def comfort_pass(traj: np.ndarray, dt: float, method: str = "finite") -> dict[str, np.ndarray]:
    """Per trajectory, whether each bound holds at every step, and ``all`` of them: (N,) bool.

    ``method``: ``"savgol"`` (Bench2Drive's filter, :func:`kinematics_savgol`) or ``"finite"``
    (unfiltered finite differences, :func:`kinematics`).
    """
    if method not in METHODS:
        raise ValueError(f"unknown comfort method {method!r} (known: {', '.join(METHODS)})")
    kin = kinematics_savgol(traj, dt) if method == "savgol" else kinematics(traj, dt)
    out: dict[str, np.ndarray] = {}
    for name, lo, hi in COMFORT_BOUNDS:
        v = kin[name]
        out[name] = (
            np.all((v > lo) & (v < hi), axis=1) if v.shape[1] else np.ones(v.shape[0], bool)
        )
    out["all"] = np.logical_and.reduce([out[name] for name, _, _ in COMFORT_BOUNDS])
    return out
