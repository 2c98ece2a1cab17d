"""Nav inputs like SimLingo's, from the log's own future: the path, target points, a command.

The route is the driven path of the segment (positions after optional smoothing, with poses
closer than ``route_min_step_m`` to the previous kept one skipped). Along it lie world-fixed
**route nodes** every ``route_spacing_m`` of arc length from the segment's first pose, plus the
segment's last point: the stand-in for CARLA's sparse global plan, which we cannot rebuild
without a map. The target points are chosen by SimLingo's / TransFuser's ``RoutePlanner``
rule, run statelessly for each t0:

* ``route[0]`` is the last node at or behind the ego (by arc length);
* scanning on while the cumulative node-to-node distance is at most ``target_max_m``, the
  farthest node within ``target_min_m`` (Euclidean, from the ego) is passed, and with it every
  node before it;
* ``target_point`` is the next node, ``target_point_next`` the one after.

With 10 m nodes the target point lies 7.5-17.5 m ahead and the next one about 10 m further.
Where the route ends first, the last route point is used and counted.

The command reads the route from the ego over ``command_distance_m`` (ego frame; x forward):
``dpsi`` = heading of its last 1 m chord, ``lat`` = its end's lateral offset minus the offset of
a constant-curvature arc of the same length and heading change (so a curving road is not a
lane change). ``|dpsi| >= turn_deg`` gives 1 (left, dpsi > 0) or 2 (right); ``|dpsi| <=
lane_change_max_deg`` and ``lane_change_min_m <= |lat| <= lane_change_max_m`` gives 5 (left,
lat > 0) or 6 (right); anything else 4 (follow lane). Command 3 (straight through a junction)
needs a map to tell a junction from a road, so it is never emitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from anchortools.normalize.resample import arc_length, decimate
from anchortools.normalize.spec import TrajectorySpec

__all__ = [
    "FOLLOW",
    "LANE_CHANGE_LEFT",
    "LANE_CHANGE_RIGHT",
    "LEFT",
    "RIGHT",
    "STRAIGHT",
    "Route",
    "build_route",
    "classify_command",
    "route_ahead",
    "target_points",
]

LEFT, RIGHT, STRAIGHT, FOLLOW, LANE_CHANGE_LEFT, LANE_CHANGE_RIGHT = 1, 2, 3, 4, 5, 6
#: A route shorter than this ahead of the ego gives no reliable heading: command 4.
MIN_COMMAND_ROUTE_M = 5.0
_CHORD_M = 1.0


@dataclass
class Route:
    """The driven route of one segment (world frame) and its nodes."""

    t_ns: np.ndarray
    x: np.ndarray
    y: np.ndarray
    s: np.ndarray  # cumulative arc length
    node_x: np.ndarray
    node_y: np.ndarray
    node_s: np.ndarray

    def position(self, t0_ns: int, x0: float, y0: float) -> tuple[int, float]:
        """``(a, s0)``: the first route point after t0 and the ego's arc length at t0."""
        a = int(np.searchsorted(self.t_ns, t0_ns, side="right"))
        if a == 0:
            return 0, 0.0
        p = a - 1
        s0 = self.s[p] + math.hypot(x0 - self.x[p], y0 - self.y[p])
        if a < len(self.s):
            s0 = min(s0, float(self.s[a]))
        return a, float(s0)


def build_route(t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, spec: TrajectorySpec) -> Route:
    """The route polyline and its nodes for one segment."""
    keep = decimate(x, y, spec.route_min_step_m)
    rx, ry = np.asarray(x, np.float64)[keep], np.asarray(y, np.float64)[keep]
    s = arc_length(rx, ry)
    node_s = np.arange(0.0, s[-1], spec.route_spacing_m)
    if len(node_s) == 0 or s[-1] - node_s[-1] > 1e-9:
        node_s = np.append(node_s, s[-1])
    if len(s) > 1:
        node_x, node_y = np.interp(node_s, s, rx), np.interp(node_s, s, ry)
    else:
        node_x, node_y = np.full(len(node_s), rx[0]), np.full(len(node_s), ry[0])
    return Route(np.asarray(t_ns, np.int64)[keep], rx, ry, s, node_x, node_y, node_s)


def route_ahead(
    route: Route, t0_ns: int, x0: float, y0: float, length: float
) -> tuple[np.ndarray, np.ndarray, bool]:
    """World polyline from the ego at t0 along the route, at least ``length`` long if it can be.

    Returns ``(x, y, complete)``; ``complete`` is false when the segment ends first.
    """
    a, s0 = route.position(t0_ns, x0, y0)
    b = int(np.searchsorted(route.s, s0 + length, side="left")) + 1
    b = min(max(b, a), len(route.s))
    px = np.concatenate([[x0], route.x[a:b]])
    py = np.concatenate([[y0], route.y[a:b]])
    complete = b < len(route.s) or (len(px) > 1 and arc_length(px, py)[-1] >= length)
    return px, py, bool(complete)


def target_points(
    route: Route, t0_ns: int, x0: float, y0: float, spec: TrajectorySpec
) -> tuple[tuple[float, float], tuple[float, float], bool, bool]:
    """World target point and next target point for the ego at ``(x0, y0)`` at t0.

    Returns ``(tp, tp_next, tp_short, next_short)``; ``tp_short``: the route ran out within
    ``target_min_m`` (the last route point is used); ``next_short``: no node after the target
    point (the last route point is used).
    """
    _, s0 = route.position(t0_ns, x0, y0)
    n = len(route.node_s)
    r0 = max(int(np.searchsorted(route.node_s, s0, side="right")) - 1, 0)
    k = math.ceil(spec.target_max_m / spec.route_spacing_m) + 3
    idx = np.arange(r0, min(r0 + k, n))
    nx, ny = route.node_x[idx], route.node_y[idx]
    to_pop = 0
    if len(idx) > 1:
        seg = np.hypot(np.diff(nx), np.diff(ny))
        before = np.concatenate([[0.0], np.cumsum(seg)[:-1]])  # cumulative before node i
        dist = np.hypot(nx[1:] - x0, ny[1:] - y0)
        ok = (before <= spec.target_max_m) & (dist <= spec.target_min_m)
        if ok.any():
            cand = np.where(ok, dist, -np.inf)
            to_pop = int(np.argmax(cand)) + 1
    tp_i = r0 + to_pop + 1
    nxt_i = tp_i + 1
    last = n - 1
    tp = (float(route.node_x[min(tp_i, last)]), float(route.node_y[min(tp_i, last)]))
    nxt = (float(route.node_x[min(nxt_i, last)]), float(route.node_y[min(nxt_i, last)]))
    tp_short = math.hypot(tp[0] - x0, tp[1] - y0) < spec.target_min_m
    return tp, nxt, bool(tp_short), bool(nxt_i > last)


def classify_command(ex: np.ndarray, ey: np.ndarray, spec: TrajectorySpec) -> tuple[int, bool]:
    """Command (1 left, 2 right, 4 follow lane, 5/6 lane change left/right) from a route.

    ``ex, ey`` are the route ahead in the ego frame, starting at the origin. Returns
    ``(command, short)``; ``short``: the route is shorter than ``command_distance_m``.
    """
    s = arc_length(ex, ey)
    total = float(s[-1]) if len(s) else 0.0
    length = min(total, spec.command_distance_m)
    short = total < spec.command_distance_m - 1e-9
    if length < MIN_COMMAND_ROUTE_M:
        return FOLLOW, short
    keep = np.concatenate([[True], np.diff(s) > 0])
    s, ex, ey = s[keep], ex[keep], ey[keep]
    m = math.ceil(length / _CHORD_M) + 1
    q = np.linspace(0.0, length, m)
    qx, qy = np.interp(q, s, ex), np.interp(q, s, ey)
    heading = np.unwrap(np.arctan2(np.diff(qy), np.diff(qx)))
    dpsi = float(heading[-1])
    chord = length / (m - 1)
    kappa = dpsi / (length - chord / 2)  # the last chord's heading is the arc's at its middle
    y_arc = (1 - math.cos(kappa * length)) / kappa if abs(kappa) > 1e-12 else 0.0
    lat = float(qy[-1]) - y_arc
    if abs(dpsi) >= math.radians(spec.turn_deg):
        return (LEFT if dpsi > 0 else RIGHT), short
    if (
        abs(dpsi) <= math.radians(spec.lane_change_max_deg)
        and spec.lane_change_min_m <= abs(lat) <= spec.lane_change_max_m
    ):
        return (LANE_CHANGE_LEFT if lat > 0 else LANE_CHANGE_RIGHT), short
    return FOLLOW, short
