"""Scenarios on highway-env's straight multi-lane highway (``highway-v0``'s road).

- ``highway``: cruising in mixed traffic; the route asks for a lane change every 250-450 m
  (a lane plan, as a route to an exit or an interchange would), and MOBIL overtakes slower
  cars and trucks on top;
- ``emergency_brake``: the car ahead in the ego's lane brakes hard (4.5-7 m/s², to a stop or
  to walking pace) at a random time, holds, and drives on;
- ``cut_in``: a slower car in the next lane cuts in 12-20 m ahead of the ego;
- ``overtaking``: slow vehicles (12-18 m/s) keep appearing ahead in the ego's route lane; the
  expert overtakes on the left and returns to its lane.

Traffic is a treadmill around the ego (spawned ahead, sometimes a faster car from behind,
cleared 150 m behind), so a 40-second or 80-second episode never runs out of it.

Importing this module imports highway-env (the ``sim`` extra).
"""

from __future__ import annotations

import numpy as np
from highway_env.envs.highway_env import HighwayEnv
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from anchortools.sim.actors import BrakingVehicle, CutInVehicle
from anchortools.sim.expert import ExpertParams
from anchortools.sim.scene import (
    RENDER,
    Scene,
    blend_lateral,
    clear_far,
    install_ego,
    make_truck,
    route_points,
    start_offset,
)

__all__ = ["cut_in", "emergency_brake", "highway", "overtaking"]

_LANE_W = 4.0  # highway-env's StraightLane.DEFAULT_WIDTH


def _env(seed: int, render: bool, lanes: int, density: float) -> HighwayEnv:
    env = HighwayEnv(
        config={**RENDER, "screen_height": 200, "lanes_count": lanes,
                "vehicles_count": 6 * lanes, "vehicles_density": density, "ego_spacing": 2,
                "simulation_frequency": 10},
        render_mode="rgb_array" if render else None,
    )
    env.reset(seed=seed)
    return env


def _vary_traffic(v: Vehicle, rng: np.random.Generator) -> None:
    """Mixed traffic: cruise speeds of 20-29 m/s, 15 % trucks."""
    if not isinstance(v, IDMVehicle):
        return
    v.target_speed = float(rng.uniform(20.0, 29.0))
    if rng.uniform() < 0.15:
        make_truck(v, rng)


def _spawn_straight(road: Road, ego: Vehicle, rng: np.random.Generator, lanes: int, ds: float,
                    trait_rng: np.random.Generator, fast: bool = False,
                    lane_id: int | None = None) -> IDMVehicle | None:
    """Add a vehicle ``ds`` metres ahead of the ego (behind if negative) on a straight road."""
    lane_id = int(rng.integers(lanes)) if lane_id is None else lane_id
    lane = road.network.get_lane((*ego.lane_index[:2], lane_id))
    s = lane.local_coordinates(ego.position)[0] + ds
    if s < 0 or s > lane.length:
        return None
    pos = lane.position(s, 0.0)
    if any(np.linalg.norm(o.position - pos) < 30.0 for o in road.vehicles):
        return None
    speed = float(rng.uniform(27.0, 30.0) if fast else rng.uniform(20.0, 27.0))
    v = IDMVehicle(road, pos, lane.heading_at(s), speed)
    v.randomize_behavior()
    _vary_traffic(v, trait_rng)
    if fast:
        v.target_speed = speed
    road.vehicles.append(v)
    return v


def _treadmill(road: Road, ego: Vehicle, lanes: int, density: float, seed: int,
               rng: np.random.Generator, behind: float = 0.15):
    """The per-second traffic of a straight road: about one vehicle per lane per 50 m kept from
    150 m behind to 350 m ahead of the ego (spawned 300-350 m ahead) and, with probability
    ``behind`` a second, a faster car 140 m behind."""
    spawn_rng = np.random.default_rng([seed, 1])
    wanted_ahead = round(lanes * 4 * density)

    def tick(_t: float) -> None:
        clear_far(road, ego, behind=150.0, ahead=400.0)
        rel = [float(v.position[0] - ego.position[0]) for v in road.vehicles if v is not ego]
        if sum(1 for s in rel if s > 150.0) < wanted_ahead:
            _spawn_straight(road, ego, spawn_rng, lanes, float(spawn_rng.uniform(300, 350)),
                            rng)
        if spawn_rng.uniform() < behind:
            _spawn_straight(road, ego, spawn_rng, lanes, -140.0, rng, fast=True)

    return tick, spawn_rng


def _place_ego(env: HighwayEnv, lane_id: int, speed: float) -> Vehicle:
    """A template for the ego on ``lane_id`` where highway-env put its agent; traffic within
    15 m of it is removed."""
    road = env.road
    x = float(env.vehicle.position[0])
    lane = road.network.get_lane(("0", "1", lane_id))
    template = Vehicle(road, lane.position(x, 0.0), lane.heading_at(x), speed)
    others = [v for v in road.vehicles if v is not env.vehicle
              and np.linalg.norm(v.position - template.position) > 15.0]
    road.vehicles = [template, *others]
    return template


def _clear_lane(road: Road, ego: Vehicle, lane_id: int, behind: float, ahead: float) -> None:
    def inside(v: Vehicle) -> bool:
        dx = float(v.position[0] - ego.position[0])
        return v is not ego and v.lane_index[2] == lane_id and -behind < dx < ahead

    road.vehicles = [v for v in road.vehicles if not inside(v)]


def _lane_route(road: Road, ego: Vehicle, plan: list[tuple[float, int]]):
    """Route of a lane plan on the straight road: the start lane's centre line, moved to each
    planned lane over the last ``LANE_SHIFT_M`` before its point."""
    start, s0 = ego.lane_index, start_offset(road, ego)

    def route(length: float) -> tuple[np.ndarray, np.ndarray]:
        pts, heads = route_points(road, start, None, length, s0=s0)
        y = [road.network.get_lane(("0", "1", lane)).position(0.0, 0.0)[1] for _, lane in plan]
        shifts = [(s, y[k - 1], y[k]) for k, (s, _) in enumerate(plan) if k > 0]
        return blend_lateral(pts, heads, shifts)

    return route


def highway(seed: int, driver: str, render: bool, rng: np.random.Generator,
            variant: int) -> Scene:
    lanes = int(rng.choice([3, 4]))
    density = float(rng.uniform(0.8, 1.3))
    env = _env(seed, render, lanes, density)
    road = env.road
    for v in road.vehicles[1:]:
        _vary_traffic(v, rng)
    params = ExpertParams(target_speed=float(rng.uniform(26.0, 30.0)),
                          time_wanted=float(rng.uniform(1.3, 1.8)), politeness=0.1,
                          lane_change_min_gain=0.1)
    ego = install_ego(env, env.vehicle, driver, params)
    # The route asks for a lane change every 250-450 m, to a neighbouring lane (left or right
    # at random, inwards at the edges), starting 150-250 m ahead.
    lane, x = int(ego.lane_index[2]), float(ego.position[0])
    plan = [(0.0, lane)]
    s = x + float(rng.uniform(150.0, 250.0))
    while s < x + 2500.0:
        step = int(rng.choice([-1, 1]))
        if not 0 <= lane + step < lanes:
            step = -step
        lane += step
        plan.append((s, lane))
        s += float(rng.uniform(250.0, 450.0))
    if hasattr(ego, "lane_plan"):
        ego.lane_plan, ego.lane_plan_road = tuple(plan), ("0", "1")
    tick, _ = _treadmill(road, ego, lanes, density, seed, rng)
    return Scene("highway", env, road, ego, destination=f"{lanes}-lane highway", tick=tick,
                 info={"lanes": lanes, "density": round(density, 3),
                       "planned_lane_changes": len(plan) - 1},
                 route_fn=_lane_route(road, ego, plan))


def _multi_lane(seed: int, render: bool, rng: np.random.Generator,
                density_range: tuple[float, float]) -> tuple[int, float, HighwayEnv, Road]:
    """A 2- or 3-lane highway of a random traffic density in ``density_range`` whose traffic
    varies (``(lanes, density, env, road)``; the draws in this order, as the scenarios made
    them)."""
    lanes = int(rng.choice([2, 3]))
    density = float(rng.uniform(*density_range))
    env = _env(seed, render, lanes, density)
    road = env.road
    for v in road.vehicles[1:]:
        _vary_traffic(v, rng)
    return lanes, density, env, road


def emergency_brake(seed: int, driver: str, render: bool, rng: np.random.Generator,
                    variant: int) -> Scene:
    lanes, density, env, road = _multi_lane(seed, render, rng, (0.5, 0.9))
    lane_id = int(rng.integers(lanes))
    template = _place_ego(env, lane_id, 25.0)
    params = ExpertParams(target_speed=float(rng.uniform(25.0, 28.0)),
                          time_wanted=float(rng.uniform(1.5, 1.9)), politeness=0.1,
                          lane_change=False)
    ego = install_ego(env, template, driver, params)
    _clear_lane(road, ego, lane_id, behind=40.0, ahead=250.0)
    lane = road.network.get_lane(ego.lane_index)
    s_lead = float(ego.position[0] + rng.uniform(35.0, 50.0))
    full_stop = bool(rng.uniform() < 0.6)
    lead = BrakingVehicle(road, lane.position(s_lead, 0.0), lane.heading_at(s_lead), 24.0,
                          target_speed=float(rng.uniform(22.0, 25.0)),
                          brake_at=float(rng.uniform(6.0, 18.0)),
                          decel=float(rng.uniform(4.5, 7.0)), hold=float(rng.uniform(1.5, 4.0)),
                          stop_speed=0.0 if full_stop else float(rng.uniform(2.0, 6.0)))
    road.vehicles.append(lead)
    base_tick, _ = _treadmill(road, ego, lanes, density, seed, rng, behind=0.05)
    released_at: list[float] = []

    def tick(t: float) -> None:
        base_tick(t)
        if lead.released and not released_at:
            released_at.append(t)
        if released_at and t >= released_at[0] + 3.0 and hasattr(ego, "enable_lane_change"):
            ego.enable_lane_change = lanes > 1  # the event is over: drive on as usual

    return Scene("emergency_brake", env, road, ego, destination=f"{lanes}-lane highway",
                 tick=tick,
                 info={"lanes": lanes, "density": round(density, 3),
                       "brake_at_s": round(lead.brake_at, 2), "brake_decel": round(lead.decel, 2),
                       "full_stop": full_stop})


def cut_in(seed: int, driver: str, render: bool, rng: np.random.Generator,
           variant: int) -> Scene:
    lanes, density, env, road = _multi_lane(seed, render, rng, (0.5, 0.9))
    lane_id = int(rng.integers(lanes))
    side = [k for k in (lane_id - 1, lane_id + 1) if 0 <= k < lanes]
    from_lane = int(side[variant % len(side)]) if len(side) > 1 else side[0]
    template = _place_ego(env, lane_id, 25.0)
    params = ExpertParams(target_speed=float(rng.uniform(26.0, 29.0)),
                          time_wanted=float(rng.uniform(1.4, 1.8)), politeness=0.1,
                          lane_change=False)
    ego = install_ego(env, template, driver, params)
    _clear_lane(road, ego, lane_id, behind=40.0, ahead=250.0)
    s_cut = float(ego.position[0] + rng.uniform(40.0, 70.0))
    _clear_lane(road, ego, from_lane, behind=s_cut - ego.position[0] - 25.0,
                ahead=s_cut - ego.position[0] + 60.0)
    lane = road.network.get_lane(("0", "1", from_lane))
    speed = float(rng.uniform(20.0, 24.0))
    cutter = CutInVehicle(road, lane.position(s_cut, 0.0), lane.heading_at(s_cut), speed,
                          target_speed=speed, victim=ego, gap=float(rng.uniform(12.0, 20.0)))
    road.vehicles.append(cutter)
    base_tick, _ = _treadmill(road, ego, lanes, density, seed, rng, behind=0.05)

    def tick(t: float) -> None:
        base_tick(t)
        if cutter.event_t is not None and t >= cutter.event_t + 5.0 and hasattr(
                ego, "enable_lane_change"):
            ego.enable_lane_change = True  # the event is over: drive on as usual

    side_name = "left" if from_lane < lane_id else "right"
    return Scene("cut_in", env, road, ego, destination=f"{lanes}-lane highway", tick=tick,
                 info={"lanes": lanes, "density": round(density, 3),
                       "cut_in_from": side_name, "cut_in_gap_m": round(cutter.gap, 1)})


def overtaking(seed: int, driver: str, render: bool, rng: np.random.Generator,
               variant: int) -> Scene:
    lanes, density, env, road = _multi_lane(seed, render, rng, (0.4, 0.7))
    lane_id = int(rng.integers(1, lanes))  # a lane with one to its left to overtake in
    template = _place_ego(env, lane_id, 25.0)
    params = ExpertParams(target_speed=float(rng.uniform(26.0, 29.0)), time_wanted=1.5,
                          politeness=0.1, lane_change_min_gain=0.2)
    ego = install_ego(env, template, driver, params)
    if hasattr(ego, "lane_plan"):
        ego.lane_plan, ego.lane_plan_road = ((0.0, lane_id),), ("0", "1")
    _clear_lane(road, ego, lane_id, behind=40.0, ahead=250.0)
    base_tick, spawn_rng = _treadmill(road, ego, lanes, density, seed, rng)
    slow: list[IDMVehicle] = []

    def add_slow(ds: float) -> None:
        v = _spawn_straight(road, ego, spawn_rng, lanes, ds, rng, lane_id=lane_id)
        if v is None:
            return
        if spawn_rng.uniform() < 0.5:
            make_truck(v, rng)
        v.target_speed = v.speed = float(spawn_rng.uniform(12.0, 18.0))
        v.enable_lane_change = False
        slow.append(v)

    add_slow(float(rng.uniform(60.0, 100.0)))

    def tick(t: float) -> None:
        base_tick(t)
        ahead = [v for v in slow if v in road.vehicles and v.position[0] > ego.position[0]]
        if not ahead:
            add_slow(float(spawn_rng.uniform(200.0, 300.0)))

    return Scene("overtaking", env, road, ego, destination=f"{lanes}-lane highway", tick=tick,
                 info={"lanes": lanes, "density": round(density, 3), "route_lane": lane_id})
