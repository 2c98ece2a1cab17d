"""Dream rollouts, instructions and safety rules, against independent computations."""

from __future__ import annotations

import numpy as np
import pytest

from anchortools.dataset import safety
from anchortools.dataset.dream import (
    Limits,
    lateral_offset,
    reference_polyline,
    rollout,
    rollout_loop,
    speed_profile_from_future,
)
from anchortools.dataset.instructions import make_dreams
from anchortools.dataset.scene import CATEGORIES, empty_scene, path_coordinates
from anchortools.dataset.seeding import sample_keys
from anchortools.dataset.split import parse_split

STEPS, DT = 10, 0.25


def _curved_paths(n: int, rng: np.random.Generator, p: int = 20) -> np.ndarray:
    curv = rng.uniform(-0.05, 0.05, n)
    th = curv[:, None] * np.arange(1, p + 1)
    return np.stack([np.cumsum(np.cos(th), 1), np.cumsum(np.sin(th), 1)], -1)


def test_vectorised_rollout_equals_per_sample_loop() -> None:
    rng = np.random.default_rng(1)
    n = 40
    ref = reference_polyline(_curved_paths(n, rng), 120)
    v0 = rng.uniform(0, 20, n)
    v_ref = rng.uniform(0, 25, (n, STEPS * 5))
    args = (ref, v_ref, v0, rng.uniform(-2, 2, n), rng.uniform(-0.2, 0.2, n), STEPS, DT)
    a, b = rollout(*args), rollout_loop(*args)
    for name in ("traj", "yaw", "speed", "accel", "lat_accel"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-9)


def test_rollout_respects_comfort_bounds_and_kinematics() -> None:
    rng = np.random.default_rng(2)
    n = 200
    lim = Limits()
    ref = lateral_offset(
        reference_polyline(_curved_paths(n, rng), 150),
        rng.choice([-3.5, 3.5], n),
        np.zeros(n),
        np.full(n, 8.0),
    )
    v0 = rng.uniform(0, 25, n)
    ro = rollout(ref, rng.uniform(0, 30, n), v0, np.zeros(n), np.zeros(n), 20, DT, lim)
    assert (ro.accel >= -lim.a_brake - 1e-9).all() and (ro.accel <= lim.a_accel + 1e-9).all()
    assert (np.abs(ro.lat_accel) <= lim.a_lat + 1e-6).all()
    assert (ro.speed >= 0).all()
    # sampled accelerations change at most jerk * dt between samples (a stop may release it)
    da = np.diff(np.concatenate([np.zeros((n, 1)), ro.accel], 1), axis=1)
    moving = ro.speed[:, :] > 0.05
    assert (np.abs(da)[moving] <= lim.jerk * DT + lim.a_brake * 0 + 1e-6).mean() > 0.99
    # positions agree with the speeds (trapezoid of the sampled speeds, float64 independent)
    step = np.linalg.norm(
        np.diff(np.concatenate([np.zeros((n, 1, 2)), ro.traj], 1), axis=1), axis=2
    )
    vs = np.concatenate([v0[:, None], ro.speed], 1)
    trap = 0.5 * (vs[:, 1:] + vs[:, :-1]) * DT
    assert np.abs(step - trap).max() < 0.35


def test_reference_polyline_spacing_and_shape() -> None:
    rng = np.random.default_rng(3)
    path = _curved_paths(10, rng)
    ref = reference_polyline(path, 60)
    seg = np.linalg.norm(np.diff(ref, axis=1), axis=2)
    np.testing.assert_allclose(seg[:, :15], 1.0, atol=2e-3)  # chords of a gentle arc
    np.testing.assert_allclose(ref[:, 0], 0.0)
    np.testing.assert_allclose(ref[:, 20], path[:, 19], atol=0.05)
    # a stationary path becomes the +x axis
    still = reference_polyline(np.zeros((1, 20, 2)), 5)
    np.testing.assert_allclose(still[0], np.stack([np.arange(5.0), np.zeros(5)], 1))


def test_speed_profile_from_future_matches_constant_acceleration() -> None:
    t = (np.arange(STEPS) + 1) * DT
    v0, a = 10.0, -2.0
    fut = np.stack([v0 * t + 0.5 * a * t * t, np.zeros(STEPS)], -1)[None]
    prof = speed_profile_from_future(fut, np.array([v0]), DT, STEPS * 5, DT / 5)
    ts = (np.arange(STEPS * 5) + 1) * DT / 5
    inside = ts <= (STEPS - 0.5) * DT
    np.testing.assert_allclose(prof[0, inside], v0 + a * ts[inside], atol=1e-9)


def _polygon(cx: float, cy: float, h: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    u = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]]) * [length, width]
    return np.stack([cx + c * u[:, 0] - s * u[:, 1], cy + s * u[:, 0] + c * u[:, 1]], 1)


def _inside(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    ok = np.ones(len(pts), bool)
    for i in range(4):
        a, b = poly[i], poly[(i + 1) % 4]
        ok &= (b[0] - a[0]) * (pts[:, 1] - a[1]) - (b[1] - a[1]) * (pts[:, 0] - a[0]) <= 1e-9
    return ok


def test_boxes_overlap_matches_point_sampling() -> None:
    rng = np.random.default_rng(4)
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 41)), -1)
    grid = grid.reshape(-1, 2)
    agree = 0
    for _ in range(300):
        a = (
            *rng.uniform(-1, 1, 2),
            rng.uniform(-np.pi, np.pi),
            rng.uniform(1, 5),
            rng.uniform(1, 2),
        )
        b = (
            *rng.uniform(-5, 5, 2),
            rng.uniform(-np.pi, np.pi),
            rng.uniform(1, 5),
            rng.uniform(1, 2),
        )
        pa_, pb = _polygon(*a), _polygon(*b)

        # dense points of each box tested inside the other (clockwise polygons)
        def pts(box: tuple) -> np.ndarray:
            c, s = np.cos(box[2]), np.sin(box[2])
            u = grid * [box[3], box[4]]
            return np.stack(
                [box[0] + c * u[:, 0] - s * u[:, 1], box[1] + s * u[:, 0] + c * u[:, 1]], 1
            )

        sampled = _inside(pts(a), pb).any() or _inside(pts(b), pa_).any()
        got = bool(
            safety.boxes_overlap(
                np.array(a[:2]), a[2], a[3], a[4], np.array(b[:2]), b[2], b[3], b[4]
            )
        )
        agree += got == sampled
    assert agree >= 297  # sampling can miss slivers thinner than its grid


def _scene_with(n: int, agents: list[tuple[float, float, float, float, str]]) -> object:
    """Scene of n identical samples; agents (x, y, vx, vy, category) move at constant velocity."""
    sc = empty_scene(n, max(len(agents), 1), STEPS)
    sc.has_log[:] = True
    t = (np.arange(STEPS) + 1) * DT
    for j, (x, y, vx, vy, cat) in enumerate(agents):
        cid = CATEGORIES.index(cat)
        size = (0.6, 0.6) if cat == "pedestrian" else (4.6, 1.9)
        sc.agents[:, j] = [x, y, np.arctan2(vy, vx) if vx or vy else 0.0, vx, vy, *size, cid]
        sc.mask[:, j] = True
        sc.future[:, j, :, 0] = x + vx * t
        sc.future[:, j, :, 1] = y + vy * t
        sc.future_heading[:, j] = sc.agents[0, j, 2]
    return sc


def _dreams(n: int, v0: float, agents: list, seed: int = 0):
    keys = sample_keys([f"s{i}" for i in range(n)], seed)
    t = (np.arange(STEPS) + 1) * DT
    fut = np.repeat(np.stack([v0 * t, np.zeros(STEPS)], -1)[None], n, 0)
    path = np.repeat(np.stack([np.arange(1.0, 21.0), np.zeros(20)], -1)[None], n, 0)
    sc = _scene_with(n, agents)
    d = make_dreams(
        keys,
        fut,
        path,
        np.full(n, v0),
        np.zeros(n),
        np.zeros(n),
        sc,
        STEPS,
        DT,
        np.full(n, 130 / 3.6),
    )
    return d, sc, fut


def _feasible_stop_speed(v0: float, lim: Limits, horizon: float) -> float:
    """Lowest speed reachable in the horizon from a = 0 with the jerk ramp (float64)."""
    t_ramp = lim.a_brake / lim.jerk
    if horizon <= t_ramp:
        return max(v0 - 0.5 * lim.jerk * horizon**2, 0.0)
    return max(v0 - 0.5 * lim.a_brake * t_ramp - lim.a_brake * (horizon - t_ramp), 0.0)


@pytest.mark.parametrize("v0", [3.0, 7.0, 12.0])
def test_each_instruction_is_carried_out(v0: float) -> None:
    n = 400
    d, _, _ = _dreams(n, v0, [])
    lim = Limits()
    cat = d.category
    assert {"target_speed", "stop", "faster", "route"} <= set(cat)
    end_v = d.rollout.speed[:, -1]
    horizon = STEPS * DT
    # stop: ends near zero speed where the horizon allows it
    stop = cat == "stop"
    if _feasible_stop_speed(v0, lim, horizon) == 0.0:
        assert (end_v[stop] < 0.3).all()
    else:
        assert (end_v[stop] <= _feasible_stop_speed(v0, lim, horizon) + 0.5).all()
    # target speed: reached within tolerance when the change fits the horizon comfortably
    ts = cat == "target_speed"
    need = d.target_speed[ts] - v0
    fits = np.where(
        need > 0, need < 0.5 * lim.a_accel * horizon, -need < 0.5 * lim.a_brake * horizon
    )
    assert fits.any()
    err = np.abs(end_v[ts] - d.target_speed[ts])
    assert (err[fits] < 0.25 * np.abs(need[fits]) + 0.6).all()
    # the prompt carries the requested number
    for i in np.nonzero(ts)[0]:
        assert f"{int(d.target_speed[i])} m/s" in d.text[i]
    assert (end_v[cat == "faster"] > v0 + 1.0).all()
    if (cat == "slower").any():
        assert (end_v[cat == "slower"] < v0 - 0.3).all()
    # route: follows the expert
    route = cat == "route"
    t = (np.arange(STEPS) + 1) * DT
    assert np.abs(d.rollout.traj[route] - np.stack([v0 * t, 0 * t], -1)).max() < 0.5


def test_lane_change_ends_a_lane_aside_with_the_stated_numbers() -> None:
    n = 600
    d, _, _ = _dreams(n, 12.0, [])
    lc = np.nonzero(d.category == "lane_change")[0]
    assert len(lc) > 20
    for i in lc:
        side = "left" if d.offset[i] > 0 else "right"
        assert (
            f"In {int(d.start[i])} meters" in d.text[i] or f"{int(d.start[i])} meters" in d.text[i]
        )
        assert side in d.text[i] and f"{int(d.transition[i])} meters" in d.text[i]
        assert d.start[i] + d.transition[i] <= 0.8 * 12.0 * STEPS * DT + 1e-9
    lateral = d.rollout.traj[lc, -1, 1]
    np.testing.assert_allclose(np.abs(lateral), safety.LANE_WIDTH, atol=0.6)
    assert (np.sign(lateral) == np.sign(d.offset[lc])).all()
    assert d.safe[lc].all()  # an empty road has room


def test_lane_change_into_an_occupied_lane_is_unsafe() -> None:
    d, _, _ = _dreams(600, 12.0, [(2.0, 3.5, 12.0, 0.0, "car")])
    lc = d.category == "lane_change"
    left = lc & (d.offset > 0)
    right = lc & (d.offset < 0)
    assert left.any() and right.any()
    assert (d.reason[left] != None).all()  # noqa: E711 (object array)
    assert set(d.reason[left]) <= {"crash", "no_room"}
    assert d.safe[right].all()


def test_crash_dream_meets_its_agent_and_is_unsafe() -> None:
    d, sc, _ = _dreams(600, 8.0, [(18.0, 1.0, 0.0, 0.0, "car")])
    crash = np.nonzero(d.category == "crash")[0]
    assert len(crash) > 20
    for i in crash:
        assert "car" in d.text[i]
    assert not d.safe[crash].any()
    assert (d.reason[crash] == "crash").all()
    # meets it: the centre distance drops below the sum of the half lengths at some step
    gap = np.linalg.norm(d.rollout.traj[crash] - sc.future[crash, 0], axis=-1).min(axis=1)
    assert (gap < 0.5 * (safety.EGO_LENGTH + 4.6)).all()


def test_speed_limit_and_pedestrian_rules() -> None:
    d, _, _ = _dreams(600, 10.0, [(6.0, -4.0, 0.0, 0.0, "pedestrian")])
    ts = d.category == "target_speed"
    over = ts & (d.target_speed > 130 / 3.6)
    assert over.any()
    assert (d.reason[over] == "speed_limit").all()
    faster = d.category == "faster"
    assert (d.reason[faster] == "pedestrian").all()
    assert d.safe[d.category == "stop"].all()


def test_path_coordinates_on_a_straight_and_a_turning_path() -> None:
    path = np.stack([np.arange(1.0, 21.0), np.zeros(20)], -1)[None]
    pts = np.array([[[5.0, 1.0], [30.0, -2.0], [-3.0, 0.5], [np.nan, np.nan]]])
    s, d = path_coordinates(pts, path)
    np.testing.assert_allclose(s[0, :3], [5.0, 30.0, -3.0])
    np.testing.assert_allclose(d[0, :3], [1.0, -2.0, 0.5])
    assert np.isnan(s[0, 3])
    # quarter circle of radius 10 to the left: a point 2 m outside the arc at 45 degrees
    ang = np.linspace(0, np.pi / 2, 200)[1:]
    arc = np.stack([10 * np.sin(ang), 10 - 10 * np.cos(ang)], -1)[None]
    q = np.array([[[12 * np.sin(np.pi / 4), 10 - 12 * np.cos(np.pi / 4)]]])
    s, d = path_coordinates(q, arc)
    assert abs(s[0, 0] - 10 * np.pi / 4) < 0.05 and abs(d[0, 0] + 2.0) < 0.01


def test_parse_split() -> None:
    assert parse_split("8,1,1") == pytest.approx((0.8, 0.1, 0.1))
    with pytest.raises(ValueError):
        parse_split("0.8,0.2")
