"""Collision of a planned ego trajectory with logged agents (oriented boxes, separating axes).

Agents are given at t0 in the ego frame (``x, y, heading, vx, vy, length, width, ...``) and
moved at constant velocity over the horizon; the ego is a 4.5 x 2.0 m box centred on each
waypoint, heading along the trajectory. A step where the ground-truth trajectory also collides is
excluded (as nuScenes open-loop protocols do), so a logged near-contact is not blamed on the plan.
"""

from __future__ import annotations

import numpy as np

from anchortools.evaluate.comfort import kinematics
from anchortools.geometry import to_world

__all__ = ["EGO_LENGTH", "EGO_WIDTH", "box_corners", "boxes_overlap", "collisions"]

EGO_LENGTH = 4.5
EGO_WIDTH = 2.0


def box_corners(cx, cy, heading, length, width) -> np.ndarray:
    """Corners ``(..., 4, 2)`` of oriented boxes (arrays broadcast together)."""
    cx, cy, h, ln, wd = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in
                                              (cx, cy, heading, length, width)))
    sx = np.array([0.5, 0.5, -0.5, -0.5])
    sy = np.array([0.5, -0.5, -0.5, 0.5])
    lx = ln[..., None] * sx
    ly = wd[..., None] * sy
    return np.stack(to_world(lx, ly, cx[..., None], cy[..., None], h[..., None]), -1)


def boxes_overlap(a: np.ndarray, ha: np.ndarray, b: np.ndarray, hb: np.ndarray) -> np.ndarray:
    """Whether boxes with corners ``a``, ``b`` (..., 4, 2) and headings ``ha``, ``hb`` overlap."""
    ha, hb = np.asarray(ha, np.float64), np.asarray(hb, np.float64)
    axes = np.stack(
        [np.stack([np.cos(h), np.sin(h)], -1) for h in (ha, ha + np.pi / 2, hb, hb + np.pi / 2)],
        -2,
    )  # (..., 4, 2)
    pa_ = np.einsum("...cd,...ad->...ac", a, axes)  # (..., axes, corners)
    pb_ = np.einsum("...cd,...ad->...ac", b, axes)
    sep = (pa_.max(-1) < pb_.min(-1)) | (pb_.max(-1) < pa_.min(-1))
    return ~np.any(sep, axis=-1)


def _step_hits(traj: np.ndarray, agents: np.ndarray, mask: np.ndarray, dt: float) -> np.ndarray:
    """``(N, T)`` bool: the ego box at step k overlaps any real agent's box at ``k dt``."""
    t = traj.shape[1]
    heading = kinematics(traj, dt)["heading"]  # (N, T)
    times = (np.arange(t) + 1) * dt
    ax = agents[..., 0][:, :, None] + agents[..., 3][:, :, None] * times  # (N, A, T)
    ay = agents[..., 1][:, :, None] + agents[..., 4][:, :, None] * times
    ah = np.broadcast_to(agents[..., 2][:, :, None], ax.shape)
    alen = np.broadcast_to(agents[..., 5][:, :, None], ax.shape)
    awid = np.broadcast_to(agents[..., 6][:, :, None], ax.shape)
    agent_c = box_corners(ax, ay, ah, alen, awid)  # (N, A, T, 4, 2)
    ex = np.broadcast_to(traj[:, None, :, 0], ax.shape)
    ey = np.broadcast_to(traj[:, None, :, 1], ax.shape)
    eh = np.broadcast_to(heading[:, None, :], ax.shape)
    ego_c = box_corners(ex, ey, eh, EGO_LENGTH, EGO_WIDTH)
    hit = boxes_overlap(ego_c, eh, agent_c, ah) & mask[:, :, None]
    return hit.any(axis=1)


def collisions(
    pred: np.ndarray, gt: np.ndarray, agents: np.ndarray, mask: np.ndarray, dt: float
) -> dict[str, np.ndarray]:
    """Per sample: ``has_agents (N,)``, ``collides (N,)`` (some step where the plan hits an
    agent and the ground truth does not) and ``gt_collides (N,)`` (the ground truth hits one)."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    agents = np.asarray(agents, np.float64)
    mask = np.asarray(mask, bool)
    if agents.shape[1] == 0:
        z = np.zeros(len(pred), bool)
        return {"has_agents": z, "collides": z, "gt_collides": z}
    hp = _step_hits(pred, agents, mask, dt)
    hg = _step_hits(gt, agents, mask, dt)
    return {
        "has_agents": mask.any(axis=1),
        "collides": (hp & ~hg).any(axis=1),
        "gt_collides": hg.any(axis=1),
    }
