"""One maneuver label per anchor, from its kinematics (thresholds documented in docs/anchors.md).

Quantities of an anchor ``a`` (``T`` waypoints ``dt`` apart, ego frame at t0, t0 excluded, so
the implicit waypoint 0 is the origin):

- ``start_speed`` = ``||a_1 - 0|| / dt`` and ``end_speed`` = ``||a_T - a_{T-1}|| / dt``;
- ``accel`` = ``(end_speed - start_speed) / ((T - 1) * dt)`` (mean acceleration, m/s²);
- ``displacement`` = ``||a_T||``;
- ``heading_change`` = direction of the last segment ``a_T - a_{T-1}`` (radians, left > 0),
  or of ``a_T`` itself when the last segment is shorter than 5 cm;
- ``lateral`` = ``a_T.y`` (left > 0);
- ``chord`` = direction of ``a_T`` seen from the origin (radians).

Rules, first match wins:

1. ``stop``: ``end_speed < STOP_SPEED`` (0.5 m/s) or ``displacement < STOP_DISPLACEMENT`` (0.5 m);
2. ``turn_left`` / ``turn_right``: ``|heading_change| >= TURN_HEADING`` (20°);
3. ``lane_change_left`` / ``lane_change_right``: ``|lateral| >= LANE_CHANGE_LATERAL`` (1.5 m)
   and ``|heading_change| < LANE_CHANGE_HEADING_RATIO * |chord|`` (1.5): the ego moved
   sideways by about half a lane or more and is straightening out again. A constant-curvature
   arc ends with a heading of about twice its chord angle, so a road curve (below 20°) is not a
   lane change and falls through to the longitudinal rules;
4. ``brake``: ``accel <= -ACCEL_THRESHOLD`` (1.0 m/s²);
5. ``accelerate``: ``accel >= ACCEL_THRESHOLD``;
6. ``keep_lane_cruise`` otherwise.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ACCEL_THRESHOLD",
    "LABELS",
    "LANE_CHANGE_HEADING_RATIO",
    "LANE_CHANGE_LATERAL",
    "STOP_DISPLACEMENT",
    "STOP_SPEED",
    "TURN_HEADING",
    "anchor_kinematics",
    "label_anchor",
    "label_anchors",
]

STOP_SPEED = 0.5  #: m/s; end speed below this: ``stop``
STOP_DISPLACEMENT = 0.5  #: m; total displacement below this: ``stop``
TURN_HEADING = float(np.deg2rad(20.0))  #: rad; heading change at least this: a turn
LANE_CHANGE_LATERAL = 1.5  #: m; end lateral offset at least this (no turn): a lane change
LANE_CHANGE_HEADING_RATIO = 1.5  #: end heading below this times the chord angle: a lane change
ACCEL_THRESHOLD = 1.0  #: m/s²; mean acceleration beyond +-this: ``accelerate`` / ``brake``

#: Every label, in the order of the rules.
LABELS: tuple[str, ...] = (
    "stop",
    "turn_left",
    "turn_right",
    "lane_change_left",
    "lane_change_right",
    "brake",
    "accelerate",
    "keep_lane_cruise",
)


def anchor_kinematics(anchor: np.ndarray, dt: float) -> dict[str, float]:
    """The quantities the rules use (see the module docstring) for one ``(T, 2)`` anchor."""
    a = np.asarray(anchor, dtype=np.float64)
    pts = np.vstack([np.zeros((1, 2)), a])
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    t = len(a)
    start_speed = float(seg_len[0] / dt)
    end_speed = float(seg_len[-1] / dt)
    accel = (end_speed - start_speed) / ((t - 1) * dt) if t > 1 else 0.0
    last = seg[-1] if seg_len[-1] >= 0.05 else a[-1]
    heading = float(np.arctan2(last[1], last[0])) if np.hypot(*last) > 0 else 0.0
    return {
        "start_speed": start_speed,
        "end_speed": end_speed,
        "accel": float(accel),
        "displacement": float(np.hypot(*a[-1])),
        "heading_change": heading,
        "lateral": float(a[-1, 1]),
        "chord": float(np.arctan2(a[-1, 1], a[-1, 0])),
    }


def label_anchor(anchor: np.ndarray, dt: float) -> str:
    """The maneuver label of one ``(T, 2)`` anchor (rules in the module docstring)."""
    k = anchor_kinematics(anchor, dt)
    if k["end_speed"] < STOP_SPEED or k["displacement"] < STOP_DISPLACEMENT:
        return "stop"
    if abs(k["heading_change"]) >= TURN_HEADING:
        return "turn_left" if k["heading_change"] > 0 else "turn_right"
    if (abs(k["lateral"]) >= LANE_CHANGE_LATERAL
            and abs(k["heading_change"]) < LANE_CHANGE_HEADING_RATIO * abs(k["chord"])):
        return "lane_change_left" if k["lateral"] > 0 else "lane_change_right"
    if k["accel"] <= -ACCEL_THRESHOLD:
        return "brake"
    if k["accel"] >= ACCEL_THRESHOLD:
        return "accelerate"
    return "keep_lane_cruise"


def label_anchors(anchors: np.ndarray, dt: float) -> list[str]:
    """Labels of ``(K, T, 2)`` anchors."""
    return [label_anchor(a, dt) for a in np.asarray(anchors)]
