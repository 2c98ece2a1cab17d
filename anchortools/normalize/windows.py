"""Cut one segment into windows: the t0 grid, the drop reasons, the ego-frame kinematics.

The t0 grid is ``t_first + k * stride`` inside each gap-free segment (anchored at the segment's
first pose, so shifting a log's clock changes no sample). A window needs poses from
``t0 - max(H, 1) dt`` to ``t0 + T dt`` inside its segment; one that would need more is dropped,
never extrapolated, with the first reason that applies:

``too_short_segment``  the segment is shorter than one window;
``before_log_start``   the history would start before the log's first pose;
``past_log_end``       the future would end after the log's last pose;
``gap``                the window would reach across a gap into another segment;
``implausible_speed``  a step of the resampled window is faster than ``max_speed``;
``implausible_accel``  an acceleration of the resampled window exceeds ``max_accel``;
``stationary``         (only with ``drop_stationary``) no point leaves ``stationary_m`` of t0;
``path_short``         (only with ``path_short="drop"``) the segment ends before the path does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anchortools.normalize.resample import to_ego
from anchortools.normalize.spec import TrajectorySpec

__all__ = ["REASONS", "WindowStates", "candidate_grid", "window_states"]

#: Drop reasons, in the order they are tested (a window is counted under the first).
REASONS: tuple[str, ...] = (
    "too_short_segment",
    "before_log_start",
    "past_log_end",
    "gap",
    "implausible_speed",
    "implausible_accel",
    "stationary",
    "path_short",
)
KEPT = -1


def candidate_grid(
    t_ns: np.ndarray, spec: TrajectorySpec, *, first: bool, last: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Every t0 of the stride grid of one segment and its drop reason (``KEPT`` = -1 if none).

    Args:
        t_ns: the segment's sorted pose times.
        spec: the trajectory spec.
        first, last: whether this is the log's first / last segment (a window that runs off
            the log's ends is ``before_log_start`` / ``past_log_end``; one that runs off an inner
            segment end would straddle a gap).

    Returns:
        ``(t0_ns, reason)``: absolute t0 times (int64) and reason indices into :data:`REASONS`.
    """
    t_ns = np.asarray(t_ns, np.int64)
    duration = int(t_ns[-1] - t_ns[0])
    rel = np.arange(duration // spec.stride_ns + 1, dtype=np.int64) * spec.stride_ns
    before = spec.deriv_history * spec.dt_ns
    after = spec.steps * spec.dt_ns
    reason = np.full(len(rel), KEPT, np.int8)
    if duration < before + after:
        reason[:] = REASONS.index("too_short_segment")
        return t_ns[0] + rel, reason
    fut_bad = rel + after > duration
    reason[fut_bad] = REASONS.index("past_log_end" if last else "gap")
    hist_bad = rel < before
    reason[hist_bad] = REASONS.index("before_log_start" if first else "gap")
    return t_ns[0] + rel, reason


@dataclass
class WindowStates:
    """Resampled windows of one segment (W windows; world pose at t0 and ego-frame points)."""

    x0: np.ndarray
    y0: np.ndarray
    yaw0: np.ndarray
    history: np.ndarray  # (W, H, 2), oldest first
    future: np.ndarray  # (W, T, 2)
    speed: np.ndarray
    speed_from_log: np.ndarray  # bool
    accel: np.ndarray
    yaw_rate: np.ndarray
    max_step_speed: np.ndarray
    max_accel: np.ndarray
    max_displacement: np.ndarray


def window_states(
    t_ns: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw_unwrapped: np.ndarray,
    speed: np.ndarray,
    t0_ns: np.ndarray,
    spec: TrajectorySpec,
) -> WindowStates:
    """Resample a segment at ``t0 + j dt`` (j = -max(H,1) ... T) and derive the t0 state.

    Positions and the unwrapped yaw are linear in time between poses. At t0:

    * ``speed``: the log's speed column interpolated at t0 where both neighbouring poses have
      one, else the central difference ``|p(dt) - p(-dt)| / (2 dt)`` of the resampled grid;
    * ``accel``: ``(|p(dt) - p(0)| - |p(0) - p(-dt)|) / dt^2``, the central difference of the
      speed (exact for constant acceleration along a line);
    * ``yaw_rate``: ``(yaw(dt) - yaw(-dt)) / (2 dt)``.

    For the plausibility filters the whole window is checked: the largest step speed
    ``|p_{j+1} - p_j| / dt`` and the largest acceleration ``|p_{j+1} - 2 p_j + p_{j-1}| / dt^2``.
    """
    t0_ns = np.asarray(t0_ns, np.int64)
    h, n_f = spec.deriv_history, spec.steps
    base = int(t_ns[0])
    tq_ns = t0_ns[:, None] - base + np.arange(-h, n_f + 1, dtype=np.int64)[None, :] * spec.dt_ns
    ts = (np.asarray(t_ns, np.int64) - base) / 1e9
    tq = tq_ns / 1e9
    px = np.interp(tq, ts, x)
    py = np.interp(tq, ts, y)
    pyaw = np.interp(tq, ts, yaw_unwrapped)
    x0, y0, yaw0 = px[:, h], py[:, h], pyaw[:, h]
    ex, ey = to_ego(px, py, x0, y0, yaw0)
    pts = np.stack([ex, ey], axis=-1)  # (W, h + 1 + T, 2)
    dt = spec.dt

    step = np.linalg.norm(np.diff(pts, axis=1), axis=-1) / dt  # (W, h + T)
    v_back, v_fwd = step[:, h - 1], step[:, h]
    speed_pos = np.linalg.norm(pts[:, h + 1] - pts[:, h - 1], axis=-1) / (2 * dt)
    log_speed = np.interp((t0_ns - base) / 1e9, ts, np.asarray(speed, np.float64))
    from_log = np.isfinite(log_speed)
    v = np.where(from_log, log_speed, speed_pos)
    accel = (v_fwd - v_back) / dt
    yaw_rate = (pyaw[:, h + 1] - pyaw[:, h - 1]) / (2 * dt)
    acc_vec = np.linalg.norm(pts[:, 2:] - 2 * pts[:, 1:-1] + pts[:, :-2], axis=-1) / dt**2
    max_step = np.maximum(step.max(axis=1), np.where(from_log, np.abs(log_speed), 0.0))

    hist = pts[:, h - spec.history_steps : h]
    fut = pts[:, h + 1 :]
    disp = np.linalg.norm(np.concatenate([hist, fut], axis=1), axis=-1).max(axis=1)
    return WindowStates(
        x0=x0,
        y0=y0,
        yaw0=yaw0,
        history=hist,
        future=fut,
        speed=v,
        speed_from_log=from_log,
        accel=accel,
        yaw_rate=yaw_rate,
        max_step_speed=max_step,
        max_accel=acc_vec.max(axis=1),
        max_displacement=disp,
    )
