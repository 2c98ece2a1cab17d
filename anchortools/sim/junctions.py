"""Scenarios at merges, roundabouts and intersections (highway-env's own roads).

- ``merge``: the main-road view of ``merge-v0``: the ego drives on the highway while a stream
  of cars merges in from the on-ramp ahead of it;
- ``merging``: the ego is the merging car: it starts on the on-ramp, the route moves into the
  highway's right lane along the merge lane, and a highway car is timed to arrive there with it;
- ``roundabout``: the ego enters from the south and takes the right, straight, left or U-turn
  exit (the variant picks it, so a corpus has them in equal shares);
- ``intersection``: the ego comes from the south (the minor road) and turns left, goes straight
  or turns right (by variant);
- ``give_way``: the intersection (any turn) or the roundabout (right, straight or left exit),
  alternating by variant, with priority traffic timed to reach the conflict zone when the ego
  does (within 1.5 s): the ego must yield to it.

Importing this module imports highway-env (the ``sim`` extra).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from anchortools.sim.expert import ExpertParams
from anchortools.sim.scene import (
    RENDER,
    Scene,
    blend_lateral,
    clear_far,
    clear_finished,
    extend_road,
    install_ego,
    make_truck,
    route_points,
    start_offset,
)

__all__ = ["give_way", "intersection", "merge", "merging", "roundabout"]


def _merge_env(seed: int, render: bool, rng: np.random.Generator,
               gap: tuple[int, int]) -> tuple[MergeEnv, str, list[Vehicle]]:
    env = MergeEnv(config={**RENDER, "screen_height": 240, "simulation_frequency": 10},
                   render_mode="rgb_array" if render else None)
    env.reset(seed=seed)
    road = env.road
    end = extend_road(road, ("c", "d"), 1600.0)
    others = [v for v in road.vehicles if v is not env.vehicle]
    # More traffic: highway vehicles ahead and behind, a stream on the ramp.
    for x in np.arange(10.0, 430.0, 1.0)[:: int(rng.integers(*gap))]:
        lane = road.network.get_lane(("a", "b", int(rng.integers(2))))
        if x >= lane.length:
            continue
        v = IDMVehicle(road, lane.position(float(x + rng.uniform(-4, 4)), 0.0),
                       speed=float(rng.uniform(22.0, 28.0)))
        v.randomize_behavior()
        _add_clear(others, v)
    return env, end, others


def _add_clear(others: list[Vehicle], v: Vehicle, clearance: float = 20.0) -> None:
    """Add ``v`` unless it would start within ``clearance`` of another road user (two cars
    spawned on top of each other crash at once and leave a wreck in the way)."""
    if all(np.linalg.norm(o.position - v.position) > clearance for o in others):
        others.append(v)


def _finish_traffic(road: Road, template: Vehicle, others: list[Vehicle],
                    rng: np.random.Generator) -> None:
    """Keep a clear 25 m around the ego's start (highway-env keeps 15 m, which a truck's
    length eats up); 15 % trucks."""
    others = [v for v in others if np.linalg.norm(v.position - template.position) > 25.0]
    road.vehicles = [template, *others]
    for v in others:
        if isinstance(v, IDMVehicle) and rng.uniform() < 0.15:
            make_truck(v, rng)


def merge(seed: int, driver: str, render: bool, rng: np.random.Generator,
          variant: int) -> Scene:
    env, end, others = _merge_env(seed, render, rng, (30, 45))
    road = env.road
    for x in (60.0, 20.0, 100.0):
        lane = road.network.get_lane(("j", "k", 0))
        v = IDMVehicle(road, lane.position(float(x + rng.uniform(-5, 5)), 0.0),
                       speed=float(rng.uniform(18.0, 22.0)), target_speed=28.0)
        v.randomize_behavior()
        _add_clear(others, v)
    lane_index: LaneIndex = ("a", "b", int(rng.integers(2)))
    s0, speed = float(rng.uniform(40.0, 70.0)), float(rng.uniform(24.0, 28.0))
    lane = road.network.get_lane(lane_index)
    template = Vehicle(road, lane.position(s0, 0.0), lane.heading_at(s0), speed)
    _finish_traffic(road, template, others, rng)
    params = ExpertParams(target_speed=float(rng.uniform(24.0, 28.0)), time_wanted=1.8)
    ego = install_ego(env, template, driver, params)
    ego.target_lane_index = lane_index

    def tick(_t: float) -> None:
        clear_far(road, ego, behind=150.0)

    return Scene("merge", env, road, ego, destination=f"highway to {end}", tick=tick,
                 info={"ego_start": "highway", "lane": lane_index[2]})


def merging(seed: int, driver: str, render: bool, rng: np.random.Generator,
            variant: int) -> Scene:
    env, end, others = _merge_env(seed, render, rng, (22, 34))
    road = env.road
    net = road.network
    ramp: LaneIndex = ("j", "k", 0)
    lane = net.get_lane(ramp)
    s0, speed = float(rng.uniform(60.0, 100.0)), 20.0
    template = Vehicle(road, lane.position(s0, 0.0), lane.heading_at(s0), speed)
    # A highway car in the right lane timed to reach the merge with the ego (+-1.5 s).
    merge_lane, right = net.get_lane(("b", "c", 2)), net.get_lane(("b", "c", 1))
    x_merge = float(merge_lane.position(30.0, 0.0)[0])
    eta = (x_merge - float(template.position[0])) / speed + float(rng.uniform(-1.5, 1.5))
    v_main = float(rng.uniform(21.0, 25.0))
    x_main = x_merge - v_main * eta
    a_b = net.get_lane(("a", "b", 1))
    if 0.0 < x_main < a_b.length:
        rival = IDMVehicle(road, a_b.position(x_main, 0.0), speed=v_main, target_speed=v_main)
        others = [v for v in others if np.linalg.norm(v.position - rival.position) > 20.0]
        others.append(rival)
    _finish_traffic(road, template, others, rng)
    params = ExpertParams(target_speed=float(rng.uniform(24.0, 28.0)), time_wanted=1.6,
                          politeness=0.1)
    ego = install_ego(env, template, driver, params)
    ego.target_lane_index = ramp
    y_ramp, y_right = float(merge_lane.position(0.0, 0.0)[1]), float(right.position(0.0, 0.0)[1])
    x_shift_end = float(merge_lane.position(60.0, 0.0)[0])
    if hasattr(ego, "lane_plan"):
        ego.lane_plan, ego.lane_plan_road = ((0.0, 2), (60.0, 1)), ("b", "c")

    s_start = start_offset(road, ego)

    def route(length: float) -> tuple[np.ndarray, np.ndarray]:
        pts, heads = route_points(road, ramp, None, length, s0=s_start)
        on_main = pts[:, 0] >= float(merge_lane.position(0.0, 0.0)[0]) - 1e-6
        if not on_main.any():
            return pts, heads
        i = int(np.argmax(on_main))
        a, b = blend_lateral(pts[i:], heads[i:], [(x_shift_end, y_ramp, y_right)])
        return np.vstack([pts[:i], a]), np.concatenate([heads[:i], b])

    def tick(_t: float) -> None:
        clear_far(road, ego, behind=150.0)

    return Scene("merging", env, road, ego, destination=f"highway to {end}", tick=tick,
                 info={"ego_start": "ramp"}, route_fn=route)


_ROUNDABOUT_ENTRIES = (("ser", "ses", 0), ("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0))
_ROUNDABOUT_EXITS = {"exr": "exs", "nxr": "nxs", "wxr": "wxs", "sxr": "sxs"}
_ROUNDABOUT_TURNS = (("exr", "right"), ("nxr", "straight"), ("wxr", "left"), ("sxr", "u_turn"))
# The ring upstream of the south entry (node "se"), nearest first: the lanes ring traffic that
# the ego must give way to comes along.
_RING_UPSTREAM = (("sx", "se"), ("we", "sx"), ("wx", "we"), ("ne", "wx"), ("nx", "ne"))


def _roundabout_scene(name: str, seed: int, driver: str, render: bool,
                      rng: np.random.Generator, variant: int, conflict: bool) -> Scene:
    env = RoundaboutEnv(config={**RENDER, "screen_height": 480, "simulation_frequency": 10},
                        render_mode="rgb_array" if render else None)
    env.reset(seed=seed)
    road = env.road
    exit_node, turn = _ROUNDABOUT_TURNS[variant % len(_ROUNDABOUT_TURNS)]
    goal = extend_road(road, (_ROUNDABOUT_EXITS[exit_node], exit_node), 250.0)
    entry = road.network.get_lane(("ser", "ses", 0))
    s0 = float(rng.uniform(0.0, 60.0) if not conflict else rng.uniform(20.0, 60.0))
    template = Vehicle(road, entry.position(s0, 0.0), entry.heading_at(s0), 8.0)
    others = [v for v in road.vehicles if v is not env.vehicle]
    n_priority = 0
    if conflict:
        others = [v for v in others if np.linalg.norm(v.position - template.position) > 20.0]
        # Ring traffic that reaches the south entry when the ego does (ETA +-1.5 s).
        to_entry = entry.length - s0 + road.network.get_lane(("ses", "se", 0)).length
        for dt in sorted(rng.uniform(-1.5, 1.5, size=int(rng.integers(1, 3)))):
            v_ring = float(rng.uniform(7.0, 10.0))
            upstream = v_ring * max(to_entry / 8.5 + dt, 0.5)
            for lane_nodes in _RING_UPSTREAM:
                lane = road.network.get_lane((*lane_nodes, 1))
                if upstream <= lane.length:
                    s = lane.length - upstream
                    v = IDMVehicle(road, lane.position(s, 0.0), lane.heading_at(s), v_ring,
                                   target_lane_index=(*lane_nodes, 1), target_speed=v_ring)
                    if all(np.linalg.norm(o.position - v.position) > 12.0 for o in others):
                        v.plan_route_to(str(rng.choice(["exr", "nxr"])))
                        v.randomize_behavior()
                        others.append(v)
                        n_priority += 1
                    break
                upstream -= lane.length
    road.vehicles = [template, *others]
    params = ExpertParams(target_speed=float(rng.uniform(8.0, 10.0)), time_wanted=2.0,
                          distance_wanted=9.0, comfort_acc_max=2.0, lane_change=False,
                          yield_horizon=4.0, yield_radius=50.0)
    ego = install_ego(env, template, driver, params)
    ego.target_lane_index = ("ser", "ses", 0)
    ego.plan_route_to(goal)
    spawn_rng = np.random.default_rng([seed, 1])

    def tick(_t: float) -> None:
        clear_finished(road, ego)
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

    info: dict[str, Any] = {"exit": exit_node, "manoeuvre": turn, "junction": "roundabout"}
    if conflict:
        info["priority_vehicles"] = n_priority
    return Scene(name, env, road, ego, destination=f"exit {exit_node} ({turn})", tick=tick,
                 info=info)


def roundabout(seed: int, driver: str, render: bool, rng: np.random.Generator,
               variant: int) -> Scene:
    return _roundabout_scene("roundabout", seed, driver, render, rng, variant, conflict=False)


_INTERSECTION_TURNS = ((1, "left"), (2, "straight"), (3, "right"))
# highway-env's intersection: straight approach lanes run from 111 m to 11 m from the centre.
_APPROACH_END = 100.0


def _intersection_scene(name: str, seed: int, driver: str, render: bool,
                        rng: np.random.Generator, variant: int, conflict: bool) -> Scene:
    exit_id, turn = _INTERSECTION_TURNS[variant % len(_INTERSECTION_TURNS)]
    env = IntersectionEnv(
        config={**RENDER, "screen_height": 480, "simulation_frequency": 10,
                "destination": f"o{exit_id}", "spawn_probability": 0.6},
        render_mode="rgb_array" if render else None,
    )
    env.reset(seed=seed)
    road = env.road
    goal = extend_road(road, (f"il{exit_id}", f"o{exit_id}"), 250.0)
    lane = road.network.get_lane(("o0", "ir0", 0))
    s0 = float(rng.uniform(10.0, 45.0))
    template = Vehicle(road, lane.position(s0, 0.0), lane.heading_at(s0), lane.speed_limit)
    others = [v for v in road.vehicles if v is not env.vehicle
              and np.linalg.norm(v.position - template.position) > 20.0]
    n_priority = 0
    if conflict:
        # Traffic on the major (horizontal) road, going straight, timed to reach the junction
        # when the ego does (ETA +-1.5 s): it has the right of way.
        eta = (_APPROACH_END - s0) / 9.0
        for k in range(int(rng.integers(1, 3))):
            corner = int(rng.choice([1, 3]))
            v_p = float(rng.uniform(7.5, 9.5))
            s_p = _APPROACH_END - v_p * (eta + float(rng.uniform(-1.5, 1.5)) + 2.0 * k)
            if s_p < 5.0:
                continue
            v = IDMVehicle.make_on_lane(road, (f"o{corner}", f"ir{corner}", 0),
                                        longitudinal=s_p, speed=v_p)
            if any(np.linalg.norm(o.position - v.position) < 15.0 for o in others):
                others = [o for o in others if np.linalg.norm(o.position - v.position) >= 15.0]
            v.plan_route_to(f"o{(corner + 2) % 4}")
            v.randomize_behavior()
            others.append(v)
            n_priority += 1
    road.vehicles = [template, *others]
    params = ExpertParams(target_speed=9.0, time_wanted=2.0, distance_wanted=8.0,
                          comfort_acc_max=2.5, lane_change=False, yield_horizon=4.0,
                          yield_radius=50.0)
    ego = install_ego(env, template, driver, params)
    ego.target_lane_index = ("o0", "ir0", 0)
    ego.plan_route_to(goal)

    def tick(_t: float) -> None:
        env._clear_vehicles()
        env._spawn_vehicle(spawn_probability=env.config["spawn_probability"])

    info: dict[str, Any] = {"exit": f"o{exit_id}", "manoeuvre": turn, "junction": "intersection"}
    if conflict:
        info["priority_vehicles"] = n_priority
    return Scene(name, env, road, ego, destination=f"o{exit_id} ({turn})", tick=tick, info=info)


def intersection(seed: int, driver: str, render: bool, rng: np.random.Generator,
                 variant: int) -> Scene:
    return _intersection_scene("intersection", seed, driver, render, rng, variant,
                               conflict=False)


def give_way(seed: int, driver: str, render: bool, rng: np.random.Generator,
             variant: int) -> Scene:
    if variant % 2 == 0:
        return _intersection_scene("give_way", seed, driver, render, rng, variant // 2,
                                   conflict=True)
    return _roundabout_scene("give_way", seed, driver, render, rng, (variant // 2) % 3,
                             conflict=True)
