"""Dreamed trajectories: a kinematic bicycle model with a tracking controller, vectorised.

Every sample of a batch is rolled out at once (numpy over the batch, a Python loop only over
the simulation sub-steps). The model and controller:

- state ``(x, y, yaw, v, a, delta)`` in the ego frame at t0, starting at the origin with the
  sample's speed, longitudinal acceleration and the steering angle that matches its yaw rate;
- lateral control: pure pursuit on a reference polyline (1 m spacing) with lookahead
  ``clip(lookahead_gain * v + lookahead_min, lookahead_min, lookahead_max)``; the curvature is
  limited by the steering lock, the lateral-acceleration and yaw-rate bounds, and the steering
  rate;
- longitudinal control: P control ``a = kp (v_ref - v)`` (full braking when ``v_ref`` is a
  stop, ``<= STOP_REF``), clipped to the comfort bounds (braking ``-a_brake``, accelerating
  ``a_accel``) and the jerk bound; the speed never goes negative;
- kinematic bicycle (rear axle): ``x' = v cos yaw``, ``y' = v sin yaw``,
  ``yaw' = v tan(delta) / wheelbase``, integrated at ``dt / ceil(dt / 0.05)`` (about 20 Hz like
  SimLingo's dreamer) and sampled at the trajectory spec's ``k * dt``.

:func:`rollout_loop` is the same model one sample at a time in plain Python (``math``): the
reference for the tests and the benchmark's baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from anchortools.geometry import to_ego

__all__ = [
    "STOP_REF",
    "Limits",
    "Rollout",
    "crash_reference",
    "lateral_offset",
    "reference_polyline",
    "rollout",
    "rollout_loop",
    "speed_profile_from_future",
]


@dataclass(frozen=True)
class Limits:
    """Vehicle and comfort parameters of the rollout (Bench2Drive comfort bounds by default).

    ``jerk`` bounds the longitudinal jerk (Bench2Drive: ``|lon jerk| < 4.13 m/s^3``).
    """

    wheelbase: float = 2.7
    a_brake: float = 4.0
    a_accel: float = 2.4
    a_lat: float = 4.9
    jerk: float = 4.13
    yaw_rate: float = 0.95
    max_steer: float = 0.6
    steer_rate: float = 1.0
    kp: float = 1.5
    lookahead_gain: float = 0.6
    lookahead_min: float = 3.0
    lookahead_max: float = 20.0
    sim_dt: float = 0.05


@dataclass
class Rollout:
    """Rolled-out trajectories of N samples at the spec's ``k * dt`` (k = 1..T).

    Attributes:
        traj: ``(N, T, 2)`` positions (ego frame, metres).
        yaw: ``(N, T)`` headings.
        speed: ``(N, T)`` speeds, m/s.
        accel: ``(N, T)`` longitudinal accelerations.
        lat_accel: ``(N, T)`` lateral accelerations ``v^2 kappa``.
    """

    traj: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    lat_accel: np.ndarray


#: A reference speed at or below this (m/s) means "stop": the controller brakes at the bound.
STOP_REF = 0.05


def _substeps(dt: float, sim_dt: float) -> int:
    return max(1, math.ceil(dt / sim_dt - 1e-9))


def reference_polyline(path: np.ndarray, length: int) -> np.ndarray:
    """Resample paths at 1 m arc length from the origin, extended straight, to ``length`` points.

    Args:
        path: ``(N, P, 2)`` ego-frame paths (the origin is prepended); a path shorter than 1 mm
            in total is replaced by the +x axis.
        length: number of points (arc lengths ``0, 1, ..., length-1`` metres).

    Returns:
        ``(N, length, 2)`` float64.
    """
    path = np.asarray(path, dtype=np.float64)
    n, p = path.shape[:2]
    poly = np.concatenate([np.zeros((n, 1, 2)), path], axis=1)
    seg = np.linalg.norm(np.diff(poly, axis=1), axis=2)
    cum = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)  # (N, P+1)
    total = cum[:, -1]
    s = np.arange(length, dtype=np.float64)
    # interpolate every row at once: offset rows so one searchsorted serves all
    big = float(total.max() + length + 10.0)
    rows = np.arange(n)[:, None] * big
    flat_cum = (cum + rows).ravel()
    # strictly increasing keys for searchsorted (zero-length segments repeat a value: fine)
    q = np.minimum(s[None, :], total[:, None]) + rows
    j = np.clip(np.searchsorted(flat_cum, q.ravel(), side="right") - 1, 0, None).reshape(n, length)
    base = np.arange(n)[:, None] * (p + 1)
    j = np.clip(j - base, 0, p - 1)
    c0 = np.take_along_axis(cum, j, axis=1)
    c1 = np.take_along_axis(cum, j + 1, axis=1)
    w = np.where(
        c1 - c0 > 1e-12,
        (np.minimum(s[None], total[:, None]) - c0) / np.maximum(c1 - c0, 1e-12),
        0.0,
    )
    w = np.clip(w, 0.0, 1.0)[..., None]
    nn = np.arange(n)[:, None]
    pts = poly[nn, j] * (1 - w) + poly[nn, j + 1] * w
    # straight extension beyond the end, along the last metre's chord
    back = np.maximum(total - 1.0, 0.0)
    jb = np.clip(
        (np.searchsorted(flat_cum, back + rows[:, 0], side="right") - 1) - base[:, 0], 0, p - 1
    )
    cb0, cb1 = cum[np.arange(n), jb], cum[np.arange(n), jb + 1]
    wb = np.where(cb1 - cb0 > 1e-12, (back - cb0) / np.maximum(cb1 - cb0, 1e-12), 0.0)[:, None]
    pb = poly[np.arange(n), jb] * (1 - wb) + poly[np.arange(n), jb + 1] * wb
    end = poly[:, -1]
    d = end - pb
    dn = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(dn > 1e-6, d / np.maximum(dn, 1e-12), np.array([1.0, 0.0]))
    extra = np.maximum(s[None, :] - total[:, None], 0.0)[..., None]
    pts = pts + extra * d[:, None, :]
    degenerate = total < 1e-3
    if degenerate.any():
        pts[degenerate] = np.stack([s, np.zeros_like(s)], axis=1)[None]
    return pts


def lateral_offset(
    ref: np.ndarray, offset: np.ndarray, start: np.ndarray, transition: np.ndarray
) -> np.ndarray:
    """Shift a 1 m-spaced reference sideways (left positive) with a cosine transition.

    The shift is ``offset * (1 - cos(pi u)) / 2`` with ``u = clip((s - start) / transition, 0,
    1)`` at arc length ``s``: zero until ``start`` metres, the whole ``offset`` after
    ``start + transition``.
    """
    _n, length = ref.shape[:2]
    s = np.arange(length, dtype=np.float64)[None, :]
    u = np.clip((s - start[:, None]) / np.maximum(transition[:, None], 1e-6), 0.0, 1.0)
    shift = offset[:, None] * 0.5 * (1.0 - np.cos(np.pi * u))
    tangent = np.gradient(ref, axis=1)
    tn = np.linalg.norm(tangent, axis=2, keepdims=True)
    tangent = tangent / np.maximum(tn, 1e-12)
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)
    return ref + shift[..., None] * normal


def crash_reference(target: np.ndarray, length: int) -> np.ndarray:
    """Straight 1 m-spaced references from the origin through ``target`` ``(N, 2)``."""
    d = np.asarray(target, dtype=np.float64)
    dn = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(dn > 1e-6, d / np.maximum(dn, 1e-12), np.array([1.0, 0.0]))
    s = np.arange(length, dtype=np.float64)
    return s[None, :, None] * d[:, None, :]


def speed_profile_from_future(
    future: np.ndarray, speed: np.ndarray, dt: float, n_sub: int, sim_dt: float
) -> np.ndarray:
    """The expert's speed at each simulation step, ``(N, n_sub)``.

    Speeds between logged waypoints (``|p_k - p_{k-1}| / dt`` at ``(k - 1/2) dt``, with
    ``p_0`` the origin and ``v(0)`` the sample's speed), linearly interpolated.
    """
    future = np.asarray(future, dtype=np.float64)
    n, t = future.shape[:2]
    pts = np.concatenate([np.zeros((n, 1, 2)), future], axis=1)
    v = np.linalg.norm(np.diff(pts, axis=1), axis=2) / dt  # (N, T)
    tk = np.concatenate([[0.0], (np.arange(t) + 0.5) * dt])
    vk = np.concatenate([np.asarray(speed, np.float64)[:, None], v], axis=1)
    ts = (np.arange(n_sub) + 1) * sim_dt
    # vectorised interp over rows: same abscissae for every row
    j = np.clip(np.searchsorted(tk, ts, side="right") - 1, 0, t - 1)
    w = np.clip((ts - tk[j]) / (tk[j + 1] - tk[j]), 0.0, 1.0)
    out = vk[:, j] * (1 - w) + vk[:, j + 1] * w
    out[:, ts > tk[-1]] = vk[:, -1:]
    return out


def rollout(
    ref: np.ndarray,
    v_ref: np.ndarray,
    speed: np.ndarray,
    accel: np.ndarray,
    yaw_rate: np.ndarray,
    steps: int,
    dt: float,
    limits: Limits | None = None,
) -> Rollout:
    """Roll out N samples at once (see the module docstring for the model).

    Args:
        ref: ``(N, L, 2)`` lateral references at 1 m spacing (ego frame).
        v_ref: ``(N, n_sub)`` target speed at each simulation step, or ``(N,)`` constant, where
            ``n_sub = steps * ceil(dt / limits.sim_dt)``.
        speed, accel, yaw_rate: ``(N,)`` the ego's state at t0.
        steps, dt: the trajectory spec.

    Returns:
        :class:`Rollout` sampled at ``k * dt``.
    """
    lim = limits or Limits()
    sub = _substeps(dt, lim.sim_dt)
    h = dt / sub
    ref = np.asarray(ref, dtype=np.float64)
    n, length = ref.shape[:2]
    n_sim = steps * sub
    v_ref = np.asarray(v_ref, dtype=np.float64)
    if v_ref.ndim == 1:
        v_ref = np.repeat(v_ref[:, None], n_sim, axis=1)
    x = np.zeros(n)
    y = np.zeros(n)
    yaw = np.zeros(n)
    v = np.maximum(np.asarray(speed, np.float64), 0.0)
    a = np.clip(np.asarray(accel, np.float64), -lim.a_brake, lim.a_accel)
    kappa0 = np.where(v > 0.5, np.asarray(yaw_rate, np.float64) / np.maximum(v, 0.5), 0.0)
    delta = np.clip(np.arctan(kappa0 * lim.wheelbase), -lim.max_steer, lim.max_steer)
    idx = np.zeros(n, np.int64)
    window = math.ceil(60.0 * h) + 3  # metres a car can travel in one step, plus margin
    offs = np.arange(window)
    rows = np.arange(n)
    out = {k: np.empty((n, steps)) for k in ("x", "y", "yaw", "v", "a", "alat")}
    kappa_steer = math.tan(lim.max_steer) / lim.wheelbase
    for i in range(n_sim):
        # progress: nearest reference point within a forward window
        cand = np.minimum(idx[:, None] + offs[None, :], length - 1)
        dx = ref[rows[:, None], cand, 0] - x[:, None]
        dy = ref[rows[:, None], cand, 1] - y[:, None]
        idx = cand[rows, np.argmin(dx * dx + dy * dy, axis=1)]
        # pure pursuit
        ld = np.clip(
            lim.lookahead_gain * v + lim.lookahead_min, lim.lookahead_min, lim.lookahead_max
        )
        pos = np.minimum(idx + ld, length - 1.0)
        j0 = np.minimum(np.floor(pos).astype(np.int64), length - 2)
        w = pos - j0
        fx, fy = to_ego(ref[rows, j0, 0] * (1 - w) + ref[rows, j0 + 1, 0] * w,
                        ref[rows, j0, 1] * (1 - w) + ref[rows, j0 + 1, 1] * w, x, y, yaw)
        dist2 = np.maximum(fx * fx + fy * fy, 1e-6)
        kappa = 2.0 * fy / dist2
        # speed: P control, comfort and jerk bounds
        a_cmd = np.clip(lim.kp * (v_ref[:, i] - v), -lim.a_brake, lim.a_accel)
        a_cmd = np.where(v_ref[:, i] <= STOP_REF, -lim.a_brake, a_cmd)  # a stop brakes fully
        a = np.clip(a_cmd, a - lim.jerk * h, a + lim.jerk * h)
        v_new = np.maximum(v + a * h, 0.0)
        a = np.where(v_new <= 0.0, (v_new - v) / h, a)  # stopped: the brake holds
        # steering: curvature bounded at the faster of the two speeds of this step
        vv = np.maximum(np.maximum(v, v_new), 0.1)
        kmax = np.minimum(np.minimum(lim.a_lat / (vv * vv), lim.yaw_rate / vv), kappa_steer)
        kappa = np.clip(kappa, -kmax, kmax)
        d_cmd = np.arctan(kappa * lim.wheelbase)
        delta = np.clip(d_cmd, delta - lim.steer_rate * h, delta + lim.steer_rate * h)
        d_max = np.arctan(kmax * lim.wheelbase)
        delta = np.clip(delta, -d_max, d_max)  # the comfort bound wins over the steering rate
        k_now = np.tan(delta) / lim.wheelbase
        v_mid = 0.5 * (v + v_new)
        yaw_new = yaw + v_mid * k_now * h
        y_mid = 0.5 * (yaw + yaw_new)
        x = x + v_mid * np.cos(y_mid) * h
        y = y + v_mid * np.sin(y_mid) * h
        yaw = yaw_new
        v = v_new
        if (i + 1) % sub == 0:
            k = (i + 1) // sub - 1
            out["x"][:, k], out["y"][:, k], out["yaw"][:, k] = x, y, yaw
            out["v"][:, k], out["a"][:, k] = v, a
            out["alat"][:, k] = v * v * k_now
    return Rollout(
        traj=np.stack([out["x"], out["y"]], axis=-1),
        yaw=out["yaw"],
        speed=out["v"],
        accel=out["a"],
        lat_accel=out["alat"],
    )


def rollout_loop(
    ref: np.ndarray,
    v_ref: np.ndarray,
    speed: np.ndarray,
    accel: np.ndarray,
    yaw_rate: np.ndarray,
    steps: int,
    dt: float,
    limits: Limits | None = None,
) -> Rollout:
    """:func:`rollout`, one sample at a time in plain Python (the reference implementation)."""
    lim = limits or Limits()
    sub = _substeps(dt, lim.sim_dt)
    h = dt / sub
    ref = np.asarray(ref, dtype=np.float64)
    n, length = ref.shape[:2]
    n_sim = steps * sub
    v_ref = np.asarray(v_ref, dtype=np.float64)
    if v_ref.ndim == 1:
        v_ref = np.repeat(v_ref[:, None], n_sim, axis=1)
    window = math.ceil(60.0 * h) + 3
    kappa_steer = math.tan(lim.max_steer) / lim.wheelbase
    res = {k: np.empty((n, steps)) for k in ("x", "y", "yaw", "v", "a", "alat")}
    for r in range(n):
        pts = ref[r].tolist()
        vr = v_ref[r].tolist()
        x = y = yaw = 0.0
        v = max(float(speed[r]), 0.0)
        a = min(max(float(accel[r]), -lim.a_brake), lim.a_accel)
        kappa0 = float(yaw_rate[r]) / max(v, 0.5) if v > 0.5 else 0.0
        delta = min(max(math.atan(kappa0 * lim.wheelbase), -lim.max_steer), lim.max_steer)
        idx = 0
        for i in range(n_sim):
            best, best_d = idx, math.inf
            for o in range(window):
                j = min(idx + o, length - 1)
                ddx, ddy = pts[j][0] - x, pts[j][1] - y
                d2 = ddx * ddx + ddy * ddy
                if d2 < best_d:
                    best, best_d = j, d2
            idx = best
            ld = min(
                max(lim.lookahead_gain * v + lim.lookahead_min, lim.lookahead_min),
                lim.lookahead_max,
            )
            pos = min(idx + ld, length - 1.0)
            j0 = min(math.floor(pos), length - 2)
            w = pos - j0
            lx = pts[j0][0] * (1 - w) + pts[j0 + 1][0] * w - x
            ly = pts[j0][1] * (1 - w) + pts[j0 + 1][1] * w - y
            c, s = math.cos(yaw), math.sin(yaw)
            fx, fy = c * lx + s * ly, -s * lx + c * ly
            kappa = 2.0 * fy / max(fx * fx + fy * fy, 1e-6)
            a_cmd = min(max(lim.kp * (vr[i] - v), -lim.a_brake), lim.a_accel)
            if vr[i] <= STOP_REF:
                a_cmd = -lim.a_brake
            a = min(max(a_cmd, a - lim.jerk * h), a + lim.jerk * h)
            v_new = max(v + a * h, 0.0)
            if v_new <= 0.0:
                a = (v_new - v) / h
            vv = max(v, v_new, 0.1)
            kmax = min(lim.a_lat / (vv * vv), lim.yaw_rate / vv, kappa_steer)
            kappa = min(max(kappa, -kmax), kmax)
            d_cmd = math.atan(kappa * lim.wheelbase)
            delta = min(max(d_cmd, delta - lim.steer_rate * h), delta + lim.steer_rate * h)
            d_max = math.atan(kmax * lim.wheelbase)
            delta = min(max(delta, -d_max), d_max)
            k_now = math.tan(delta) / lim.wheelbase
            v_mid = 0.5 * (v + v_new)
            yaw_new = yaw + v_mid * k_now * h
            y_mid = 0.5 * (yaw + yaw_new)
            x += v_mid * math.cos(y_mid) * h
            y += v_mid * math.sin(y_mid) * h
            yaw, v = yaw_new, v_new
            if (i + 1) % sub == 0:
                k = (i + 1) // sub - 1
                res["x"][r, k], res["y"][r, k], res["yaw"][r, k] = x, y, yaw
                res["v"][r, k], res["a"][r, k] = v, a
                res["alat"][r, k] = v * v * k_now
    return Rollout(
        traj=np.stack([res["x"], res["y"]], axis=-1),
        yaw=res["yaw"],
        speed=res["v"],
        accel=res["a"],
        lat_accel=res["alat"],
    )
