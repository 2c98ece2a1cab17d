"""Nav inputs from a route the log carries (``/route``, ``/plan`` ...), never from its future.

A route is a world-frame polyline (one ``nav_msgs/Path`` message of the log store's ``routes``
table). For an ego pose ``(x0, y0, yaw0)`` at t0:

* **projection**: the ego is projected onto the nearest point of the polyline, among the
  segments that point the ego's way (``cos(heading - yaw0) > 0``) where there are any, so a
  route that comes back along the same road, or a roundabout's other side, is not picked. This
  gives the ego's progress ``s0`` (arc length along the route), the projected point, the
  route's heading there and the ego's distance from the route (``offset``);
* **target points**: world-fixed route nodes every ``route_spacing_m`` of the route's own arc
  length from its first point (plus its last point), and SimLingo's / TransFuser's
  ``RoutePlanner`` pop rule from ``s0`` (:func:`anchortools.normalize.nav.target_points_at`):
  the target point is the first node beyond ``target_min_m`` (7.5 m) within ``target_max_m``
  (50 m) of route, the next target point the node after it;
* **command**: :func:`anchortools.normalize.nav.classify_command` on the route ahead of the
  projected point, over ``command_distance_m``, in the route's own frame there (origin the
  projected point, x along the route). It is the route's command, whatever lane the ego drives
  in: an ego one lane off its route gets "follow lane", not a lane change back.

Only the route's geometry enters; the driven poses after t0 never do. :func:`route_nav` is the
one-window function (the definition, and what a closed-loop driver calls on a live pose);
:func:`route_nav_batch` is the same for many windows at once (numpy), held to it by
:func:`route_nav_batch_reference`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from anchortools.normalize import nav as _nav
from anchortools.normalize.nav import Route, classify_command, target_points_at
from anchortools.normalize.resample import arc_length, to_ego
from anchortools.normalize.spec import TrajectorySpec

__all__ = [
    "RouteNav",
    "prepare_route",
    "project_onto_route",
    "route_nav",
    "route_nav_batch",
    "route_nav_batch_reference",
]


def prepare_route(x: np.ndarray, y: np.ndarray, spec: TrajectorySpec) -> Route | None:
    """The route polyline (world frame) with its nodes; ``None`` when it has no length.

    Points closer than 1 mm to the previous kept one are dropped (repeated points of a path
    message). The returned :class:`~anchortools.normalize.nav.Route` has ``t_ns`` all zero:
    a log's route is placed by geometry, never by time.
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2:
        return None
    keep = [0]
    for i in range(1, len(x)):
        j = keep[-1]
        if math.hypot(x[i] - x[j], y[i] - y[j]) > 1e-3:
            keep.append(i)
    if len(keep) < 2:
        return None
    rx, ry = x[keep], y[keep]
    s = arc_length(rx, ry)
    node_s = np.arange(0.0, s[-1], spec.route_spacing_m)
    if len(node_s) == 0 or s[-1] - node_s[-1] > 1e-9:
        node_s = np.append(node_s, s[-1])
    node_x, node_y = np.interp(node_s, s, rx), np.interp(node_s, s, ry)
    return Route(np.zeros(len(rx), np.int64), rx, ry, s, node_x, node_y, node_s)


#: Windows per block of the projection (nearby in time, so nearby in space).
_BLOCK = 64
#: Radius (m) of the first, local search around a block of windows.
_LOCAL_M = 25.0


def _project_block(
    ax: np.ndarray, ay: np.ndarray, dx: np.ndarray, dy: np.ndarray, l2: np.ndarray,
    x0: np.ndarray, y0: np.ndarray, yaw0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(k, u, dist, has_aligned)`` of each window's chosen segment among those given."""
    ex, ey = x0[:, None] - ax[None, :], y0[:, None] - ay[None, :]
    u = np.clip((ex * dx + ey * dy) / l2, 0.0, 1.0)
    dist = np.hypot(ex - u * dx, ey - u * dy)
    aligned = (np.cos(yaw0)[:, None] * dx + np.sin(yaw0)[:, None] * dy) > 0
    has = aligned.any(axis=1)
    cost = np.where(has[:, None], np.where(aligned, dist, np.inf), dist)
    k = np.argmin(cost, axis=1)
    r = np.arange(len(k))
    return k, u[r, k], dist[r, k], has


def project_onto_route(
    route: Route, x0: npt.ArrayLike, y0: npt.ArrayLike, yaw0: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(s0, px, py, heading, offset)`` of W egos projected onto the route (see the module).

    Ties go to the first segment of the route. The result is the search over every segment;
    for speed, a block of windows first searches the segments within ``_LOCAL_M`` of its
    bounding box, then exactly those that could still be nearer (segment-to-box distance at
    most the farthest local answer), and all segments only where no aligned segment was near.
    """
    x0, y0, yaw0 = (np.atleast_1d(np.asarray(v, np.float64)) for v in (x0, y0, yaw0))
    ax, ay = route.x[:-1], route.y[:-1]
    dx, dy = np.diff(route.x), np.diff(route.y)
    seg_len = np.diff(route.s)
    l2 = dx * dx + dy * dy
    head = np.arctan2(dy, dx)
    lo_x, hi_x = np.minimum(ax, ax + dx), np.maximum(ax, ax + dx)
    lo_y, hi_y = np.minimum(ay, ay + dy), np.maximum(ay, ay + dy)
    n = len(x0)
    s0, px, py, hd, off = (np.zeros(n) for _ in range(5))
    for i in range(0, n, _BLOCK):
        sl = slice(i, min(i + _BLOCK, n))
        bx, by, byaw = x0[sl], y0[sl], yaw0[sl]
        gap = np.hypot(np.maximum.reduce([lo_x - bx.max(), bx.min() - hi_x, 0 * lo_x]),
                       np.maximum.reduce([lo_y - by.max(), by.min() - hi_y, 0 * lo_y]))
        idx = np.flatnonzero(gap <= _LOCAL_M)
        done = False
        if len(idx):
            k, u, dist, has = _project_block(ax[idx], ay[idx], dx[idx], dy[idx], l2[idx],
                                             bx, by, byaw)
            if has.all():
                # every segment that could be nearer: its box is within the farthest local
                # answer (with a rounding margin: a box's distance can round above the exact
                # distance of a point on it), and the local answers themselves
                near = np.flatnonzero(gap <= dist.max() * (1.0 + 1e-12) + 1e-9)
                idx = np.union1d(near, idx[k])
                done = True
        if not done:
            idx = np.arange(len(ax))
        k, u, dist, _ = _project_block(ax[idx], ay[idx], dx[idx], dy[idx], l2[idx],
                                       bx, by, byaw)
        k = idx[k]
        s0[sl] = route.s[k] + u * seg_len[k]
        px[sl], py[sl] = ax[k] + u * dx[k], ay[k] + u * dy[k]
        hd[sl], off[sl] = head[k], dist
    return s0, px, py, hd, off


@dataclass
class RouteNav:
    """Nav inputs of W windows from a route (ego frame of each window's pose).

    ``target_point_short``: the route ends within ``target_min_m`` (its last point is used);
    ``target_point_next_short``: no node after the target point (the last point is used);
    ``command_short``: less than ``command_distance_m`` of route ahead. ``s0``: the ego's
    progress along the route (m); ``offset``: its distance from the route (m).
    """

    target_point: np.ndarray  # (W, 2)
    target_point_next: np.ndarray  # (W, 2)
    target_point_short: np.ndarray  # (W,) bool
    target_point_next_short: np.ndarray  # (W,) bool
    command: np.ndarray  # (W,) int8
    command_short: np.ndarray  # (W,) bool
    s0: np.ndarray  # (W,)
    offset: np.ndarray  # (W,)


def _empty(n: int) -> RouteNav:
    return RouteNav(np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n, bool), np.zeros(n, bool),
                    np.zeros(n, np.int8), np.zeros(n, bool), np.zeros(n), np.zeros(n))


def route_nav(
    route_xy: np.ndarray | Route,
    ego_pose: tuple[float, float, float],
    spec: TrajectorySpec | None = None,
) -> RouteNav:
    """Target points and command of one ego pose from a route (one window; the definition).

    Args:
        route_xy: the route, ``(n, 2)`` world-frame points in driving order (or a
            :func:`prepare_route` result, to reuse it across calls).
        ego_pose: ``(x, y, yaw)`` of the ego in the same world frame (yaw in radians, CCW
            from +x).
        spec: the trajectory spec (``target_min_m``, ``target_max_m``, ``route_spacing_m``,
            ``command_distance_m`` and the command thresholds); default ``TrajectorySpec()``.

    Returns:
        A :class:`RouteNav` with W = 1 (target points in the ego frame, REP-103).

    Raises:
        ValueError: the route has fewer than two distinct points.
    """
    spec = spec or TrajectorySpec()
    route = route_xy if isinstance(route_xy, Route) else prepare_route(
        np.asarray(route_xy, np.float64)[:, 0], np.asarray(route_xy, np.float64)[:, 1], spec)
    if route is None:
        raise ValueError("a route needs at least two distinct points")
    x0, y0, yaw0 = (float(v) for v in ego_pose)
    s0a, pxa, pya, hda, offa = project_onto_route(route, [x0], [y0], [yaw0])
    s0, px, py, hd = float(s0a[0]), float(pxa[0]), float(pya[0]), float(hda[0])
    out = _empty(1)
    tp, tpn, tp_short, next_short = target_points_at(route, s0, x0, y0, spec)
    tx, ty = to_ego(np.array([tp[0], tpn[0]]), np.array([tp[1], tpn[1]]), x0, y0, yaw0)
    out.target_point[0], out.target_point_next[0] = (tx[0], ty[0]), (tx[1], ty[1])
    out.target_point_short[0], out.target_point_next_short[0] = tp_short, next_short
    # the route ahead of the projected point, in the route's frame there
    need = spec.command_distance_m
    a = int(np.searchsorted(route.s, s0, side="right"))
    b = min(int(np.searchsorted(route.s, s0 + need, side="left")) + 1, len(route.s))
    rx = np.concatenate([[px], route.x[a:b]])
    ry = np.concatenate([[py], route.y[a:b]])
    ex, ey = to_ego(rx, ry, px, py, hd)
    out.command[0], out.command_short[0] = classify_command(ex, ey, spec)
    out.s0[0], out.offset[0] = s0, float(offa[0])
    return out


def route_nav_batch_reference(
    route: Route, x0: np.ndarray, y0: np.ndarray, yaw0: np.ndarray, spec: TrajectorySpec
) -> RouteNav:
    """:func:`route_nav_batch` one window at a time through :func:`route_nav` (for checks)."""
    n = len(x0)
    out = _empty(n)
    for w in range(n):
        one = route_nav(route, (float(x0[w]), float(y0[w]), float(yaw0[w])), spec)
        for k in vars(out):
            getattr(out, k)[w] = getattr(one, k)[0]
    return out


def route_nav_batch(
    route: Route, x0: np.ndarray, y0: np.ndarray, yaw0: np.ndarray, spec: TrajectorySpec
) -> RouteNav:
    """:func:`route_nav` for W ego poses at once (vectorised; matches it to rounding)."""
    x0, y0, yaw0 = (np.asarray(v, np.float64) for v in (x0, y0, yaw0))
    n = len(x0)
    out = _empty(n)
    if n == 0:
        return out
    s0, px, py, hd, off = project_onto_route(route, x0, y0, yaw0)
    tmp = _nav._empty_nav(n, 1)
    sl = slice(0, n)
    _nav._targets_block(route, x0, y0, yaw0, s0, spec, tmp, sl)
    rs, rx, ry = route.s, route.x, route.y
    s_end = float(rs[-1])
    total = np.maximum(s_end - s0, 0.0)

    def along(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = np.minimum(s0[:, None] + q, s_end)
        return np.interp(g, rs, rx), np.interp(g, rs, ry)

    _nav._command_block(along, total, px, py, hd, spec, tmp, sl)
    out.target_point, out.target_point_next = tmp.target_point, tmp.target_point_next
    out.target_point_short = tmp.target_point_short
    out.target_point_next_short = tmp.target_point_next_short
    out.command, out.command_short = tmp.command, tmp.command_short
    out.s0, out.offset = s0, off
    return out
