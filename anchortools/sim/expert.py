"""The expert driver: highway-env's IDM + MOBIL model with a predictive yielding layer.

highway-env's own :class:`~highway_env.vehicle.behavior.IDMVehicle` follows its lane with IDM
(longitudinal) and changes lanes with MOBIL (lateral), but it only reacts to vehicles *on its
own lane*: at a roundabout entry or a merge it drives into crossing traffic. The expert adds a
conflict check on top: every decision step it predicts its own path (along its lanes and route)
and the paths of nearby road users a few seconds ahead at constant speed; if an inflated box of
itself would meet one of them, and that user is not behind it, it yields: IDM towards a virtual
stopped car placed just before the predicted conflict point. Larger time headway and a route
aware target speed keep it conservative. ``reckless`` switches every safety term off (used to
test that crashed episodes are dropped).

Importing this module imports highway-env (the ``sim`` extra).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env import utils
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

__all__ = ["EXPERTS", "ExpertParams", "ExpertVehicle", "make_ego", "predict_path"]

#: Ego drivers: ``expert`` (ours), ``idm`` (highway-env's plain IDMVehicle), ``reckless``.
EXPERTS = ("expert", "idm", "reckless")


@dataclass(frozen=True)
class ExpertParams:
    """Tuning of the expert for one scenario (SI units).

    Attributes:
        target_speed: cruise speed; the lane's speed limit still caps it.
        time_wanted: IDM time headway.
        distance_wanted: IDM jam distance, centre to centre.
        comfort_acc_max / comfort_acc_min: IDM comfortable acceleration / braking.
        politeness: MOBIL politeness factor.
        lane_change_min_gain: MOBIL acceleration gain that justifies a lane change.
        lane_change: whether MOBIL lane changes are enabled.
        yield_horizon: seconds of path prediction for the conflict check (0 disables it).
        yield_radius: only road users within this distance are checked.
        creep_speed_ratio: the ego's own path is predicted at no less than this share of its
            target speed, so that from a stop it only moves off when moving off is safe.
        plan_lookahead: a lane the route requires this far ahead is one the expert moves to
            (see :class:`ExpertVehicle`'s lane plan).
        plan_braking_imposed: the hardest braking (m/s², positive) a lane change the route
            requires may impose on the new follower (MOBIL's safety criterion).
    """

    target_speed: float = 28.0
    time_wanted: float = 1.8
    distance_wanted: float = 10.0
    comfort_acc_max: float = 2.5
    comfort_acc_min: float = -4.0
    politeness: float = 0.3
    lane_change_min_gain: float = 0.3
    lane_change: bool = True
    yield_horizon: float = 3.0
    yield_radius: float = 60.0
    creep_speed_ratio: float = 0.5
    plan_lookahead: float = 70.0
    plan_braking_imposed: float = 2.5


def _lateral_decay(t: float) -> float:
    """Share of the current lateral offset left after ``t`` seconds of lane keeping."""
    return max(0.0, 1.0 - t / 1.5)


def predict_path(
    vehicle: Vehicle, road: Road, times: np.ndarray, speed: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 2) and headings (n,) of ``vehicle`` at ``times`` (simulator frame).

    Controlled vehicles are advanced along their target lane and then their route's next lanes
    at constant ``speed`` (default: their own); anything else moves straight at constant
    velocity.
    """
    v = float(vehicle.speed if speed is None else speed)
    n = len(times)
    pos = np.empty((n, 2))
    head = np.empty(n)
    if not isinstance(vehicle, ControlledVehicle) or vehicle.target_lane_index is None:
        d = np.array([np.cos(vehicle.heading), np.sin(vehicle.heading)])
        pos[:] = vehicle.position[None, :] + v * times[:, None] * d[None, :]
        head[:] = vehicle.heading
        return pos, head
    net = road.network
    index = vehicle.target_lane_index
    lane = net.get_lane(index)
    s0, lat0 = lane.local_coordinates(vehicle.position)
    route = list(vehicle.route) if vehicle.route else None
    offset = 0.0  # path length of the lanes already left behind
    for k, t in enumerate(times):
        s = s0 + v * float(t) - offset
        while s > lane.length:
            nxt = net.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
            if nxt == index:
                break  # end of the network: extrapolate along the last lane
            s -= lane.length
            offset += lane.length
            index, lane = nxt, net.get_lane(nxt)
        pos[k] = lane.position(s, lat0 * _lateral_decay(float(t)))
        head[k] = lane.heading_at(s)
    return pos, head


class ExpertVehicle(IDMVehicle):
    """IDM + MOBIL with predictive yielding (see the module docstring).

    On a straight multi-lane road the expert can follow a **lane plan**, the lanes its route
    asks for: ``lane_plan`` is a sorted sequence of ``(s, lane_id)``, "from arc length ``s`` of
    the current road on, be in lane ``lane_id``". Within ``plan_lookahead`` metres before such
    a point (and up to 150 m after it, if it has not made it yet) the plan is strict: the expert
    changes one lane at a time towards the planned lane as soon as that is safe for the new
    follower, and makes no discretionary change away from it. Elsewhere the planned lane is a
    preference: MOBIL overtakes as usual, and the expert returns to the planned lane once that
    costs it no acceleration.
    """

    # Set by highway-env's vehicle classes (untyped); declared here for the type checker.
    speed: float
    timer: float
    target_lane_index: tuple[str, str, int] | None

    def __init__(self, *args, params: ExpertParams | None = None, reckless: bool = False,
                 **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.params = params or ExpertParams()
        self.reckless = reckless
        self.yielding_to: int | None = None  # id() of the road user yielded to, for logs
        self.lane_plan: tuple[tuple[float, int], ...] | None = None
        self.lane_plan_road: tuple[str, str] | None = None  # the road the plan is on
        self.plan_blocked_by: Vehicle | None = None  # the car whose gap is too short to enter
        p = self.params
        # IDMVehicle reads these through ``self.``: instance attributes tune this vehicle only.
        self.TIME_WANTED = p.time_wanted
        self.DISTANCE_WANTED = p.distance_wanted
        self.COMFORT_ACC_MAX = p.comfort_acc_max
        self.COMFORT_ACC_MIN = p.comfort_acc_min
        self.POLITENESS = p.politeness
        self.LANE_CHANGE_MIN_ACC_GAIN = p.lane_change_min_gain
        self.enable_lane_change = p.lane_change
        self.target_speed = p.target_speed
        self.DELTA = 4.0
        if reckless:
            self.target_speed = self.MAX_SPEED
            self.COMFORT_ACC_MAX = self.ACC_MAX
            self.LANE_CHANGE_MAX_BRAKING_IMPOSED = 1e9

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if self.reckless and ego_vehicle is self:
            front_vehicle = None  # ignores whoever is ahead
        return super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        super().act()  # IDM + MOBIL: sets self.action
        blocker = self.plan_blocked_by
        if (blocker is not None and self.lane_index == self.target_lane_index
                and blocker in self.road.vehicles and self.speed > blocker.speed - 2.0
                and self.lane_distance_to(blocker) > -5.0):
            # the route needs the next lane and its gap is too short: drop back behind the car
            self.action["acceleration"] = float(min(self.action["acceleration"], -1.0))
        if self.reckless or self.params.yield_horizon <= 0:
            return
        a_yield = self._yield_acceleration()
        if a_yield is not None and a_yield < self.action["acceleration"]:
            self.action["acceleration"] = float(max(a_yield, -self.ACC_MAX))

    def step(self, dt: float) -> None:
        # highway-env pushes two vehicles apart when their boxes would meet in the next step
        # (``impact``): for the ego that is a teleport of up to ~0.5 m, no motion a car makes.
        # The ego ignores the push; boxes that really meet still crash it (and the episode is
        # dropped).
        self.impact = None
        # highway-env's vehicles may brake through zero (Vehicle.MIN_SPEED = -40) and then
        # reverse: an expert stops, it never backs up.
        if not self.crashed and self.speed + self.action["acceleration"] * dt < 0.0:
            self.action["acceleration"] = -self.speed / dt
        super().step(dt)
        self.speed = max(self.speed, 0.0)

    # -- lane plan --------------------------------------------------------------------------

    def planned_lane(self) -> tuple[int | None, bool]:
        """The lane the plan asks for now (looking ``plan_lookahead`` ahead) and whether the
        plan is strict here; ``(None, False)`` without a plan."""
        if not self.lane_plan or self.lane_index is None:
            return None, False
        if self.lane_plan_road is not None and self.lane_index[:2] != self.lane_plan_road:
            return None, False
        s = float(self.lane.local_coordinates(self.position)[0])
        ahead = s + self.params.plan_lookahead
        want, strict = None, False
        for s_at, lane_id in self.lane_plan:
            if s_at > ahead:
                break
            want, strict = int(lane_id), s - 150.0 < s_at
        return want, strict

    def change_lane_policy(self) -> None:
        if self.planned_lane()[0] is None or self.lane_index != self.target_lane_index:
            super().change_lane_policy()
            return
        if not utils.do_every(self.LANE_CHANGE_DELAY, self.timer):
            return
        self.timer = 0
        if abs(self.speed) < 1:
            return
        want, strict = self.planned_lane()
        current = self.lane_index[2]
        if want is not None and want != current:
            toward = (*self.lane_index[:2], current + int(np.sign(want - current)))
            if self._plan_change_ok(toward, strict):
                self.target_lane_index = toward
                return
        else:
            self.plan_blocked_by = None
        for lane_index in self.road.network.side_lanes(self.lane_index):
            if strict and want is not None and abs(lane_index[2] - want) > abs(current - want):
                continue  # the route needs the other way
            if want is not None and lane_index[2] == want:
                continue  # judged above
            if not self.road.network.get_lane(lane_index).is_reachable_from(self.position):
                continue
            if self.mobil(lane_index):
                self.target_lane_index = lane_index
                return

    def _plan_change_ok(self, lane_index, strict: bool) -> bool:
        """A lane change towards the planned lane. Strict: gap acceptance (each gap, bumper to
        bumper, at least 5 m + 0.5 s of the rear car's speed + the distance to shed a closing
        speed at 3 m/s²); while the gap ahead is too short the expert drops back
        (``plan_blocked_by``). Preference: safe for the new follower (MOBIL's criterion) and
        no loss of acceleration for the ego."""
        self.plan_blocked_by = None
        if not self.road.network.get_lane(lane_index).is_reachable_from(self.position):
            return False
        new_preceding, new_following = self.road.neighbour_vehicles(self, lane_index)
        if strict:
            def enough(rear: Vehicle, front: Vehicle) -> bool:
                gap = rear.lane_distance_to(front) - 0.5 * (rear.LENGTH + front.LENGTH)
                closing = max(0.0, rear.speed - front.speed)
                return gap >= 5.0 + 0.5 * rear.speed + closing ** 2 / 6.0

            if new_following is not None and not enough(new_following, self):
                return False
            if new_preceding is not None and not enough(self, new_preceding):
                self.plan_blocked_by = new_preceding
                return False
            return True
        if new_following is not None:
            a_follow = self.acceleration(ego_vehicle=new_following, front_vehicle=self)
            if a_follow < -self.params.plan_braking_imposed:
                return False
        a_new = self.acceleration(ego_vehicle=self, front_vehicle=new_preceding)
        old_preceding, _ = self.road.neighbour_vehicles(self)
        a_old = self.acceleration(ego_vehicle=self, front_vehicle=old_preceding)
        return a_new >= a_old - 0.05

    # -- yielding ---------------------------------------------------------------------------

    def _cruise_speed(self) -> float:
        v0 = self.target_speed
        if self.lane is not None and self.lane.speed_limit is not None:
            v0 = min(v0, self.lane.speed_limit)
        return max(v0, 0.1)

    def _is_car_following(self, other: Vehicle) -> bool:
        """Ahead in the same lane and heading the same way: IDM already handles it."""
        if getattr(other, "lane_index", None) != self.lane_index:
            return False
        dh = abs(utils.wrap_to_pi(other.heading - self.heading))
        return dh < np.radians(20) and self.front_distance_to(other) > 0

    def _yield_acceleration(self) -> float | None:
        p = self.params
        dt = 0.25
        times = np.arange(dt, p.yield_horizon + 1e-9, dt)
        v_pred = max(self.speed, p.creep_speed_ratio * self._cruise_speed())
        ego_pos, ego_head = predict_path(self, self.road, times, speed=v_pred)
        first: tuple[float, Vehicle] | None = None
        for other in self.road.vehicles + self.road.objects:
            if other is self or not getattr(other, "collidable", True):
                continue
            if np.linalg.norm(other.position - self.position) > p.yield_radius:
                continue
            if self.front_distance_to(other) < -0.5 * self.LENGTH:
                continue  # behind us: theirs to avoid
            if getattr(other, "is_yielding", False) or self._is_car_following(other):
                continue
            o_pos, o_head = predict_path(other, self.road, times)
            near = np.linalg.norm(o_pos - ego_pos, axis=1) < (self.diagonal + other.diagonal)
            for k in np.flatnonzero(near):
                a = (ego_pos[k], 1.3 * self.LENGTH, 1.15 * self.WIDTH, ego_head[k])
                b = (o_pos[k], 1.3 * other.LENGTH, 1.15 * other.WIDTH, o_head[k])
                if utils.rotated_rectangles_intersect(a, b):
                    if first is None or times[k] < first[0]:
                        first = (float(times[k]), other)
                    break
        if first is None:
            self.yielding_to = None
            return None
        t_c, other = first
        self.yielding_to = id(other)
        # A stopped virtual car just before where we would be at the conflict time.
        gap = v_pred * t_c - 0.5 * self.LENGTH - 2.0
        v = max(self.speed, 0.0)
        if gap <= 0.5:
            return -self.ACC_MAX if v > 0.5 else -self.COMFORT_ACC_MAX
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        s_star = 2.0 + v * self.TIME_WANTED + v * v / (2.0 * np.sqrt(ab))
        free = 1.0 - (v / self._cruise_speed()) ** self.DELTA
        return float(self.COMFORT_ACC_MAX * (free - (s_star / gap) ** 2))


def make_ego(kind: str, template: Vehicle, params: ExpertParams) -> Vehicle:
    """The ego that replaces the environment's ``template`` vehicle (same state and route).

    Args:
        kind: one of :data:`EXPERTS`.
        template: the vehicle the environment created for the agent.
        params: the scenario's expert tuning.
    """
    common = dict(
        heading=template.heading,
        speed=template.speed,
        target_lane_index=getattr(template, "target_lane_index", None),
        route=getattr(template, "route", None),
    )
    if kind == "idm":
        ego = IDMVehicle(template.road, template.position, target_speed=params.target_speed,
                         enable_lane_change=params.lane_change, **common)
    elif kind in ("expert", "reckless"):
        ego = ExpertVehicle(template.road, template.position, params=params,
                            reckless=kind == "reckless", **common)
    else:
        raise ValueError(f"unknown ego driver {kind!r} (choose from {', '.join(EXPERTS)})")
    ego.timer = 0.0
    ego.check_collisions = True
    return ego
