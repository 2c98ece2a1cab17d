"""drive's scores and controller on their own (no simulator): Bench2Drive's definitions held to
independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from anchortools.drive.controller import Gains, PlanController, aim_point, plan_speed
from anchortools.drive.scoring import (
    ENDS_ROUTE,
    PENALTIES,
    CollisionCounter,
    Infraction,
    RouteProgress,
    comfort_score,
    driving_score,
    efficiency_pct,
    mean_ci,
    wilson_ci,
)


def test_driving_score_multiplies_the_coefficients():
    infs = [Infraction("collision_vehicle", 3.0), Infraction("scenario_timeout", 9.0)]
    s = driving_score(0.5, infs)
    assert s["penalty"] == pytest.approx(0.6 * 0.7)
    assert s["ds"] == pytest.approx(0.5 * 0.6 * 0.7)
    assert not s["success"]
    assert driving_score(1.0, [])["success"]
    # a route-ending infraction has no coefficient, but it is not a success
    blocked = driving_score(0.4, [Infraction("agent_blocked", 5.0)])
    assert blocked["ds"] == pytest.approx(0.4) and not blocked["success"]
    assert PENALTIES["collision_vehicle"] == 0.6 and PENALTIES["collision_static"] == 0.65


def test_collision_counted_once_per_crash():
    cc = CollisionCounter(hold_s=2.0)
    # 0.05 s steps of contact with car 7 for one second: one collision
    new = [cc.contact(0.05 * k, "car 7") for k in range(20)]
    assert sum(x is not None for x in new) == 1
    # another road user is another collision; car 7 again after a clear 3 s is a new crash
    assert cc.contact(1.2, "car 9") is not None
    assert cc.contact(4.5, "car 7") is not None
    assert [e.kind for e in cc.events] == ["collision_vehicle"] * 3
    assert driving_score(1.0, cc.events)["penalty"] == pytest.approx(0.6**3)


def test_route_completion_of_a_partial_route():
    # an L-shaped route: 100 m east, then 50 m north (150 m)
    pts = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0]])
    rp = RouteProgress(pts)
    assert rp.length == pytest.approx(150.0)
    for x in np.arange(0.0, 100.0, 1.0):  # drive east 1.5 m right of the route
        rc, dist = rp.update((x, -1.5))
        assert dist == pytest.approx(1.5)
    for y in np.arange(0.0, 21.0, 1.0):  # then 20 m north
        rc, _ = rp.update((101.0, y))
    assert rc == pytest.approx(120.0 / 150.0)
    # progress never goes back, and cannot jump to a far part of the route
    assert rp.update((0.0, 0.0))[0] == pytest.approx(120.0 / 150.0)
    fresh = RouteProgress(pts)
    assert fresh.update((100.0, 50.0))[0] == 0.0  # 150 m away in one step: refused


def _frames(speed: np.ndarray, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.concatenate([[0.0], np.cumsum(speed[:-1] * dt)])
    return x, np.zeros_like(x), np.zeros_like(x)


def test_comfort_bounds_after_the_filter():
    # constant 15 m/s: every segment passes
    x, y, yaw = _frames(np.full(100, 15.0))
    assert comfort_score(x, y, yaw) == 1.0
    # braking at 6 m/s^2 from the start of the 3rd segment on: lon_acc < -4.05 there
    v = np.concatenate([np.full(40, 20.0), 20.0 - 6.0 * 0.1 * np.arange(1, 21), np.zeros(40)])
    x, y, yaw = _frames(np.maximum(v, 0.0))
    score = comfort_score(x, y, yaw)
    assert 0.0 < score < 1.0
    assert score == pytest.approx(4 / 5)  # 100 frames = 5 segments, the braking one fails
    # a 10 s circle at 10 m/s: yaw rate 0.628 rad/s (< 0.95), lateral acc 6.28 (> 4.89)
    t = np.arange(100) * 0.1
    r, w = 10.0 / (2 * np.pi / 10.0), 2 * np.pi / 10.0
    assert comfort_score(r * np.sin(w * t), r * (1 - np.cos(w * t)), w * t) == 0.0
    assert comfort_score(*_frames(np.full(19, 1.0))) is None


def test_efficiency_and_intervals():
    ego = np.array([10.0, 10.0, 20.0, 30.0])
    sur = np.array([20.0, np.nan, 20.0, 20.0])  # the second step had no traffic around
    assert efficiency_pct(ego, sur) == pytest.approx(100.0 * 20.0 / 20.0)
    assert efficiency_pct(ego, np.full(4, np.nan)) is None
    assert efficiency_pct(np.full(3, 30.0), np.full(3, 1.0)) is None  # 3000 %: ignored
    from scipy import stats

    vals = [0.2, 0.5, 0.9, None, 0.4]
    m = mean_ci(vals)
    v = np.array([0.2, 0.5, 0.9, 0.4])
    lo, hi = stats.t.interval(0.95, len(v) - 1, loc=v.mean(), scale=stats.sem(v))
    assert m["n"] == 4 and m["mean"] == pytest.approx(v.mean())
    assert m["ci95"] == pytest.approx((hi - lo) / 2)
    w = wilson_ci(9, 10)
    assert w["rate"] == 0.9 and w["lo"] < 0.9 < w["hi"] <= 1.0
    assert w["lo"] == pytest.approx(0.5958, abs=1e-3)  # the Wilson interval of 9/10


def test_plan_speed_and_aim_point():
    dt = 0.25
    plan = np.stack([np.arange(1, 11) * dt * 8.0, np.zeros(10)], 1)  # 8 m/s straight
    assert plan_speed(plan, dt, 0.0, 1.0) == pytest.approx(8.0)
    assert plan_speed(plan, dt, 0.3, 1.0) == pytest.approx(8.0)
    stop = np.full((10, 2), 0.0)
    assert plan_speed(stop, dt, 0.0, 1.0) == 0.0
    p = aim_point(plan, 5.0)
    assert p == pytest.approx([5.0, 0.0])
    # shorter than the look-ahead: extended along its last direction
    assert aim_point(plan[:2], 10.0) == pytest.approx([10.0, 0.0])


def _bicycle(steer: float, speed: float, heading: float, length: float = 5.0, dt: float = 0.05):
    """highway-env's kinematics (REP-103 signs): velocity direction and heading change."""
    beta = math.atan(0.5 * math.tan(steer))
    return beta, speed * math.sin(beta) / (length / 2) * dt


def test_controller_tracks_a_lane_and_a_speed():
    ctl = PlanController(Gains(), length=5.0)
    x, y, yaw, v, dt = 0.0, 2.0, 0.0, 10.0, 0.05  # 2 m left of a straight lane along y = 0
    ys, speeds = [], []
    for _ in range(200):  # 10 s; the plan: the lane at 15 m/s
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.stack([x + np.arange(1, 11) * 0.25 * 15.0, np.zeros(10)], 1)
        ego = np.stack([c * (world[:, 0] - x) + s * (world[:, 1] - y),
                        -s * (world[:, 0] - x) + c * (world[:, 1] - y)], 1)
        steer = ctl.steering(ego, v)
        acc = ctl.acceleration(15.0, v)
        beta, dyaw = _bicycle(steer, v, yaw)
        x += v * math.cos(yaw + beta) * dt
        y += v * math.sin(yaw + beta) * dt
        yaw += dyaw
        v += acc * dt
        ys.append(y)
        speeds.append(v)
    ys = np.array(ys)
    assert abs(ys[-40:]).max() < 0.05  # converged onto the lane
    assert ys.min() > -0.5  # without a large overshoot
    assert abs(speeds[-1] - 15.0) < 0.2
    assert max(speeds) < 16.0
    # a stopping plan brakes, never beyond the braking limit
    a = ctl.acceleration(0.0, 10.0)
    assert -Gains().brake_max <= a < 0


def test_an_invalid_plan_ends_the_route_without_a_coefficient() -> None:
    """A planner that returns a non-finite plan ends its route where it failed: DS is the route
    completion so far (no coefficient, like off-road), and the episode is no success."""
    assert "invalid_plan" in ENDS_ROUTE
    inf = Infraction("invalid_plan", 3.0, "the planner returned a non-finite trajectory")
    assert inf.penalty == 1.0
    got = driving_score(0.4, [inf])
    assert got["ds"] == pytest.approx(0.4) and not got["success"]
    assert not driving_score(1.0, [inf])["success"]
