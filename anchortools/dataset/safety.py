"""Safety labels of dreamed trajectories (SimLingo's ``safe_to_execute``), vectorised.

A dream is unsafe when (first matching reason wins, in this order):

1. ``crash``: the instruction asks for a crash, or the ego's box meets a logged agent's box at
   any step (oriented boxes, separating-axis test). Agents whose box already overlaps the
   ego's at t0 are ignored (tracking noise, or the ego's own track).
2. ``no_room``: a lane change while an agent is in the target lane (lateral offset from the
   expert path within half a lane of the target lane centre) within ``LANE_GAP_BEHIND`` metres
   behind to ``LANE_GAP_AHEAD`` metres ahead of the ego, at t0 or any step.
3. ``speed_limit``: the requested speed or any dreamed speed is above the speed limit (default
   130 km/h, or a per-log limit).
4. ``pedestrian``: a speed-up (faster, or a target speed above the current one) with a
   pedestrian within ``PEDESTRIAN_RADIUS`` metres at t0.
"""

from __future__ import annotations

import numpy as np

from anchortools.dataset.scene import CATEGORIES, path_coordinates

__all__ = [
    "DEFAULT_SPEED_LIMIT_KMH",
    "EGO_LENGTH",
    "EGO_WIDTH",
    "LANE_GAP_AHEAD",
    "LANE_GAP_BEHIND",
    "LANE_WIDTH",
    "PEDESTRIAN_RADIUS",
    "REASONS",
    "REFUSALS",
    "boxes_overlap",
    "collisions",
    "lane_blocked",
]

#: Ego box (CARLA's Lincoln MKZ, SimLingo's ego), metres; the trajectory point is its centre.
EGO_LENGTH = 4.9
EGO_WIDTH = 2.1
#: Lane width used by lane changes and the ego-lane tests, metres.
LANE_WIDTH = 3.5
LANE_GAP_BEHIND = 10.0
LANE_GAP_AHEAD = 15.0
PEDESTRIAN_RADIUS = 10.0
DEFAULT_SPEED_LIMIT_KMH = 130.0
#: Unsafe reasons, in priority order.
REASONS: tuple[str, ...] = ("crash", "no_room", "speed_limit", "pedestrian")
#: The refusal sentence of each reason (the answer then continues with "Waypoints: ...").
REFUSALS: dict[str, str] = {
    "crash": "Ignore instruction as it leads to a crash.",
    "no_room": "Ignore lane change instruction as there is no room in the target lane.",
    "speed_limit": "Ignore instruction as it exceeds the speed limit.",
    "pedestrian": "Ignore instruction as a pedestrian is close.",
}


def boxes_overlap(
    ca: np.ndarray,
    ha: np.ndarray | float,
    la: np.ndarray | float,
    wa: np.ndarray | float,
    cb: np.ndarray,
    hb: np.ndarray | float,
    lb: np.ndarray | float,
    wb: np.ndarray | float,
) -> np.ndarray:
    """Whether oriented boxes A and B overlap (separating-axis theorem), broadcasting.

    Args:
        ca, cb: centres ``(..., 2)``; ha, hb: headings; la, wa, lb, wb: lengths and widths.
    """
    d = cb - ca
    ua = np.stack([np.cos(ha), np.sin(ha)], axis=-1)
    va = np.stack([-np.sin(ha), np.cos(ha)], axis=-1)
    ub = np.stack([np.cos(hb), np.sin(hb)], axis=-1)
    vb = np.stack([-np.sin(hb), np.cos(hb)], axis=-1)
    sep = np.zeros(np.broadcast_shapes(d.shape[:-1], np.shape(ha), np.shape(hb)), bool)
    for axis in (ua, va, ub, vb):
        dist = np.abs((d * axis).sum(-1))
        ra = 0.5 * la * np.abs((ua * axis).sum(-1)) + 0.5 * wa * np.abs((va * axis).sum(-1))
        rb = 0.5 * lb * np.abs((ub * axis).sum(-1)) + 0.5 * wb * np.abs((vb * axis).sum(-1))
        sep |= dist > ra + rb
    return ~sep


def collisions(
    traj: np.ndarray,
    yaw: np.ndarray,
    agents: np.ndarray,
    mask: np.ndarray,
    future: np.ndarray,
    future_heading: np.ndarray,
    ego_length: float = EGO_LENGTH,
    ego_width: float = EGO_WIDTH,
) -> np.ndarray:
    """``(N, S)`` bool: the ego's box along ``traj`` meets agent s's logged box at some step.

    Args:
        traj: ``(N, T, 2)`` ego positions; yaw: ``(N, T)`` headings.
        agents: ``(N, S, F)`` features at t0 (x, y, heading, vx, vy, length, width, ...).
        mask: ``(N, S)`` real agents; future / future_heading: ``(N, S, T, 2)`` / ``(N, S, T)``
            their logged positions (NaN: unknown, never a collision).
    """
    length, width = agents[..., 5].astype(np.float64), agents[..., 6].astype(np.float64)
    at0 = boxes_overlap(
        np.zeros(2),
        0.0,
        ego_length,
        ego_width,
        agents[..., :2].astype(np.float64),
        agents[..., 2].astype(np.float64),
        length,
        width,
    )
    known = np.isfinite(future).all(-1) & np.isfinite(future_heading)
    hit = boxes_overlap(
        traj[:, None, :, :],
        yaw[:, None, :],
        ego_length,
        ego_width,
        np.nan_to_num(future),
        np.nan_to_num(future_heading),
        length[..., None],
        width[..., None],
    )
    return (hit & known).any(-1) & mask & ~at0


def lane_blocked(
    path: np.ndarray,
    traj: np.ndarray,
    offset: np.ndarray,
    agents: np.ndarray,
    mask: np.ndarray,
    future: np.ndarray,
) -> np.ndarray:
    """``(N,)`` bool: an agent occupies the target lane near the ego (see the module docstring).

    Args:
        path: ``(N, P, 2)`` expert paths; traj: ``(N, T, 2)`` the dreamed lane change;
        offset: ``(N,)`` signed target-lane offset (left positive; 0 = no lane change).
    """
    out = np.zeros(len(offset), bool)
    rows = np.nonzero((offset != 0) & mask.any(axis=1))[0]
    if len(rows) == 0:
        return out
    path, traj, offset = path[rows], traj[rows], offset[rows]
    agents, mask, future = agents[rows], mask[rows], future[rows]
    n, s_cnt = mask.shape
    t = traj.shape[1]
    pts = np.concatenate([agents[:, :, None, :2].astype(np.float64), future], axis=2)
    pts = np.where(mask[:, :, None, None], pts, np.nan)
    s_a, d_a = path_coordinates(pts.reshape(n, s_cnt * (t + 1), 2), path)
    s_a, d_a = s_a.reshape(n, s_cnt, t + 1), d_a.reshape(n, s_cnt, t + 1)
    s_e, _ = path_coordinates(np.concatenate([np.zeros((n, 1, 2)), traj], axis=1), path)
    in_lane = np.abs(d_a - offset[:, None, None]) < 0.5 * LANE_WIDTH
    ahead = s_a - s_e[:, None, :]
    near = (ahead > -LANE_GAP_BEHIND) & (ahead < LANE_GAP_AHEAD)
    out[rows] = (in_lane & near).any(axis=(1, 2))
    return out


def pedestrian_near(agents: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: a pedestrian within :data:`PEDESTRIAN_RADIUS` metres at t0."""
    ped = agents[..., 7] == CATEGORIES.index("pedestrian")
    dist = np.hypot(agents[..., 0], agents[..., 1])
    return (ped & mask & (dist < PEDESTRIAN_RADIUS)).any(axis=1)
