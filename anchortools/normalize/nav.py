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

:func:`segment_nav` computes all of this for every window of a segment at once (numpy, through
the route's global arc length); :func:`segment_nav_reference` runs the per-window functions
above one window at a time and is the definition the tests hold it to (see
docs/benchmarks/normalize.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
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
    "SegmentNav",
    "build_route",
    "classify_command",
    "decimate_fast",
    "route_ahead",
    "segment_nav",
    "segment_nav_reference",
    "target_points",
    "target_points_at",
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


def decimate_fast(x: np.ndarray, y: np.ndarray, min_step: float) -> np.ndarray:
    """:func:`anchortools.normalize.resample.decimate`'s kept indices, in bulk where moving.

    A pose one step of at least ``min_step`` after a kept pose is kept, so every run of such
    steps is taken whole; only where the steps are shorter (stops, creeping) are poses
    scanned one by one against the last kept pose, with the same arithmetic.
    """
    n = len(x)
    if n == 0 or min_step <= 0:
        return decimate(x, y, min_step)
    xa, ya = np.asarray(x, np.float64), np.asarray(y, np.float64)
    dx, dy = np.diff(xa), np.diff(ya)
    m2 = min_step * min_step
    short = (np.flatnonzero(dx * dx + dy * dy < m2) + 1).tolist()  # a short step into pose i
    if not short:
        return np.arange(n, dtype=np.int64)
    xs, ys = xa.tolist(), ya.tolist()
    runs: list[np.ndarray] = []
    cur, k = 0, 0  # the last kept pose; the next short step to look at
    while True:
        while k < len(short) and short[k] <= cur:
            k += 1
        end = short[k] if k < len(short) else n  # poses cur .. end-1 are all kept
        runs.append(np.arange(cur, end, dtype=np.int64))
        if end >= n:
            break
        lx, ly = xs[end - 1], ys[end - 1]
        nxt = -1
        for i in range(end + 1, n):
            ex, ey = xs[i] - lx, ys[i] - ly
            if ex * ex + ey * ey >= m2:
                nxt = i
                break
        if nxt < 0:
            break
        cur = nxt
    keep = np.concatenate(runs)
    last = int(keep[-1])
    if last != n - 1 and (xs[-1], ys[-1]) != (xs[last], ys[last]):
        keep = np.append(keep, n - 1)  # the polyline ends where the vehicle ended
    return keep


def build_route(t_ns: np.ndarray, x: np.ndarray, y: np.ndarray, spec: TrajectorySpec) -> Route:
    """The route polyline and its nodes for one segment."""
    keep = decimate_fast(x, y, spec.route_min_step_m)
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
    return target_points_at(route, s0, x0, y0, spec)


def target_points_at(
    route: Route, s0: float, x0: float, y0: float, spec: TrajectorySpec
) -> tuple[tuple[float, float], tuple[float, float], bool, bool]:
    """:func:`target_points` for an ego at arc length ``s0`` of the route (however found)."""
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


@dataclass
class SegmentNav:
    """Nav inputs of W windows of one segment (ego frame of each window's t0 pose).

    ``path_padded``: the path is shorter than ``(P - 1) * spacing`` because the segment ends
    (the last point repeats); the caller counts it or drops the window (``path_short``).
    """

    path: np.ndarray  # (W, P, 2)
    path_length: np.ndarray  # (W,)
    path_padded: np.ndarray  # (W,) bool
    target_point: np.ndarray  # (W, 2)
    target_point_next: np.ndarray  # (W, 2)
    target_point_short: np.ndarray  # (W,) bool
    target_point_next_short: np.ndarray  # (W,) bool
    command: np.ndarray  # (W,) int8
    command_short: np.ndarray  # (W,) bool


def _route_need(spec: TrajectorySpec) -> float:
    """Route length ahead that the path and the command read."""
    return max((spec.path_points - 1) * spec.path_spacing_m, spec.command_distance_m)


def segment_nav_reference(
    route: Route,
    t0_ns: np.ndarray,
    x0: np.ndarray,
    y0: np.ndarray,
    yaw0: np.ndarray,
    spec: TrajectorySpec,
) -> SegmentNav:
    """:func:`segment_nav` one window at a time (the per-window definition; slow, for checks).

    Runs :func:`route_ahead`, :func:`resample_polyline`, :func:`target_points` and
    :func:`classify_command` on each window in turn.
    """
    from anchortools.normalize.resample import resample_polyline, to_ego

    n, p = len(t0_ns), spec.path_points
    need = _route_need(spec)
    path_len = (p - 1) * spec.path_spacing_m
    out = _empty_nav(n, p)
    for w in range(n):
        t0w, xw, yw, yaww = int(t0_ns[w]), float(x0[w]), float(y0[w]), float(yaw0[w])
        rx, ry, complete = route_ahead(route, t0w, xw, yw, need)
        px, py, length = resample_polyline(rx, ry, spec.path_spacing_m, p)
        tp, tpn, tp_short, next_short = target_points(route, t0w, xw, yw, spec)
        ex, ey = to_ego(rx, ry, xw, yw, yaww)
        cmd, cmd_short = classify_command(ex, ey, spec)
        pex, pey = to_ego(px, py, xw, yw, yaww)
        tx, ty = to_ego(np.array([tp[0], tpn[0]]), np.array([tp[1], tpn[1]]), xw, yw, yaww)
        out.path[w, :, 0], out.path[w, :, 1] = pex, pey
        out.path_length[w] = length
        out.path_padded[w] = length < path_len - 1e-9 and not complete
        out.target_point[w], out.target_point_next[w] = (tx[0], ty[0]), (tx[1], ty[1])
        out.target_point_short[w], out.target_point_next_short[w] = tp_short, next_short
        out.command[w], out.command_short[w] = cmd, cmd_short
    return out


def _empty_nav(n: int, p: int) -> SegmentNav:
    return SegmentNav(
        path=np.zeros((n, p, 2)),
        path_length=np.zeros(n),
        path_padded=np.zeros(n, bool),
        target_point=np.zeros((n, 2)),
        target_point_next=np.zeros((n, 2)),
        target_point_short=np.zeros(n, bool),
        target_point_next_short=np.zeros(n, bool),
        command=np.zeros(n, np.int8),
        command_short=np.zeros(n, bool),
    )


#: Windows handled per vectorised block (bounds the (W, 41)-sized temporaries).
_BLOCK = 8192


def segment_nav(
    route: Route,
    t0_ns: np.ndarray,
    x0: np.ndarray,
    y0: np.ndarray,
    yaw0: np.ndarray,
    spec: TrajectorySpec,
) -> SegmentNav:
    """Path, target points and command of W windows of one segment, vectorised over windows.

    The same rules as :func:`route_ahead` + :func:`resample_polyline` (path),
    :func:`target_points` and :func:`classify_command`, evaluated for all windows at once: each
    window's polyline (the ego, then the route points after t0) is read through the route's
    global arc length, with a per-window offset for the ego-to-first-point step. The pop rule
    is stateless per t0, so no window depends on another. Matches
    :func:`segment_nav_reference` to rounding (~1e-11 m on hour-long routes).
    """
    t0_ns = np.asarray(t0_ns, np.int64)
    n = len(t0_ns)
    out = _empty_nav(n, spec.path_points)
    for i in range(0, n, _BLOCK):
        sl = slice(i, min(i + _BLOCK, n))
        _nav_block(route, t0_ns[sl], x0[sl], y0[sl], yaw0[sl], spec, out, sl)
    return out


def _nav_block(
    route: Route,
    t0_ns: np.ndarray,
    x0: np.ndarray,
    y0: np.ndarray,
    yaw0: np.ndarray,
    spec: TrajectorySpec,
    out: SegmentNav,
    sl: slice,
) -> None:
    from anchortools.normalize.resample import to_ego

    x0, y0, yaw0 = (np.asarray(v, np.float64) for v in (x0, y0, yaw0))
    rs, rx, ry = route.s, route.x, route.y
    n_r = len(rs)
    need = _route_need(spec)
    # The ego's position on the route (Route.position for every window).
    a = np.searchsorted(route.t_ns, t0_ns, side="right")
    p = np.maximum(a - 1, 0)
    s0 = rs[p] + np.hypot(x0 - rx[p], y0 - ry[p])
    ac = np.minimum(a, n_r - 1)
    s0 = np.where(a < n_r, np.minimum(s0, rs[ac]), s0)
    s0 = np.where(a == 0, 0.0, s0)
    # The polyline ahead: the ego, then route points a .. b-1 (route_ahead).
    b = np.searchsorted(rs, s0 + need, side="left") + 1
    b = np.minimum(np.maximum(b, a), n_r)
    has = b > a
    hi = np.maximum(b - 1, ac)  # last route point of the polyline
    d0 = np.where(has, np.hypot(rx[ac] - x0, ry[ac] - y0), 0.0)
    total = np.where(has, d0 + (rs[hi] - rs[ac]), 0.0)
    complete = (b < n_r) | (has & (total >= need))

    def along(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points at local arc lengths ``q`` (W, Q) of each window's polyline."""
        # Beyond the ego's first step the polyline is the route itself: interpolate on the
        # route's global arc length, clamped to the window's last route point.
        g = np.minimum(rs[ac][:, None] + (q - d0[:, None]), rs[hi][:, None])
        wx, wy = np.interp(g, rs, rx), np.interp(g, rs, ry)
        # The first step, from the ego to route point a.
        first = q <= d0[:, None]
        inv = np.where(d0 > 0, d0, 1.0)
        ex = ((rx[ac] - x0) / inv)[:, None] * q + x0[:, None]  # np.interp's slope * (q - 0) + x0
        ey = ((ry[ac] - y0) / inv)[:, None] * q + y0[:, None]
        wx, wy = np.where(first, ex, wx), np.where(first, ey, wy)
        ego = ~(has & (total > 0))[:, None]  # no route ahead: the ego repeats
        return np.where(ego, x0[:, None], wx), np.where(ego, y0[:, None], wy)

    # Path (resample_polyline): P points at 0, spacing, ... along the polyline.
    q_path = np.arange(spec.path_points, dtype=np.float64) * spec.path_spacing_m
    px, py = along(np.broadcast_to(q_path, (len(a), spec.path_points)))
    pex, pey = to_ego(px, py, x0, y0, yaw0)
    out.path[sl, :, 0], out.path[sl, :, 1] = pex, pey
    length = np.where(has & (total > 0), total, 0.0)
    out.path_length[sl] = length
    path_len = (spec.path_points - 1) * spec.path_spacing_m
    out.path_padded[sl] = (length < path_len - 1e-9) & ~complete
    _targets_block(route, x0, y0, yaw0, s0, spec, out, sl)
    _command_block(along, total, x0, y0, yaw0, spec, out, sl)


def _targets_block(
    route: Route,
    x0: np.ndarray,
    y0: np.ndarray,
    yaw0: np.ndarray,
    s0: np.ndarray,
    spec: TrajectorySpec,
    out: SegmentNav,
    sl: slice,
) -> None:
    """:func:`target_points` for a block of windows: a (W, k) scan of the next route nodes."""
    from anchortools.normalize.resample import to_ego

    n = len(route.node_s)
    last = n - 1
    r0 = np.maximum(np.searchsorted(route.node_s, s0, side="right") - 1, 0)
    k = math.ceil(spec.target_max_m / spec.route_spacing_m) + 3
    idx = r0[:, None] + np.arange(k)[None, :]
    valid = idx < n
    idc = np.minimum(idx, last)
    nx, ny = route.node_x[idc], route.node_y[idc]
    seg = np.hypot(np.diff(nx, axis=1), np.diff(ny, axis=1))
    before = np.zeros_like(seg)  # cumulative node-to-node distance before node j (j >= 1)
    before[:, 1:] = np.cumsum(seg, axis=1)[:, :-1]
    dist = np.hypot(nx[:, 1:] - x0[:, None], ny[:, 1:] - y0[:, None])
    ok = valid[:, 1:] & (before <= spec.target_max_m) & (dist <= spec.target_min_m)
    cand = np.where(ok, dist, -np.inf)
    to_pop = np.where(ok.any(axis=1), np.argmax(cand, axis=1) + 1, 0)
    tp_i = r0 + to_pop + 1
    nxt_i = tp_i + 1
    tx, ty = route.node_x[np.minimum(tp_i, last)], route.node_y[np.minimum(tp_i, last)]
    ux, uy = route.node_x[np.minimum(nxt_i, last)], route.node_y[np.minimum(nxt_i, last)]
    out.target_point_short[sl] = np.hypot(tx - x0, ty - y0) < spec.target_min_m
    out.target_point_next_short[sl] = nxt_i > last
    ex, ey = to_ego(np.stack([tx, ux], 1), np.stack([ty, uy], 1), x0, y0, yaw0)
    out.target_point[sl] = np.stack([ex[:, 0], ey[:, 0]], 1)
    out.target_point_next[sl] = np.stack([ex[:, 1], ey[:, 1]], 1)


def _command_block(
    along: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    total: np.ndarray,
    x0: np.ndarray,
    y0: np.ndarray,
    yaw0: np.ndarray,
    spec: TrajectorySpec,
    out: SegmentNav,
    sl: slice,
) -> None:
    """:func:`classify_command` for a block of windows (chords padded to the longest route)."""
    from anchortools.normalize.resample import to_ego

    length = np.minimum(total, spec.command_distance_m)
    short = total < spec.command_distance_m - 1e-9
    live = length >= MIN_COMMAND_ROUTE_M
    m = np.where(live, np.ceil(length / _CHORD_M).astype(np.int64) + 1, 2)
    mm = int(m.max()) if len(m) else 2
    j = np.minimum(np.arange(mm)[None, :], (m - 1)[:, None])
    step = length / (m - 1)  # np.linspace: j * step, the last one exactly ``length``
    q = np.where(j == (m - 1)[:, None], length[:, None], j * step[:, None])
    qx, qy = to_ego(*along(q), x0, y0, yaw0)
    head = np.arctan2(np.diff(qy, axis=1), np.diff(qx, axis=1))  # (W, mm - 1)
    nch = m - 1  # valid chords per window
    last_h = head[np.arange(len(m)), nch - 1]
    head = np.where(np.arange(mm - 1)[None, :] < nch[:, None], head, last_h[:, None])
    # np.unwrap's correction, summed along the chords.
    dd = np.diff(head, axis=1)
    ddmod = np.mod(dd + math.pi, 2 * math.pi) - math.pi
    ddmod = np.where((ddmod == -math.pi) & (dd > 0), math.pi, ddmod)
    corr = np.where(np.abs(dd) < math.pi, 0.0, ddmod - dd)
    dpsi = last_h + (np.cumsum(corr, axis=1)[:, -1] if corr.shape[1] else 0.0)
    chord = length / (m - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = dpsi / (length - chord / 2)
        y_arc = np.where(np.abs(kappa) > 1e-12, (1 - np.cos(kappa * length)) / kappa, 0.0)
    lat = qy[np.arange(len(m)), m - 1] - y_arc
    turn = np.abs(dpsi) >= math.radians(spec.turn_deg)
    lane = (
        ~turn
        & (np.abs(dpsi) <= math.radians(spec.lane_change_max_deg))
        & (np.abs(lat) >= spec.lane_change_min_m)
        & (np.abs(lat) <= spec.lane_change_max_m)
    )
    cmd = np.full(len(m), FOLLOW, np.int8)
    cmd[turn] = np.where(dpsi[turn] > 0, LEFT, RIGHT)
    cmd[lane] = np.where(lat[lane] > 0, LANE_CHANGE_LEFT, LANE_CHANGE_RIGHT)
    cmd[~live] = FOLLOW
    out.command[sl] = cmd
    out.command_short[sl] = short
