"""Bench2Drive comfort bounds applied to a planned trajectory, by finite differences.

The trajectory is ``T`` waypoints at ``k dt`` (t0 excluded) in the ego frame at t0; the ego's
position at t0 (the origin) is prepended, so ``T + 1`` points give ``T`` velocities, ``T - 1``
accelerations and ``T - 2`` jerks. Bench2Drive filters 20-frame CARLA segments at 10 Hz with a
Savitzky-Golay filter first; here there is no filter (the plan is already smooth or it is not),
which makes the check stricter on noisy plans.
"""

from __future__ import annotations

import numpy as np

__all__ = ["COMFORT_BOUNDS", "comfort_pass", "kinematics"]

#: Bench2Drive's bounds (notes/simlingo.md): (name, lower, upper); open intervals.
COMFORT_BOUNDS: tuple[tuple[str, float, float], ...] = (
    ("lon_acc", -4.05, 2.40),
    ("lat_acc", -4.89, 4.89),
    ("jerk", -8.37, 8.37),
    ("lon_jerk", -4.13, 4.13),
    ("yaw_acc", -1.93, 1.93),
    ("yaw_rate", -0.95, 0.95),
)

#: Below this speed (m/s) the heading of a segment is undefined; the previous one is kept.
STILL_SPEED = 0.2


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
    raw = np.arctan2(vel[..., 1], vel[..., 0])
    heading = np.empty_like(raw)
    prev = np.zeros(n)
    for k in range(raw.shape[1]):  # hold the heading while (nearly) standing still
        cur = np.where(speed[:, k] > STILL_SPEED, raw[:, k], prev)
        heading[:, k] = cur
        prev = cur
    heading = np.unwrap(heading, axis=1)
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


def comfort_pass(traj: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Per trajectory, whether each bound holds at every step, and ``all`` of them: (N,) bool."""
    kin = kinematics(traj, dt)
    out: dict[str, np.ndarray] = {}
    for name, lo, hi in COMFORT_BOUNDS:
        v = kin[name]
        out[name] = (
            np.all((v > lo) & (v < hi), axis=1) if v.shape[1] else np.ones(v.shape[0], bool)
        )
    out["all"] = np.logical_and.reduce([out[name] for name, _, _ in COMFORT_BOUNDS])
    return out
