"""What every scenario builder shares: the :class:`Scene`, the ego, traffic helpers, routes.

A scene's **route** is the lane centre line the ego is meant to follow, from its start: the
lanes of its highway-env route, and, where the scenario plans lane changes (a lane plan on a
straight road, the merge from an on-ramp), a straight-line blend from one lane's centre to the
next over :data:`LANE_SHIFT_M` metres where the plan asks for the change. ``simulate``
publishes it on ``/route``; its point ``goal_m`` metres along (or its end) is the goal.

Importing this module imports highway-env (the ``sim`` extra).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.lane import StraightLane
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from anchortools.sim.camera import EGO_COLOR
from anchortools.sim.expert import ExpertParams, make_ego
from anchortools.sim.recorder import sim_to_world

__all__ = [
    "LANE_SHIFT_M",
    "RENDER",
    "Scene",
    "blend_lateral",
    "clear_far",
    "clear_finished",
    "extend_road",
    "install_ego",
    "make_truck",
    "route_points",
    "start_offset",
]

#: highway-env's off-screen viewer settings for ``render`` (camera frames).
RENDER = {"screen_width": 640, "screen_height": 320, "offscreen_rendering": True}

#: Length (m) over which a planned lane change moves the route from one lane centre to the next.
LANE_SHIFT_M = 30.0


@dataclass
class Scene:
    """A ready-to-step scenario.

    Attributes:
        name: the scenario.
        env: the highway-env environment (kept for rendering and its traffic helpers).
        road: the road to step (``road.act(); road.step(dt)``).
        ego: the ego vehicle.
        destination: human-readable goal (e.g. the exit taken), for the manifest.
        tick: called once per simulated second with the time (traffic spawning / clearing).
        info: scenario facts for the log's metadata (lanes, ego start, manoeuvre, ...); every
            scene has ``ability``, ``time_limit_s``, ``route_length_m`` and ``goal`` (the
            route's end point in the logs' ``map`` frame, ``[x, y]``).
        route_fn: ``length -> (points (n, 2), headings (n,))`` of the route in the simulator
            frame; ``None``: :func:`route_points` along the ego's lanes from its start.
        cameras: the viewers :func:`anchortools.sim.camera.render_camera` keeps for this scene
            (one per frame geometry; not part of the scenario).
    """

    name: str
    env: AbstractEnv
    road: Road
    ego: Vehicle
    destination: str
    tick: Callable[[float], None] | None = None
    info: dict[str, Any] = field(default_factory=dict)
    route_fn: Callable[[float], tuple[np.ndarray, np.ndarray]] | None = None
    cameras: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._start: LaneIndex = self.ego.target_lane_index
        self._s0 = start_offset(self.road, self.ego)
        self._lanes = list(getattr(self.ego, "route", None) or [])

    def route(self, length: float) -> tuple[np.ndarray, np.ndarray]:
        """The route from the ego's start (simulator frame), at most ``length`` metres long."""
        if self.route_fn is not None:
            pts, heads = self.route_fn(length)
        else:
            pts, heads = route_points(self.road, self._start, self._lanes, length, s0=self._s0)
        pts, heads = _bridge_gaps(pts, heads)
        # lanes whose own coordinate is not arc length (highway-env's sine lanes) walk a little
        # farther than ``length``: cut the polyline at ``length`` of its own length
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        keep = cum <= length + 1e-6
        return pts[keep], heads[keep]

    def set_goal(self, ability: str, time_limit_s: float, goal_m: float) -> None:
        """Record the route's goal (its point ``goal_m`` along, or its end) and time limit."""
        pts, _ = self.route(goal_m)
        seg = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)
        x, y, _ = sim_to_world(pts[-1, 0], pts[-1, 1], 0.0)
        self.info.update(ability=ability, time_limit_s=float(time_limit_s),
                         route_length_m=round(float(seg.sum()), 1),
                         goal=[round(x, 2), round(y, 2)])


def _bridge_gaps(pts: np.ndarray, heads: np.ndarray, spacing: float = 2.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Fill the gaps highway-env's networks leave between consecutive lanes (a roundabout's
    entry ends ~7 m before the ring) with straight points ``spacing`` apart."""
    if len(pts) < 2:
        return pts, heads
    out_p, out_h = [pts[:1]], [heads[:1]]
    for k in range(1, len(pts)):
        a, b = pts[k - 1], pts[k]
        gap = float(np.hypot(*(b - a)))
        if gap > 1.25 * spacing:
            n = int(np.ceil(gap / spacing))
            f = np.arange(1, n)[:, None] / n
            out_p.append(a + f * (b - a))
            out_h.append(np.full(n - 1, np.arctan2(b[1] - a[1], b[0] - a[0])))
        out_p.append(pts[k:k + 1])
        out_h.append(heads[k:k + 1])
    return np.vstack(out_p), np.concatenate(out_h)


def start_offset(road: Road, ego: Vehicle) -> float:
    """Arc length of the ego's position along its target lane (where its route starts)."""
    lane = road.network.get_lane(ego.target_lane_index)
    return float(lane.local_coordinates(ego.position)[0])


def install_ego(env: AbstractEnv, template: Vehicle, driver: str, params: ExpertParams) -> Vehicle:
    """Replace the environment's agent ``template`` by the ego driver (same state and route)."""
    ego = make_ego(driver, template, params)
    road = env.road
    if template in road.vehicles:
        road.vehicles[road.vehicles.index(template)] = ego
    else:
        road.vehicles.insert(0, ego)
    env.controlled_vehicles = [ego]
    ego.color = EGO_COLOR  # green in rendered frames
    return ego


def make_truck(v: IDMVehicle, rng: np.random.Generator, speed: tuple[float, float] = (20.0, 25.0)
               ) -> None:
    """Turn a simulated car into a truck: longer, wider, slower, larger jam distance."""
    v.LENGTH = float(rng.uniform(8.0, 11.0))
    v.WIDTH = 2.5
    v.diagonal = float(np.hypot(v.LENGTH, v.WIDTH))
    v.DISTANCE_WANTED = 5.0 + v.LENGTH
    v.target_speed = float(min(v.target_speed, rng.uniform(*speed)))
    v.anchor_category = "truck"


def clear_far(road: Road, ego: Vehicle, behind: float, ahead: float | None = None) -> None:
    """Drop traffic far behind (or ahead of) the ego: it cannot interact any more."""
    d = ego.direction

    def keep(v: Vehicle) -> bool:
        if v is ego:
            return True
        s = float(np.dot(v.position - ego.position, d))
        return s > -behind and (ahead is None or s < ahead)

    road.vehicles = [v for v in road.vehicles if keep(v)]


def clear_finished(road: Road, ego: Vehicle) -> None:
    """Drop traffic that drove past the end of a dead-end lane."""
    net = road.network

    def finished(v: Vehicle) -> bool:
        if v is ego or v.lane_index is None:
            return False
        _from, _to, _ = v.lane_index
        if net.graph.get(_to):
            return False
        return v.lane.local_coordinates(v.position)[0] > v.lane.length + 5.0

    road.vehicles = [v for v in road.vehicles if not finished(v)]


def extend_road(road: Road, last: tuple[str, str], length: float, suffix: str = "_ext") -> str:
    """Add a straight continuation of every lane of road segment ``last``; its end node."""
    net = road.network
    _from, _to = last
    node = _to + suffix
    for lane in net.graph[_from][_to]:
        end = lane.position(lane.length, 0.0)
        heading = lane.heading_at(lane.length)
        d = np.array([np.cos(heading), np.sin(heading)])
        net.add_lane(
            _to, node,
            StraightLane(end, end + length * d, line_types=lane.line_types,
                         speed_limit=lane.speed_limit, priority=lane.priority),
        )
    return node


def route_points(
    road: Road, start: LaneIndex, route: list | None, length: float, spacing: float = 2.0,
    s0: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Centre-line points (n, 2) and headings (n,) along a lane sequence (simulator frame).

    Walks from arc length ``s0`` of lane ``start`` through ``route`` (or the road's default
    successors) for up to ``length`` metres or to the end of the network.
    """
    net = road.network
    route = list(route) if route else None
    index, lane = start, net.get_lane(start)
    pts: list[np.ndarray] = []
    heads: list[float] = []
    s, walked = max(float(s0), 0.0), 0.0
    while walked <= length:
        if s > lane.length:
            nxt = net.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
            if nxt == index:
                pts.append(lane.position(lane.length, 0.0))
                heads.append(lane.heading_at(lane.length))
                break
            s -= lane.length
            index, lane = nxt, net.get_lane(nxt)
            continue
        pts.append(lane.position(s, 0.0))
        heads.append(lane.heading_at(s))
        s += spacing
        walked += spacing
    return np.array(pts), np.array(heads)


def blend_lateral(
    pts: np.ndarray, heads: np.ndarray, shifts: Sequence[tuple[float, float, float]]
) -> tuple[np.ndarray, np.ndarray]:
    """A route along +x with planned lane changes: ``shifts`` = ``(x_end, y_from, y_to)``.

    Points with ``x`` in ``[x_end - LANE_SHIFT_M, x_end]`` move linearly from ``y_from`` to
    ``y_to``; points beyond ``x_end`` (up to the next shift) lie at ``y_to``; headings of the
    moved points are the polyline's own direction. For straight roads along +x only (the
    highway and the merge), where the lanes are horizontal lines ``y = const``.
    """
    pts = np.array(pts, dtype=float)
    heads = np.array(heads, dtype=float)
    x = pts[:, 0]
    moved = np.zeros(len(pts), bool)
    for k, (x_end, y_from, y_to) in enumerate(shifts):
        x_next = shifts[k + 1][0] - LANE_SHIFT_M if k + 1 < len(shifts) else np.inf
        ramp = (x >= x_end - LANE_SHIFT_M) & (x <= x_end)
        after = (x > x_end) & (x < x_next)
        pts[ramp, 1] = y_from + (y_to - y_from) * (x[ramp] - (x_end - LANE_SHIFT_M)) / LANE_SHIFT_M
        pts[after, 1] = y_to
        moved |= ramp | after
    if len(pts) > 1 and moved.any():
        d = np.gradient(pts, axis=0)
        heads[moved] = np.arctan2(d[moved, 1], d[moved, 0])
    return pts, heads
