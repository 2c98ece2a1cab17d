"""Recovery rows: SimLingo's shift augmentation for a planner whose scene is in the ego frame.

An expert log only shows the car on its path, so a planner trained on it never sees what to do
once it is off that path: its target points sit straight ahead in every training row, it learns
to ignore them, and in closed loop a few centimetres of error per plan add up until the car
leaves the road. SimLingo (and TransFuser before it) shift and rotate the camera during training
and transform the labels with it; this module does the same to a row whose inputs are
ego-frame geometry (target points, agents, history) instead of pixels.

A shift puts the ego ``d`` metres to the left of where the expert was (along the left normal of
the expert's path at ``t0``) and turns it by ``psi`` radians. Everything the world holds is moved
into that new ego frame by one rigid transform ``x' = R(-psi) (x - delta)``: the target points,
the agents (position, heading, velocity) and the expert's future path. The label is a recovery:
the expert's path plus a lateral offset ``e(t)`` along the path's left normal that starts at
``e(0) = d`` with the slope the new heading gives (``e'(0) = v tan(psi)``), so the label leaves
the ego along its own heading, and is back on the expert's path with zero slope at
``recover_s`` (a cubic Hermite blend). Each label therefore starts at the origin heading along
+x, as a real plan from that pose would. The ego's own history is rotated by ``-psi`` and not
translated: the ego is taken to have driven parallel to the expert, ``d`` metres aside.

Frames and units: REP-103 ego frame (x forward, y left), metres, radians, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anchortools.dataset.scene import AGENT_FEATURES
from anchortools.defaults import (
    DEFAULT_SHIFT_FRACTION,
    DEFAULT_SHIFT_MAX_DEG,
    DEFAULT_SHIFT_MAX_M,
)
from anchortools.geometry import to_ego

__all__ = [
    "ShiftConfig",
    "draw_shifts",
    "recovery_offsets",
    "shift_agents",
    "shift_origin",
    "shift_window",
]

_X, _Y, _H, _VX, _VY = (AGENT_FEATURES.index(k) for k in ("x", "y", "heading", "vx", "vy"))


@dataclass(frozen=True)
class ShiftConfig:
    """How recovery rows are drawn (``make-dataset --augment shift``).

    Attributes:
        fraction: share of a training log's moving samples that get one extra shifted row.
        max_lateral_m: the lateral shift ``d`` is uniform in ``[-max, max]`` metres.
        max_yaw_deg: the rotation ``psi`` is uniform in ``[-max, max]`` degrees.
        recover_s: seconds until the label is back on the expert's path (None: the horizon).
        min_speed: samples slower than this (m/s) are never shifted: a car that stands still
            cannot move sideways.
    """

    fraction: float = DEFAULT_SHIFT_FRACTION
    max_lateral_m: float = DEFAULT_SHIFT_MAX_M
    max_yaw_deg: float = DEFAULT_SHIFT_MAX_DEG
    recover_s: float | None = None
    min_speed: float = 2.0

    def __post_init__(self) -> None:
        checks = (
            (0.0 <= self.fraction <= 1.0, f"fraction must be in [0, 1], got {self.fraction}"),
            (self.max_lateral_m >= 0.0, f"max_lateral_m must be >= 0, got {self.max_lateral_m}"),
            (0.0 <= self.max_yaw_deg < 45.0, f"max_yaw_deg must be in [0, 45), got "
                                             f"{self.max_yaw_deg}"),
            (self.recover_s is None or self.recover_s > 0.0,
             f"recover_s must be > 0, got {self.recover_s}"),
            (self.min_speed >= 0.0, f"min_speed must be >= 0, got {self.min_speed}"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)


def draw_shifts(
    u_pick: np.ndarray, u_lat: np.ndarray, u_yaw: np.ndarray, speed: np.ndarray,
    cfg: ShiftConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(picked (N,) bool, d (N,) m, psi (N,) rad)`` from three uniform draws per sample."""
    picked = (np.asarray(u_pick) < cfg.fraction) & (np.asarray(speed) >= cfg.min_speed)
    d = (2.0 * np.asarray(u_lat) - 1.0) * cfg.max_lateral_m
    psi = np.radians((2.0 * np.asarray(u_yaw) - 1.0) * cfg.max_yaw_deg)
    return picked, d, psi


def _into(pts: np.ndarray, origin: np.ndarray | float, psi: np.ndarray) -> np.ndarray:
    """``(N, ..., 2)`` points into the frame at ``origin`` ``(N, 2)`` turned by ``psi`` ``(N,)``
    (:func:`anchortools.geometry.to_ego`; ``origin = 0`` rotates a vector)."""
    o = np.broadcast_to(np.asarray(origin, np.float64), (len(psi), 2))
    x, y = to_ego(pts[..., 0], pts[..., 1], o[:, 0], o[:, 1], psi)
    return np.stack([x, y], -1)


def _normals(future: np.ndarray) -> np.ndarray:
    """``(N, T + 1, 2)`` unit left normals of the path ``origin, future[0], ...`` at each point
    (central differences; where the path does not move, the previous normal, then +y)."""
    n, t, _ = future.shape
    pts = np.concatenate([np.zeros((n, 1, 2)), future], 1)
    tan = np.gradient(pts, axis=1) if t >= 1 else np.zeros_like(pts)
    norm = np.hypot(tan[..., 0], tan[..., 1])
    out = np.stack([-tan[..., 1], tan[..., 0]], -1) / np.where(norm > 1e-6, norm, 1.0)[..., None]
    ok = norm > 1e-6
    prev = np.tile(np.array([0.0, 1.0]), (n, 1))
    for k in range(t + 1):  # carry the last good normal forward (T is small)
        prev = np.where(ok[:, k, None], out[:, k], prev)
        out[:, k] = prev
    return out


def shift_origin(future: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``(N, 2)`` the shifted ego's origin in the old ego frame: ``d`` metres along the left
    normal of the expert's path at t0."""
    return _normals(np.asarray(future, np.float64))[:, 0] * np.asarray(d, np.float64)[:, None]


def recovery_offsets(d: np.ndarray, psi: np.ndarray, speed: np.ndarray, times: np.ndarray,
                     recover_s: float) -> np.ndarray:
    """``(N, T)`` lateral offsets ``e(t)``: the cubic Hermite with ``e(0) = d``,
    ``e'(0) = speed tan(psi)``, ``e(recover_s) = e'(recover_s) = 0``, and 0 after it."""
    tau = float(recover_s)
    s = np.clip(np.asarray(times, np.float64) / tau, 0.0, 1.0)[None, :]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    slope = (np.asarray(speed, np.float64) * np.tan(np.asarray(psi, np.float64)))[:, None]
    return np.asarray(d, np.float64)[:, None] * h00 + tau * slope * h10


def shift_window(
    future: np.ndarray,
    history: np.ndarray,
    target_point: np.ndarray,
    target_point_next: np.ndarray,
    path: np.ndarray,
    d: np.ndarray,
    psi: np.ndarray,
    speed: np.ndarray,
    dt: float,
    recover_s: float | None = None,
) -> dict[str, np.ndarray]:
    """Shift N windows (REP-103 ego frame at t0).

    Args:
        future: ``(N, T, 2)`` the expert's future at ``dt, 2 dt, ...``.
        history: ``(N, H, 2)`` past ego positions.
        target_point, target_point_next: ``(N, 2)``.
        path: ``(N, P, 2)`` the expert's future path.
        d: ``(N,)`` lateral shift, metres (left positive).
        psi: ``(N,)`` rotation, radians (counter-clockwise positive).
        speed: ``(N,)`` ego speed at t0 (m/s).
        dt: waypoint spacing (s).
        recover_s: seconds to be back on the path (None: the horizon ``T dt``).

    Returns:
        ``future`` (the recovery label), ``history``, ``target_point``, ``target_point_next``,
        ``path``, and ``delta`` ``(N, 2)``: the new ego origin in the old frame.
    """
    future = np.asarray(future, np.float64)
    t = future.shape[1]
    d = np.asarray(d, np.float64)
    psi = np.asarray(psi, np.float64)
    normals = _normals(future)
    delta = shift_origin(future, d)
    times = np.arange(1, t + 1) * float(dt)
    tau = float(recover_s) if recover_s is not None else t * float(dt)
    e = recovery_offsets(d, psi, speed, times, tau)
    label = future + normals[:, 1:] * e[..., None]

    def world(p: np.ndarray) -> np.ndarray:
        return _into(np.asarray(p, np.float64), delta, psi)

    return {
        "future": world(label),
        "history": _into(np.asarray(history, np.float64), 0.0, psi),
        "target_point": world(target_point[:, None])[:, 0],
        "target_point_next": world(target_point_next[:, None])[:, 0],
        "path": world(path),
        "delta": delta,
    }


def shift_agents(agents: np.ndarray, mask: np.ndarray, delta: np.ndarray,
                 psi: np.ndarray) -> np.ndarray:
    """``(N, S, F)`` agent features (:data:`AGENT_FEATURES`) in the shifted ego frame: positions
    moved and rotated, headings turned by ``-psi``, velocities rotated; padding left at zero."""
    out = np.array(agents, dtype=np.float64, copy=True)
    n = out.shape[0]
    psi = np.asarray(psi, np.float64)
    pos = _into(out[..., [_X, _Y]], np.asarray(delta, np.float64), psi)
    vel = _into(out[..., [_VX, _VY]], 0.0, psi)
    head = out[..., _H] - psi[:, None]
    head = (head + np.pi) % (2 * np.pi) - np.pi
    out[..., _X], out[..., _Y] = pos[..., 0], pos[..., 1]
    out[..., _VX], out[..., _VY] = vel[..., 0], vel[..., 1]
    out[..., _H] = head
    m = np.asarray(mask, bool).reshape(n, -1)
    out[~m] = 0.0
    return out.astype(np.asarray(agents).dtype)
