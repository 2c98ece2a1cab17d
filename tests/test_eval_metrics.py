"""Open-loop metrics against hand computations (float64 references)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from anchortools.evaluate.baselines import baseline_plans, constant_velocity
from anchortools.evaluate.collision import box_corners, boxes_overlap, collisions
from anchortools.evaluate.comfort import comfort_pass, kinematics, kinematics_savgol
from anchortools.evaluate.metrics import (
    aggregate,
    by_label,
    horizon_steps,
    per_sample,
    row_groups,
)
from anchortools.evaluate.spread import spread_stats

DT = 0.25
T = 10


def _line(v: float, y0: float = 0.0, steps: int = T, dt: float = DT) -> np.ndarray:
    t = (np.arange(steps) + 1) * dt
    return np.stack([v * t, np.full(steps, y0)], -1)


def test_horizons_follow_the_spec() -> None:
    assert horizon_steps(10, 0.25) == ({"1s": 4, "2s": 8}, ["3s"])
    assert horizon_steps(6, 0.5) == ({"1s": 2, "2s": 4, "3s": 6}, [])
    assert horizon_steps(8, 0.3)[0] == {}


def test_constant_lateral_offset_gives_that_offset_everywhere() -> None:
    gt = np.stack([_line(10.0), _line(5.0)])
    pred = gt + np.array([0.0, 1.5])
    ps = per_sample(pred, gt, DT)
    np.testing.assert_allclose(ps["ade"], 1.5)
    np.testing.assert_allclose(ps["fde"], 1.5)
    np.testing.assert_allclose(ps["l2_per_step@1s"], 1.5)
    np.testing.assert_allclose(ps["l2_cumulative@2s"], 1.5)
    assert not ps["miss"].any()


def test_growing_offset_separates_the_two_protocols() -> None:
    gt = _line(8.0)[None]
    # error grows linearly: 0.3 m per step -> step k has 0.3 k m
    pred = gt + np.stack([0.3 * (np.arange(T) + 1), np.zeros(T)], -1)[None]
    ps = per_sample(pred, gt, DT)
    assert ps["ade"][0] == pytest.approx(0.3 * 5.5)
    assert ps["fde"][0] == pytest.approx(3.0)
    assert ps["l2_per_step@1s"][0] == pytest.approx(0.3 * 4)  # waypoint 4 = 1.0 s
    assert ps["l2_per_step@2s"][0] == pytest.approx(0.3 * 8)
    assert ps["l2_cumulative@1s"][0] == pytest.approx(0.3 * (1 + 2 + 3 + 4) / 4)
    assert ps["l2_cumulative@2s"][0] == pytest.approx(0.3 * 36 / 8)
    assert ps["miss"][0]  # FDE 3 m > 2 m
    agg = aggregate(ps, T, DT)
    assert agg["l2_unavailable"] == ["3s"] and set(agg["l2_per_step"]) == {"1s", "2s"}


def test_min_ade_and_anchor_accuracy() -> None:
    gt = np.stack([_line(10.0), _line(10.0)])
    cands = np.stack([gt + np.array([0.0, d]) for d in (3.0, 0.5, 1.0)], axis=1)  # (2, 3, T, 2)
    cands[1, 2] = gt[1] + np.array([0.0, 0.2])
    pred = cands[:, 0]
    logits = np.array([[0.0, 5.0, 1.0, 0.0], [3.0, 0.0, 0.0, 1.0]])
    ps = per_sample(
        pred, gt, DT, candidates=cands, anchor_logits=logits,
        topm_ids=np.array([[1, 2, 0], [0, 3, 2]]), anchor_id=np.array([1, 2]),
    )
    np.testing.assert_allclose(ps["min_ade"], [0.5, 0.2])
    np.testing.assert_allclose(ps["min_fde"], [0.5, 0.2])
    assert ps["anchor_top1"].tolist() == [True, False]
    assert ps["anchor_topm"].tolist() == [True, True]
    agg = aggregate(ps, T, DT)
    assert agg["anchor_top1"] == 0.5 and agg["miss_rate"] == 1.0 and agg["ade"] == 3.0


def test_box_overlap_known_geometry() -> None:
    # two axis-aligned 4 x 2 boxes 3.9 m apart overlap, 4.1 m apart do not
    a = box_corners(0.0, 0.0, 0.0, 4.0, 2.0)
    for gap, want in ((3.9, True), (4.1, False)):
        b = box_corners(gap, 0.0, 0.0, 4.0, 2.0)
        assert bool(boxes_overlap(a, 0.0, b, 0.0)) is want
    # a 45-degree box whose corner pokes into the first: centre at x = 2 + sqrt(2)*0.5 - 0.05
    d = 2.0 + math.sqrt(2.0) * 0.5
    for off, want in ((-0.05, True), (0.05, False)):
        b = box_corners(d + off, 0.0, math.pi / 4, 1.0, 1.0)
        assert bool(boxes_overlap(a, 0.0, b, math.pi / 4)) is want


def _agent(x, y, heading=0.0, vx=0.0, vy=0.0, length=4.5, width=2.0):
    return [x, y, heading, vx, vy, length, width, 1.0]


def test_collision_with_a_moving_agent_and_gt_exclusion() -> None:
    # ego drives 10 m/s straight; a car crosses from the left at x = 15 m with 4 m/s downwards
    # from y = 6: at t = 1.5 s (ego x = 15) the car is at y = 0 -> collision
    gt_safe = _line(2.0)  # slow ground truth: never reaches x = 15 - 4.5
    pred = _line(10.0)
    agents = np.array([[_agent(15.0, 6.0, -math.pi / 2, 0.0, -4.0)]])
    mask = np.array([[True]])
    col = collisions(pred[None], gt_safe[None], agents, mask, DT)
    assert col["collides"].tolist() == [True] and not col["gt_collides"][0]
    # same agent, plan cut at 1 s (ego front at x = 12.25 < the car's side at x = 14)
    col2 = collisions(pred[None][:, :4], gt_safe[None][:, :4], agents, mask, DT)
    assert not col2["collides"][0]
    # when the ground truth hits the agent at the same steps the plan's hits are excluded
    col3 = collisions(pred[None], pred[None], agents, mask, DT)
    assert col3["gt_collides"][0] and not col3["collides"][0]
    # masked agents are ignored
    col4 = collisions(pred[None], gt_safe[None], agents, np.array([[False]]), DT)
    assert not col4["collides"][0] and not col4["has_agents"][0]


def test_collision_static_agent_ahead_hand_computed_step() -> None:
    # parked car (4 m long) centred at x = 20: ego front (x + 2.25) reaches its rear (18) at
    # x = 15.75 -> ego at 8 m/s first overlaps at t = 2.0 s (x = 16), not at 1.75 s (x = 14)
    agents = np.array([[_agent(20.0, 0.0, 0.0, 0.0, 0.0, 4.0, 1.8)]])
    pred = _line(8.0)
    gt = _line(1.0)
    for steps, want in ((7, False), (8, True)):
        col = collisions(pred[None, :steps], gt[None, :steps], agents, np.array([[True]]), DT)
        assert bool(col["collides"][0]) is want
    ps = per_sample(pred[None], gt[None], DT, agents=agents, agents_mask=np.array([[True]]))
    agg = aggregate(ps, T, DT)
    assert agg["collision"] == {"samples_with_agents": 1, "collisions": 1, "rate": 1.0,
                                "gt_collides": 0}


def test_comfort_on_analytic_trajectories() -> None:
    t = (np.arange(T) + 1) * DT
    still = np.zeros((T, 2))
    cruise = _line(12.0)
    brake = np.stack([12.0 * t - 0.5 * 3.0 * t * t, np.zeros(T)], -1)  # -3 m/s^2: passes
    hard = np.stack([14.0 * t - 0.5 * 5.0 * t * t, np.zeros(T)], -1)  # -5 m/s^2: fails
    fast = np.stack([5.0 * t + 0.5 * 3.0 * t * t, np.zeros(T)], -1)  # +3 m/s^2: fails
    res = comfort_pass(np.stack([still, cruise, brake, hard, fast]), DT)
    assert res["all"].tolist() == [True, True, True, False, False]
    assert res["lon_acc"].tolist() == [True, True, True, False, False]
    kin = kinematics(brake[None], DT)
    np.testing.assert_allclose(kin["lon_acc"], -3.0, atol=1e-9)
    np.testing.assert_allclose(kin["jerk"], 0.0, atol=1e-9)


def test_comfort_circle_yaw_rate_and_lateral_acceleration() -> None:
    # uniform motion on a circle of radius R at speed v: chords turn by v dt / R per step
    for v, radius, ok in ((5.0, 50.0, True), (10.0, 10.0, False)):
        th = v * (np.arange(T) + 1) * DT / radius
        traj = np.stack([radius * np.sin(th), radius * (1 - np.cos(th))], -1)
        kin = kinematics(traj[None], DT)
        np.testing.assert_allclose(kin["yaw_rate"], v / radius, rtol=1e-9)
        chord_v = 2 * radius * math.sin(v * DT / radius / 2) / DT
        np.testing.assert_allclose(kin["lat_acc"], chord_v * v / radius, rtol=1e-9)
        assert bool(comfort_pass(traj[None], DT)["yaw_rate"][0]) is ok  # 0.1 vs 1.0 rad/s


def test_by_label_splits_samples() -> None:
    gt = np.stack([_line(10.0)] * 3)
    pred = gt + np.array([[[0, 1.0]], [[0, 2.0]], [[0, 4.0]]])
    ps = per_sample(pred, gt, DT)
    res = by_label(ps, ["cruise", "turn", "cruise"], T, DT)
    assert res["cruise"]["n"] == 2 and res["cruise"]["ade"] == pytest.approx(2.5)
    assert res["turn"]["ade"] == pytest.approx(2.0)


# ------------------------------------------------------- Bench2Drive's filtered comfort check


def test_savgol_comfort_constant_acceleration_is_exact_and_passes() -> None:
    t = (np.arange(T) + 1) * DT
    gentle = np.stack([8.0 * t + 0.5 * 1.5 * t * t, np.zeros(T)], -1)  # +1.5 m/s^2
    brake = np.stack([14.0 * t - 0.5 * 3.0 * t * t, np.zeros(T)], -1)  # -3 m/s^2
    hard = np.stack([14.0 * t - 0.5 * 5.0 * t * t, np.zeros(T)], -1)  # -5 m/s^2: below -4.05
    kin = kinematics_savgol(np.stack([gentle, brake]), DT)
    # resampled to 10 Hz over the 2.5 s plan with the origin: 26 points
    assert kin["lon_acc"].shape == (2, 26)
    np.testing.assert_allclose(kin["lon_acc"][0], 1.5, atol=1e-9)
    np.testing.assert_allclose(kin["lon_acc"][1], -3.0, atol=1e-9)
    np.testing.assert_allclose(kin["speed"][0], 8.0 + 1.5 * np.arange(26) * 0.1, atol=1e-9)
    for name in ("jerk", "lon_jerk", "lat_acc", "yaw_rate", "yaw_acc"):
        np.testing.assert_allclose(kin[name], 0.0, atol=1e-9)
    res = comfort_pass(np.stack([gentle, brake, hard]), DT, "savgol")
    assert res["all"].tolist() == [True, True, False]
    assert res["lon_acc"].tolist() == [True, True, False]


def test_savgol_comfort_fails_a_jerky_zigzag_and_forgives_centimetre_noise() -> None:
    t = (np.arange(T) + 1) * DT
    alt = (-1.0) ** np.arange(T)
    zigzag = np.stack([10.0 * t, 0.3 * alt], -1)  # 0.3 m left-right every 0.25 s
    wobble = np.stack([10.0 * t, 0.03 * alt], -1)  # 3 cm of the same
    res = comfort_pass(np.stack([zigzag, wobble]), DT, "savgol")
    assert res["all"].tolist() == [False, True]
    assert not res["lat_acc"][0] and not res["yaw_rate"][0]
    # the unfiltered check fails both: the filter is what forgives the wobble
    assert comfort_pass(np.stack([zigzag, wobble]), DT, "finite")["all"].tolist() == [False, False]


def test_savgol_comfort_on_a_circle() -> None:
    # the spline's ends bend a tight circle (2.5 rad in 2.5 s) by a few per cent
    for v, radius, ok, tol in ((8.0, 50.0, True, 2e-3), (10.0, 10.0, False, 0.05)):
        th = v * (np.arange(T) + 1) * DT / radius
        traj = np.stack([radius * np.sin(th), radius * (1 - np.cos(th))], -1)
        kin = kinematics_savgol(traj[None], DT)
        np.testing.assert_allclose(kin["yaw_rate"], v / radius, rtol=tol)
        np.testing.assert_allclose(kin["lat_acc"], v * v / radius, rtol=tol)
        assert bool(comfort_pass(traj[None], DT, "savgol")["yaw_rate"][0]) is ok


def test_per_sample_reports_both_comfort_checks_for_plan_and_ground_truth() -> None:
    t = (np.arange(T) + 1) * DT
    smooth = np.stack([10.0 * t, np.zeros(T)], -1)
    zigzag = np.stack([10.0 * t, 0.3 * (-1.0) ** np.arange(T)], -1)
    ps = per_sample(np.stack([zigzag, smooth]), np.stack([smooth, smooth]), DT)
    assert ps["comfort"].tolist() == [False, True]
    assert ps["gt_comfort"].tolist() == [True, True]
    agg = aggregate(ps, T, DT)["comfort"]
    assert agg["pass_rate"] == 0.5 and agg["gt_pass_rate"] == 1.0
    assert agg["unfiltered_pass_rate"] == 0.5 and agg["method"] == "savgol"
    with pytest.raises(ValueError, match="unknown comfort method"):
        comfort_pass(smooth[None], DT, "butterworth")


# ------------------------------------------------------------------ row groups, baselines


def test_row_groups_split_expert_and_dream_and_nav_source() -> None:
    gt = np.stack([_line(10.0)] * 5)
    offs = np.array([1.0, 2.0, 3.0, 4.0, 6.0])
    ps = per_sample(gt + np.stack([np.zeros(5), offs], -1)[:, None], gt, DT)
    kinds = ["driving", "dream", "vqa", "dream", "commentary"]
    nav = ["route", "route", "driven", "driven", "route"]
    g = row_groups(ps, kinds, T, DT, nav_source=nav)
    rows = g["rows"]
    assert (rows["all"]["n"], rows["expert"]["n"], rows["dream"]["n"]) == (5, 3, 2)
    assert rows["expert"]["ade"] == pytest.approx((1 + 3 + 6) / 3)
    assert rows["dream"]["ade"] == pytest.approx(3.0)
    assert set(g["by_nav_source"]) == {"route", "driven"}
    route = g["by_nav_source"]["route"]
    assert (route["all"]["n"], route["expert"]["n"], route["dream"]["n"]) == (3, 2, 1)
    assert route["expert"]["ade"] == pytest.approx(3.5)
    assert g["by_nav_source"]["driven"]["dream"]["ade"] == pytest.approx(4.0)
    assert "by_nav_source" not in row_groups(ps, kinds, T, DT)
    with pytest.raises(ValueError, match="nav_source"):
        row_groups(ps, kinds, T, DT, nav_source=nav[:4])


def test_constant_velocity_and_anchor_baselines() -> None:
    cv = constant_velocity(np.array([0.0, 8.0, np.nan]), T, DT)
    np.testing.assert_allclose(cv[1], _line(8.0))
    np.testing.assert_allclose(cv[[0, 2]], 0.0)
    anchors = np.stack([_line(v) for v in (2.0, 5.0, 9.0)])
    preds = {"gt": np.stack([_line(8.0), _line(4.0)]), "speed": np.array([8.0, 4.0]),
             "topm_ids": np.array([[1, 2], [0, 1]]), "anchor_id": np.array([2, 1]),
             "chosen": np.array([1, 0])}
    plans = baseline_plans(preds, anchors, DT)
    np.testing.assert_allclose(plans["constant_velocity"]["trajectory"], preds["gt"])
    np.testing.assert_allclose(plans["top1_anchor"]["trajectory"], anchors[[1, 0]])
    assert plans["top1_anchor"]["candidates"].shape == (2, 2, T, 2)
    np.testing.assert_allclose(plans["chosen_anchor"]["trajectory"], anchors[[2, 0]])
    np.testing.assert_allclose(plans["oracle_anchor"]["trajectory"], anchors[[2, 1]])
    headless = baseline_plans(preds, anchors, DT, decision="none")
    assert set(headless) == {"constant_velocity", "oracle_anchor"}
    assert set(baseline_plans(preds, None, DT)) == {"constant_velocity"}


# --------------------------------------------------------------------------- sample spread


def test_spread_stats_recover_known_spreads() -> None:
    rng = np.random.default_rng(0)
    n, s = 4000, 8
    anchor = np.broadcast_to(_line(10.0), (n, T, 2))
    resid = rng.normal(0.0, [0.8, 0.3], (n, T, 2))  # across rows: x 0.8 m, y 0.3 m
    gt = anchor + resid
    # a conditional flow: samples centred on the truth with 0.2 m of spread
    good = gt[:, None] + rng.normal(0.0, 0.2, (n, s, T, 2))
    st = spread_stats(good, anchor, gt)
    assert st["n"] == n and st["samples"] == s and len(st["sample_std"]["x"]) == T
    assert st["sample_std"]["mean"] == pytest.approx(0.2, rel=0.02)
    assert st["residual_std"]["mean_x"] == pytest.approx(0.8, rel=0.02)
    assert st["residual_std"]["mean_y"] == pytest.approx(0.3, rel=0.03)
    assert st["sample_mean_rmse"]["mean"] == pytest.approx(0.2 / math.sqrt(s), rel=0.03)
    assert st["ratio"] == pytest.approx(0.2 / 0.55, rel=0.03)
    assert st["gain"] == pytest.approx(1 - 0.2 / math.sqrt(s) / 0.55, rel=0.01)
    # samples sitting on the anchor do not correct it at all, however little they spread
    still = np.broadcast_to(anchor[:, None], (n, s, T, 2))
    assert spread_stats(still, anchor, gt)["gain"] == pytest.approx(0.0, abs=1e-12)
    # noise-level samples: the residual's marginal spread around the anchor, whatever the row
    noise = anchor[:, None] + rng.normal(0.0, [0.8, 0.3], (n, s, T, 2))
    st2 = spread_stats(noise, anchor, gt)
    assert st2["ratio"] == pytest.approx(1.0, rel=0.03)
    assert st2["sample_mean_rmse"]["mean_x"] == pytest.approx(
        math.sqrt(0.8 ** 2 * (1 + 1 / s)), rel=0.03)
    assert st2["gain"] == pytest.approx(1 - math.sqrt(1 + 1 / s), abs=0.02)  # worse than none
    one = spread_stats(good[:1, :1], anchor[:1], gt[:1])
    assert one["sample_std"]["mean"] is None and one["ratio"] is None
