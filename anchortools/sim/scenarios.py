"""The four scenarios: a highway-env environment each, set up for long expert episodes.

Every scenario builds its road with the environment's own ``reset`` (so the road geometry and
the initial traffic are highway-env's), then changes what a 40-second expert log needs: longer
exits, traffic that keeps coming, a random ego start and destination, and the expert in place
of the agent's vehicle. :func:`build_scene` returns a :class:`Scene` whose ``tick`` hook runs
the scenario's own per-second traffic logic (spawning, clearing) while the caller steps the road.

Importing this module imports highway-env (the ``sim`` extra).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import StraightLane
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from anchortools.sim.expert import ExpertParams, make_ego

__all__ = ["SCENARIOS", "Scene", "build_scene", "render_frame", "route_points"]

#: Scenario names, in the round-robin order of ``all``.
SCENARIOS = ("highway", "merge", "roundabout", "intersection")

_RENDER = {"screen_width": 640, "screen_height": 320, "offscreen_rendering": True}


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
        info: scenario facts for the log's metadata (lanes, ego start, manoeuvre ...).
    """

    name: str
    env: AbstractEnv
    road: Road
    ego: Vehicle
    destination: str
    tick: Callable[[float], None] | None = None
    info: dict[str, Any] = field(default_factory=dict)


# -- helpers ----------------------------------------------------------------------------------


def _install_ego(env: AbstractEnv, template: Vehicle, driver: str, params: ExpertParams) -> Vehicle:
    ego = make_ego(driver, template, params)
    road = env.road
    if template in road.vehicles:
        road.vehicles[road.vehicles.index(template)] = ego
    else:
        road.vehicles.insert(0, ego)
    env.controlled_vehicles = [ego]
    ego.color = (50, 200, 0)  # green in rendered frames
    return ego


def _make_truck(v: IDMVehicle, rng: np.random.Generator) -> None:
    """Turn a simulated car into a truck: longer, wider, slower, larger jam distance."""
    v.LENGTH = float(rng.uniform(8.0, 11.0))
    v.WIDTH = 2.5
    v.diagonal = float(np.hypot(v.LENGTH, v.WIDTH))
    v.DISTANCE_WANTED = 5.0 + v.LENGTH
    v.target_speed = float(min(v.target_speed, rng.uniform(20.0, 25.0)))
    v.anchor_category = "truck"


def _clear_far(road: Road, ego: Vehicle, behind: float, ahead: float | None = None) -> None:
    """Drop traffic far behind (or ahead of) the ego: it cannot interact any more."""
    d = ego.direction

    def keep(v: Vehicle) -> bool:
        if v is ego:
            return True
        s = float(np.dot(v.position - ego.position, d))
        return s > -behind and (ahead is None or s < ahead)

    road.vehicles = [v for v in road.vehicles if keep(v)]


def _clear_finished(road: Road, ego: Vehicle) -> None:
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


def _extend(road: Road, last: tuple[str, str], length: float, suffix: str = "_ext") -> str:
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
    road: Road, start: LaneIndex, route: list | None, length: float, spacing: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """Centre-line points (n, 2) and headings (n,) along a lane sequence (simulator frame).

    Walks from lane ``start`` through ``route`` (or the road's default successors) for up to
    ``length`` metres or to the end of the network.
    """
    net = road.network
    route = list(route) if route else None
    index, lane = start, net.get_lane(start)
    pts: list[np.ndarray] = []
    heads: list[float] = []
    s, walked = 0.0, 0.0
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


# -- scenarios --------------------------------------------------------------------------------


def _highway(seed: int, driver: str, render: bool, rng: np.random.Generator) -> Scene:
    lanes = int(rng.choice([3, 4]))
    density = float(rng.uniform(0.8, 1.3))
    env = HighwayEnv(
        config={**_RENDER, "screen_height": 200, "lanes_count": lanes,
                "vehicles_count": 6 * lanes, "vehicles_density": density, "ego_spacing": 2,
                "simulation_frequency": 10},
        render_mode="rgb_array" if render else None,
    )
    env.reset(seed=seed)
    road = env.road
    for v in road.vehicles[1:]:
        _vary_traffic(v, rng)
    params = ExpertParams(target_speed=float(rng.uniform(26.0, 30.0)),
                          time_wanted=float(rng.uniform(1.3, 1.8)), politeness=0.1,
                          lane_change_min_gain=0.1)
    ego = _install_ego(env, env.vehicle, driver, params)
    spawn_rng = np.random.default_rng([seed, 1])
    # A treadmill of traffic around the ego: keep about one vehicle per lane per 50 m from
    # 150 m behind to 350 m ahead, spawning ahead (and sometimes behind) as the ego drives.
    wanted_ahead = round(lanes * 4 * density)

    def tick(_t: float) -> None:
        _clear_far(road, ego, behind=150.0, ahead=400.0)
        rel = [float(v.position[0] - ego.position[0]) for v in road.vehicles if v is not ego]
        if sum(1 for s in rel if s > 150.0) < wanted_ahead:
            _spawn_straight(road, ego, spawn_rng, lanes, float(spawn_rng.uniform(300, 350)),
                            rng)
        if spawn_rng.uniform() < 0.15:
            _spawn_straight(road, ego, spawn_rng, lanes, -140.0, rng, fast=True)

    return Scene("highway", env, road, ego, destination=f"{lanes}-lane highway",
                 tick=tick, info={"lanes": lanes, "density": round(density, 3)})


def _vary_traffic(v: Vehicle, rng: np.random.Generator) -> None:
    """Mixed traffic: cruise speeds of 20-29 m/s, 15 % trucks."""
    if not isinstance(v, IDMVehicle):
        return
    v.target_speed = float(rng.uniform(20.0, 29.0))
    if rng.uniform() < 0.15:
        _make_truck(v, rng)


def _spawn_straight(road: Road, ego: Vehicle, rng: np.random.Generator, lanes: int, ds: float,
                    trait_rng: np.random.Generator, fast: bool = False) -> None:
    """Add a vehicle ``ds`` metres ahead of the ego (behind if negative) on a straight road."""
    lane_index = (*ego.lane_index[:2], int(rng.integers(lanes)))
    lane = road.network.get_lane(lane_index)
    s = lane.local_coordinates(ego.position)[0] + ds
    if s < 0 or s > lane.length:
        return
    pos = lane.position(s, 0.0)
    if any(np.linalg.norm(o.position - pos) < 30.0 for o in road.vehicles):
        return
    speed = float(rng.uniform(27.0, 30.0) if fast else rng.uniform(20.0, 27.0))
    v = IDMVehicle(road, pos, lane.heading_at(s), speed)
    v.randomize_behavior()
    _vary_traffic(v, trait_rng)
    if fast:
        v.target_speed = speed
    road.vehicles.append(v)


def _merge(seed: int, driver: str, render: bool, rng: np.random.Generator) -> Scene:
    env = MergeEnv(config={**_RENDER, "screen_height": 240, "simulation_frequency": 10},
                   render_mode="rgb_array" if render else None)
    env.reset(seed=seed)
    road = env.road
    end = _extend(road, ("c", "d"), 1600.0)
    others = [v for v in road.vehicles if v is not env.vehicle]
    # More traffic: highway vehicles ahead and behind, a stream on the ramp.
    for x in np.arange(110.0, 430.0, 1.0)[:: int(rng.integers(30, 45))]:
        lane = road.network.get_lane(("a", "b", int(rng.integers(2))))
        if x >= lane.length:
            continue
        v = IDMVehicle(road, lane.position(float(x + rng.uniform(-4, 4)), 0.0),
                       speed=float(rng.uniform(22.0, 28.0)))
        v.randomize_behavior()
        others.append(v)
    for x in (60.0, 20.0):
        lane = road.network.get_lane(("j", "k", 0))
        v = IDMVehicle(road, lane.position(float(x + rng.uniform(-5, 5)), 0.0),
                       speed=float(rng.uniform(18.0, 22.0)), target_speed=28.0)
        v.randomize_behavior()
        others.append(v)
    on_ramp = bool(rng.uniform() < 0.5)
    if on_ramp:
        lane_index: LaneIndex = ("j", "k", 0)
        s0, speed = float(rng.uniform(70.0, 95.0)), 20.0
    else:
        lane_index = ("a", "b", int(rng.integers(2)))
        s0, speed = float(rng.uniform(40.0, 70.0)), float(rng.uniform(24.0, 28.0))
    lane = road.network.get_lane(lane_index)
    template = Vehicle(road, lane.position(s0, 0.0), lane.heading_at(s0), speed)
    # Keep a clear 15 m around the ego's start, as highway-env does.
    others = [v for v in others if np.linalg.norm(v.position - template.position) > 15.0]
    road.vehicles = [template, *others]
    for v in others:
        if isinstance(v, IDMVehicle) and rng.uniform() < 0.15:
            _make_truck(v, rng)
    params = ExpertParams(target_speed=float(rng.uniform(24.0, 28.0)), time_wanted=1.8)
    ego = _install_ego(env, template, driver, params)
    ego.target_lane_index = lane_index

    def tick(_t: float) -> None:
        _clear_far(road, ego, behind=150.0)

    return Scene("merge", env, road, ego, destination=f"highway to {end}", tick=tick,
                 info={"ego_start": "ramp" if on_ramp else "highway"})


_ROUNDABOUT_ENTRIES = (("ser", "ses", 0), ("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0))
_ROUNDABOUT_EXITS = {"exr": "exs", "nxr": "nxs", "wxr": "wxs", "sxr": "sxs"}


def _roundabout(seed: int, driver: str, render: bool, rng: np.random.Generator) -> Scene:
    env = RoundaboutEnv(config={**_RENDER, "screen_height": 480, "simulation_frequency": 10},
                        render_mode="rgb_array" if render else None)
    env.reset(seed=seed)
    road = env.road
    exit_node = str(rng.choice(["exr", "nxr", "wxr"]))  # right, straight, left
    goal = _extend(road, (_ROUNDABOUT_EXITS[exit_node], exit_node), 250.0)
    lane = road.network.get_lane(("ser", "ses", 0))
    s0 = float(rng.uniform(0.0, 60.0))
    template = Vehicle(road, lane.position(s0, 0.0), lane.heading_at(s0), 8.0)
    road.vehicles = [template, *[v for v in road.vehicles if v is not env.vehicle]]
    params = ExpertParams(target_speed=float(rng.uniform(8.0, 10.0)), time_wanted=2.0,
                          distance_wanted=9.0, comfort_acc_max=2.0, lane_change=False,
                          yield_horizon=4.0, yield_radius=50.0)
    ego = _install_ego(env, template, driver, params)
    ego.target_lane_index = ("ser", "ses", 0)
    ego.plan_route_to(goal)
    spawn_rng = np.random.default_rng([seed, 1])

    def tick(_t: float) -> None:
        _clear_finished(road, ego)
        if spawn_rng.uniform() > 0.5:
            return
        entry = _ROUNDABOUT_ENTRIES[int(spawn_rng.integers(len(_ROUNDABOUT_ENTRIES)))]
        v = IDMVehicle.make_on_lane(road, entry, longitudinal=float(spawn_rng.uniform(0, 20)),
                                    speed=float(spawn_rng.uniform(8.0, 12.0)))
        if any(np.linalg.norm(o.position - v.position) < 20.0 for o in road.vehicles):
            return
        v.plan_route_to(str(spawn_rng.choice(list(_ROUNDABOUT_EXITS))))
        v.randomize_behavior()
        road.vehicles.append(v)

    turn = {"exr": "right", "nxr": "straight", "wxr": "left"}[exit_node]
    return Scene("roundabout", env, road, ego, destination=f"exit {exit_node} ({turn})",
                 tick=tick, info={"exit": exit_node, "manoeuvre": turn})


def _intersection(seed: int, driver: str, render: bool, rng: np.random.Generator) -> Scene:
    exit_id = int(rng.integers(1, 4))
    env = IntersectionEnv(
        config={**_RENDER, "screen_height": 480, "simulation_frequency": 10,
                "destination": f"o{exit_id}", "spawn_probability": 0.6},
        render_mode="rgb_array" if render else None,
    )
    env.reset(seed=seed)
    road = env.road
    goal = _extend(road, (f"il{exit_id}", f"o{exit_id}"), 250.0)
    lane = road.network.get_lane(("o0", "ir0", 0))
    s0 = float(rng.uniform(10.0, 45.0))
    template = Vehicle(road, lane.position(s0, 0.0), lane.heading_at(s0), lane.speed_limit)
    others = [v for v in road.vehicles if v is not env.vehicle
              and np.linalg.norm(v.position - template.position) > 20.0]
    road.vehicles = [template, *others]
    params = ExpertParams(target_speed=9.0, time_wanted=2.0, distance_wanted=8.0,
                          comfort_acc_max=2.5, lane_change=False, yield_horizon=4.0,
                          yield_radius=50.0)
    ego = _install_ego(env, template, driver, params)
    ego.target_lane_index = ("o0", "ir0", 0)
    ego.plan_route_to(goal)

    def tick(_t: float) -> None:
        env._clear_vehicles()
        env._spawn_vehicle(spawn_probability=env.config["spawn_probability"])

    turn = {1: "left", 2: "straight", 3: "right"}[exit_id]
    return Scene("intersection", env, road, ego, destination=f"o{exit_id} ({turn})", tick=tick,
                 info={"exit": f"o{exit_id}", "manoeuvre": turn})


_BUILDERS = {"highway": _highway, "merge": _merge, "roundabout": _roundabout,
             "intersection": _intersection}


def build_scene(name: str, seed: int, driver: str = "expert", render: bool = False) -> Scene:
    """Build scenario ``name`` for one episode.

    Args:
        name: one of :data:`SCENARIOS`.
        seed: the episode's seed (highway-env's reset and every choice made here).
        driver: the ego driver (``expert``, ``idm`` or ``reckless``).
        render: create the environment with ``render_mode="rgb_array"`` for camera frames.
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})")
    rng = np.random.default_rng([seed, 0])
    return _BUILDERS[name](seed, driver, render, rng)


def render_frame(scene: Scene) -> np.ndarray:
    """The scene drawn by highway-env's viewer, centred on the ego, as (H, W, 3) uint8.

    highway-env's viewer switches itself off when ``SDL_VIDEODRIVER=dummy`` (headless); it
    draws on an off-screen surface all the same, so it is switched back on here.
    """
    from highway_env.envs.common.graphics import EnvViewer

    env = scene.env
    if env.viewer is None:
        env.viewer = EnvViewer(env)
    env.viewer.enabled = True
    env.viewer.observer_vehicle = scene.ego
    env.viewer.display()
    return env.viewer.get_image()
