"""`normalize_log` against closed forms: lines, constant acceleration, circles, turns, lane changes.

Every expected value is computed here in float64 from the motion's own formula, never from the
code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest

from anchortools.geometry import wrap_angle
from anchortools.normalize import REASONS, TrajectorySpec, from_preset, normalize_log
from anchortools.normalize.nav import classify_command
from anchortools.schema import POSES_SCHEMA, xy_type

SPEC = TrajectorySpec()


def poses(t_s, x, y, yaw, speed=None, segment=None, log_id="syn") -> pa.Table:
    """A one-log poses table (POSES_SCHEMA) from arrays; times in seconds."""
    n = len(t_s)
    sp = pa.nulls(n, pa.float32()) if speed is None else pa.array(np.asarray(speed, np.float32))
    seg = np.zeros(n, np.int32) if segment is None else np.asarray(segment, np.int32)
    return pa.table(
        {
            "log_id": [log_id] * n,
            "segment": seg,
            "t_ns": np.round(np.asarray(t_s) * 1e9).astype(np.int64),
            "x": np.asarray(x, np.float64),
            "y": np.asarray(y, np.float64),
            "z": np.zeros(n),
            "yaw": wrap_angle(yaw),
            "speed": sp,
        },
        schema=POSES_SCHEMA,
    )


def arr(table: pa.Table, col: str, width: int) -> np.ndarray:
    return np.asarray(table.column(col).to_pylist(), np.float64).reshape(table.num_rows, width, 2)


def jittered_times(duration: float, lo: float = 0.08, hi: float = 0.12, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(lo, hi, int(duration / lo) + 10))])
    return t[t <= duration]


def offsets(spec: TrajectorySpec) -> tuple[np.ndarray, np.ndarray]:
    return (np.arange(-spec.history_steps, 0) * spec.dt, np.arange(1, spec.steps + 1) * spec.dt)


def test_straight_line_constant_speed_is_exact_with_closed_form_target_points() -> None:
    v, th, x0, y0 = 10.0, 0.7, 100.0, -50.0
    t = np.arange(0, 30.0001, 0.1)
    s = v * t
    tab = poses(t, x0 + s * math.cos(th), y0 + s * math.sin(th), np.full(len(t), th))
    out, counts = normalize_log(tab, SPEC)
    assert out.num_rows == counts["samples"] > 40
    hist, fut = arr(out, "history", 4), arr(out, "future", 10)
    ho, fo = offsets(SPEC)
    np.testing.assert_allclose(hist[..., 0], np.broadcast_to(v * ho, hist[..., 0].shape), atol=1e-4)
    np.testing.assert_allclose(fut[..., 0], np.broadcast_to(v * fo, fut[..., 0].shape), atol=1e-4)
    np.testing.assert_allclose(hist[..., 1], 0, atol=1e-4)
    np.testing.assert_allclose(fut[..., 1], 0, atol=1e-4)
    path = arr(out, "path", 20)
    t0 = out.column("t0_ns").to_numpy() / 1e9
    s0 = v * t0
    full = s0 + 19 <= s[-1]
    np.testing.assert_allclose(
        path[full, :, 0], np.broadcast_to(np.arange(20.0), path[full, :, 0].shape), atol=1e-4
    )
    np.testing.assert_allclose(out.column("speed").to_numpy(), v, atol=1e-4)
    np.testing.assert_allclose(out.column("accel").to_numpy(), 0, atol=1e-3)
    np.testing.assert_allclose(out.column("yaw_rate").to_numpy(), 0, atol=1e-6)
    assert set(out.column("command").to_pylist()) == {4}
    # RoutePlanner rule on nodes every 10 m from the segment start: the first node more than
    # 7.5 m ahead, then the next one.
    k = np.floor((s0 + 7.5) / 10.0) + 1
    tp, tpn = arr(out, "target_point", 1)[:, 0], arr(out, "target_point_next", 1)[:, 0]
    inside = 10 * (k + 1) <= s[-1]
    np.testing.assert_allclose(tp[inside, 0], (10 * k - s0)[inside], atol=1e-4)
    np.testing.assert_allclose(tpn[inside, 0], (10 * (k + 1) - s0)[inside], atol=1e-4)
    assert ((tp[inside, 0] > 7.5) & (tp[inside, 0] <= 17.5)).all()
    np.testing.assert_allclose(tp[:, 1], 0, atol=1e-4)


def test_speed_column_is_used_where_present() -> None:
    t = np.arange(0, 10.0001, 0.1)
    tab = poses(t, 10 * t, 0 * t, 0 * t, speed=np.full(len(t), 9.0))  # deliberately not 10
    out, counts = normalize_log(tab, SPEC)
    np.testing.assert_allclose(out.column("speed").to_numpy(), 9.0)
    assert counts["speed_from_log"] == counts["samples"] > 0


@pytest.mark.parametrize("aligned", [True, False])
def test_constant_acceleration(aligned: bool) -> None:
    v0, a = 2.0, 1.5
    t = np.arange(0, 20.0001, 0.05) if aligned else jittered_times(20.0)
    h = float(np.diff(t).max())
    s = v0 * t + a * t**2 / 2
    th = -2.0
    tab = poses(t, s * math.cos(th), s * math.sin(th), np.full(len(t), th))
    out, counts = normalize_log(tab, SPEC)
    assert counts["samples"] > 20 and counts["dropped"]["implausible_accel"] == 0
    t0 = out.column("t0_ns").to_numpy()[:, None] / 1e9
    ho, fo = offsets(SPEC)

    def disp(dt):
        return v0 * dt + a * ((t0 + dt) ** 2 - t0**2) / 2

    pos_err = a * h**2 / 8 + 1e-5  # linear interpolation of a parabola
    np.testing.assert_allclose(arr(out, "future", 10)[..., 0], disp(fo), atol=pos_err)
    np.testing.assert_allclose(arr(out, "history", 4)[..., 0], disp(ho), atol=pos_err)
    dt = SPEC.dt
    np.testing.assert_allclose(
        out.column("speed").to_numpy(), v0 + a * t0[:, 0], atol=pos_err / dt + 1e-4
    )
    np.testing.assert_allclose(out.column("accel").to_numpy(), a, atol=4 * pos_err / dt**2 + 1e-3)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_circle_at_constant_speed_with_tangent_yaw(direction: float) -> None:
    r, v = 40.0, 8.0
    w = direction * v / r
    t = jittered_times(60.0, seed=3)
    phi = 0.3 + w * t
    cx, cy = -20.0, 35.0
    x, y = cx + r * np.cos(phi), cy + r * np.sin(phi)
    yaw = phi + direction * math.pi / 2
    out, counts = normalize_log(poses(t, x, y, yaw), SPEC)
    assert counts["samples"] > 50
    h = float(np.diff(t).max())
    sag = (v * h) ** 2 / (8 * r) + 1e-5  # chord vs arc
    ho, fo = offsets(SPEC)

    def ego(dt):
        return np.stack([r * np.sin(w * dt) * direction, direction * r * (1 - np.cos(w * dt))], -1)

    np.testing.assert_allclose(
        arr(out, "future", 10), np.broadcast_to(ego(fo), (out.num_rows, 10, 2)), atol=sag
    )
    np.testing.assert_allclose(
        arr(out, "history", 4), np.broadcast_to(ego(ho), (out.num_rows, 4, 2)), atol=sag
    )
    np.testing.assert_allclose(out.column("yaw_rate").to_numpy(), w, atol=1e-5)
    dt = SPEC.dt
    chord_speed = r * math.sin(abs(w) * dt) / dt  # |p(dt) - p(-dt)| / (2 dt) on the circle
    np.testing.assert_allclose(out.column("speed").to_numpy(), chord_speed, atol=2 * sag / dt)
    np.testing.assert_allclose(out.column("accel").to_numpy(), 0, atol=4 * sag / dt**2)
    # The path: 1 m of arc length apart along the circle (chords make it a hair shorter).
    k = np.arange(20.0)
    want = np.stack([r * np.sin(k / r), direction * r * (1 - np.cos(k / r))], -1)
    np.testing.assert_allclose(
        arr(out, "path", 20)[:-10], np.broadcast_to(want, (out.num_rows - 10, 20, 2)), atol=5e-3
    )
    # 40 m of a 40 m-radius circle turns 57 degrees: a turn (where 40 m of route remain).
    c = np.asarray(out.column("command").to_pylist())
    room = v * (t[-1] - out.column("t0_ns").to_numpy() / 1e9) >= 40
    assert set(c[room]) == {1 if direction > 0 else 2}


def route_log(xs: np.ndarray, ys: np.ndarray, v: float = 8.0) -> tuple[pa.Table, np.ndarray]:
    """Drive a polyline (given densely) at constant speed; returns the poses and arc lengths."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))])
    t = np.arange(0, s[-1] / v, 0.1)
    st = v * t
    x, y = np.interp(st, s, xs), np.interp(st, s, ys)
    yaw = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    return poses(t, x, y, yaw), st


def junction_turn(sign: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    r = 12.0
    a = np.linspace(0, 60, 601)
    b = np.linspace(0, math.pi / 2, 200)[1:]
    arc_x, arc_y = 60 + r * np.sin(b), sign * r * (1 - np.cos(b))
    c = np.linspace(0, 60, 601)[1:]
    xs = np.concatenate([a, arc_x, np.full(len(c), 60 + r)])
    ys = np.concatenate([0 * a, arc_y, sign * (r + c)])
    return xs, ys, 60.0, r * math.pi / 2


@pytest.mark.parametrize(("sign", "cmd"), [(1.0, 1), (-1.0, 2)])
def test_junction_turn_gives_left_or_right(sign: float, cmd: int) -> None:
    xs, ys, start, arc = junction_turn(sign)
    tab, _ = route_log(xs, ys)
    out, _ = normalize_log(tab, SPEC)
    s0 = 8.0 * out.column("t0_ns").to_numpy() / 1e9
    c = np.asarray(out.column("command").to_pylist())
    before = (s0 >= start - 40 + arc + 1) & (s0 <= start - 1)
    assert before.sum() >= 3 and set(c[before]) == {cmd}
    assert set(c[s0 < start - 41]) == {4}  # the turn is beyond the command horizon
    after = s0 > start + arc + 1
    assert after.sum() >= 3 and set(c[after]) == {4}  # straight again after the junction


def lane_change(sign: float) -> tuple[np.ndarray, np.ndarray, float]:
    xs = np.linspace(0, 200, 2001)
    sa, length, width = 80.0, 30.0, 3.5
    u = np.clip((xs - sa) / length, 0, 1)
    return xs, sign * width * (1 - np.cos(math.pi * u)) / 2, sa


@pytest.mark.parametrize(("sign", "cmd"), [(1.0, 5), (-1.0, 6)])
def test_lane_change_gives_5_or_6(sign: float, cmd: int) -> None:
    xs, ys, sa = lane_change(sign)
    tab, _ = route_log(xs, ys, v=4.0)
    out, _ = normalize_log(tab, SPEC)
    s0 = 4.0 * out.column("t0_ns").to_numpy() / 1e9
    c = np.asarray(out.column("command").to_pylist())
    window = (s0 >= sa - 9) & (s0 <= sa - 1)
    assert window.sum() >= 3 and set(c[window]) == {cmd}
    assert set(c[s0 < sa - 45]) == {4}
    assert not ({1, 2} & set(c.tolist()))


def test_classify_command_on_analytic_routes() -> None:
    s = np.linspace(0, 60, 601)
    # A gentle curve (R = 300 m: 7.6 degrees over 40 m) and the 40 m chord of a sharper one.
    for r, want in ((300.0, 4), (-300.0, 4), (25.0, 1), (-25.0, 2)):
        ex, ey = abs(r) * np.sin(s / abs(r)), np.sign(r) * abs(r) * (1 - np.cos(s / abs(r)))
        assert classify_command(ex, ey, SPEC)[0] == want, r
    # Leaving a turn: the last 4 degrees of heading change in the first 3 m, then straight.
    th = math.radians(4)
    ex = np.concatenate([np.linspace(0, 3, 30), 3 + np.linspace(0, 60, 300)[1:] * math.cos(th)])
    ey = np.concatenate(
        [np.linspace(0, 3, 30) ** 2 * th / 6, 0.1 + np.linspace(0, 60, 300)[1:] * math.sin(th)]
    )
    assert classify_command(ex, ey, SPEC)[0] == 4
    # A lateral shift of a lane width beyond what the curvature explains is a lane change;
    # twice a lane width is not.
    for width, want in ((3.5, 5), (-3.0, 6), (8.0, 4), (1.0, 4)):
        u = np.clip((s - 5) / 25, 0, 1)
        assert classify_command(s, width * (1 - np.cos(math.pi * u)) / 2, SPEC)[0] == want, width
    # A route shorter than the horizon is flagged.
    assert classify_command(s[:100], 0 * s[:100], SPEC) == (4, True)


def test_drop_reasons_on_the_stride_grid_match_a_hand_count() -> None:
    # Three segments: 0-10 s, 12-30 s, 33-34 s (too short for one 3.5 s window).
    spans = [(0.0, 10.0), (12.0, 30.0), (33.0, 34.0)]
    ts, seg = [], []
    for i, (a, b) in enumerate(spans):
        t = np.arange(a, b + 1e-9, 0.1)
        ts.append(t)
        seg.append(np.full(len(t), i))
    t = np.concatenate(ts)
    tab = poses(t, 5 * t, 0 * t, 0 * t, segment=np.concatenate(seg))
    out, c = normalize_log(tab, SPEC)
    before, after = 4 * 0.25, 10 * 0.25

    def grid(a, b):
        return np.arange(0, (b - a) + 1e-9, 0.5)

    g0, g1, g2 = (grid(*sp) for sp in spans)
    want = {
        "too_short_segment": len(g2),
        "before_log_start": int((g0 < before).sum()),
        "past_log_end": 0,
        "gap": int(
            (g0 + after > 10 + 1e-9).sum() + (g1 < before).sum() + (g1 + after > 18 + 1e-9).sum()
        ),
    }
    assert c["windows"] == len(g0) + len(g1) + len(g2)
    for k, v in want.items():
        assert c["dropped"][k] == v, k
    assert c["samples"] == c["windows"] - sum(c["dropped"].values()) == out.num_rows
    assert c["too_short_segments"] == 1 and c["segments"] == 3
    # No window straddles a gap or leaves its segment.
    t0 = out.column("t0_ns").to_numpy() / 1e9
    segs = out.column("segment").to_numpy()
    for i, (a, b) in enumerate(spans):
        m = segs == i
        assert (t0[m] - before >= a - 1e-9).all() and (t0[m] + after <= b + 1e-9).all()
    assert set(segs.tolist()) == {0, 1}
    assert out.column("sample_id").to_pylist()[0] == f"syn:0:{out.column('t0_ns')[0].as_py()}"


def test_implausible_speed_accel_and_stationary_filters() -> None:
    t = np.arange(0, 40.0001, 0.1)
    s = 10 * t
    s[t >= 20] += 60.0  # a 60 m teleport: 600 m/s for one pose step
    out, c = normalize_log(poses(t, s, 0 * t, 0 * t), SPEC)
    t0 = out.column("t0_ns").to_numpy() / 1e9
    assert c["dropped"]["implausible_speed"] > 0
    assert not ((t0 - 1.0 < 20) & (t0 + 2.5 > 19.9)).any()  # no kept window contains the jump
    # Velocity step 10 -> 20 m/s: an acceleration far above 15 m/s^2 at the kink.
    s2 = np.where(t < 20, 10 * t, 200 + 20 * (t - 20))
    out2, c2 = normalize_log(poses(t, s2, 0 * t, 0 * t), SPEC)
    assert c2["dropped"]["implausible_accel"] > 0 and c2["dropped"]["implausible_speed"] == 0
    t02 = out2.column("t0_ns").to_numpy() / 1e9
    assert not ((t02 - 1.0 < 20) & (t02 + 2.5 > 20)).any()
    out3, c3 = normalize_log(poses(t, s2, 0 * t, 0 * t), from_preset(max_accel=100.0))
    assert c3["dropped"]["implausible_accel"] == 0 and out3.num_rows > out2.num_rows
    # Stand still for 15 s in the middle: dropped only when asked.
    s4 = np.clip(8 * t, 0, 100) + np.clip(8 * (t - 27.5), 0, None)
    tab = poses(t, s4, 0 * t, 0 * t)
    keep_all, c4 = normalize_log(tab, SPEC)
    dropped, c5 = normalize_log(tab, from_preset(drop_stationary=True))
    assert c4["dropped"]["stationary"] == 0
    assert c5["dropped"]["stationary"] > 0
    assert c5["samples"] + c5["dropped"]["stationary"] == c4["samples"]
    gone = set(keep_all.column("t0_ns").to_pylist()) - set(dropped.column("t0_ns").to_pylist())
    tg = np.asarray(sorted(gone)) / 1e9
    # Only windows entirely inside the stop (12.5 s .. 27.5 s, widened by 0.5 m / 8 m/s) go.
    assert (tg - 1.0 >= 12.5 - 0.07).all() and (tg + 2.5 <= 27.5 + 0.07).all()


def test_path_near_the_end_is_padded_or_dropped_and_target_points_clamp() -> None:
    # Brake to a stop at 2 m/s^2 from 10 m/s, then stand for 6 s until the log ends.
    t = np.arange(0, 25.0001, 0.1)
    tb = 14.0
    s = np.where(t < tb, 10 * t, 10 * tb + 10 * (t - tb) - (t - tb) ** 2)
    s = np.where(t >= tb + 5, 10 * tb + 25, s)
    tab = poses(t, s, 0 * t, 0 * t)
    pad, cp = normalize_log(tab, SPEC)
    drop, cd = normalize_log(tab, from_preset(path_short="drop"))
    assert cp["nav"]["path_padded"] > 0
    assert cd["dropped"]["path_short"] == cp["nav"]["path_padded"]
    assert drop.num_rows == cd["samples"] == cp["samples"] - cp["nav"]["path_padded"]
    path = arr(pad, "path", 20)
    end = s[-1]  # the stop position, in world x
    t0 = pad.column("t0_ns").to_numpy() / 1e9
    s0 = np.interp(t0, t, s)
    short = s0 + 19 > end
    assert short.sum() == cp["nav"]["path_padded"]
    np.testing.assert_allclose(
        path[short, -1, 0], (end - s0)[short], atol=1e-4
    )  # last point repeats
    np.testing.assert_allclose(path[:, 0], 0, atol=1e-6)  # the path starts at the ego
    tp = arr(pad, "target_point", 1)[:, 0, 0]
    near = end - s0 < 7.5
    assert cp["nav"]["target_point_short"] == near.sum() > 0
    np.testing.assert_allclose(tp[near], (end - s0)[near], atol=1e-4)


def test_presets_and_spec_validation() -> None:
    nav = from_preset("navsim")
    assert (nav.steps, nav.dt, nav.history_steps) == (8, 0.5, 4)
    t = np.arange(0, 30.0001, 0.1)
    out, _ = normalize_log(poses(t, 10 * t, 0 * t, 0 * t), nav)
    assert out.schema.field("future").type == xy_type(8)  # (8, 2) nested
    np.testing.assert_allclose(
        arr(out, "future", 8)[..., 0],
        np.broadcast_to(5.0 * np.arange(1, 9), (out.num_rows, 8)),
        atol=1e-4,
    )
    h1, _ = normalize_log(poses(t, 10 * t, 0 * t, 0 * t), from_preset(history_steps=1))
    assert h1.schema.field("history").type == xy_type(1)
    for bad in (
        {"steps": 0},
        {"history_steps": 0},
        {"dt": -1.0},
        {"smooth": "kalman"},
        {"target_min_m": 60.0},
        {"route_spacing_m": 45.0},
        {"nope": 1},
    ):
        with pytest.raises(ValueError):
            from_preset("simlingo", **bad)
    with pytest.raises(ValueError):
        from_preset("carla")
    assert set(REASONS) == set(normalize_log(poses(t, t, t, t), SPEC)[1]["dropped"])


# --- The vectorised nav step against its per-window definition ------------------------------

NAV_FLOAT = ("path", "path_length", "target_point", "target_point_next")
NAV_EXACT = ("path_padded", "target_point_short", "target_point_next_short", "command")
NAV_EXACT += ("command_short",)


def check_fast_nav_against_reference(tab: pa.Table, spec: TrajectorySpec) -> tuple[int, dict]:
    """Run ``normalize_log`` with a nav step that computes both the vectorised and the
    per-window result on every segment's windows and asserts them identical (float64, 1e-6 m);
    then compare the whole output with a run of the reference alone. Returns (windows, counts).
    """
    from anchortools.normalize.nav import segment_nav, segment_nav_reference
    from anchortools.normalize.pipeline import normalize_log_with

    seen = [0]

    def both(route, t0, x0, y0, yaw0, sp):
        fast = segment_nav(route, t0, x0, y0, yaw0, sp)
        ref = segment_nav_reference(route, t0, x0, y0, yaw0, sp)
        for k in NAV_FLOAT:
            np.testing.assert_allclose(getattr(fast, k), getattr(ref, k), rtol=0, atol=1e-6)
        for k in NAV_EXACT:
            np.testing.assert_array_equal(getattr(fast, k), getattr(ref, k), err_msg=k)
        seen[0] += len(t0)
        return fast

    out, counts = normalize_log(tab, spec)
    checked, c_checked = normalize_log_with(tab, spec, both)
    ref, c_ref = normalize_log_with(tab, spec, segment_nav_reference)
    assert counts == c_checked == c_ref
    assert out.num_rows == ref.num_rows == counts["samples"]
    for col in ("sample_id", "log_id", "segment", "t0_ns", "command"):
        assert out.column(col).to_pylist() == ref.column(col).to_pylist(), col
    assert out.equals(checked)
    for col in ("history", "future", "path", "target_point", "target_point_next", "speed"):
        a = np.asarray(out.column(col).to_pylist(), np.float64)
        b = np.asarray(ref.column(col).to_pylist(), np.float64)
        # float32 columns: a 1e-11 m difference may flip the last bit (one ulp = 2^-23 |v|).
        np.testing.assert_allclose(a, b, rtol=2.4e-7, atol=1e-6, err_msg=col)
    return seen[0], counts


def test_fast_nav_is_identical_on_the_analytic_motions() -> None:
    t = np.arange(0, 30.0001, 0.1)
    line = poses(t, 100 + 10 * t * math.cos(0.7), -50 + 10 * t * math.sin(0.7), 0 * t + 0.7)
    r, w = 40.0, 8.0 / 40.0
    tc = jittered_times(60.0, seed=3)
    circle = poses(tc, r * np.cos(w * tc), r * np.sin(w * tc), w * tc + math.pi / 2)
    s_acc = 2 * t + 0.75 * t**2
    accel = poses(t, s_acc * math.cos(-2), s_acc * math.sin(-2), 0 * t - 2)
    tb = np.arange(0, 25.0001, 0.1)
    s_brake = np.where(tb < 14, 10 * tb, 140 + 10 * (tb - 14) - (tb - 14) ** 2)
    s_brake = np.where(tb >= 19, 165.0, s_brake)
    brake = poses(tb, s_brake, 0 * tb, 0 * tb)
    segs = poses(t, 5 * t, 0 * t, 0 * t, segment=(t > 12).astype(int) + (t > 25).astype(int))
    cases = [
        (line, SPEC),
        (circle, SPEC),
        (accel, SPEC),
        (brake, SPEC),
        (brake, from_preset(path_short="drop")),
        (segs, SPEC),
        (line, from_preset("navsim")),
    ]
    # A hairpin (R = 3 m): nodes beyond the bend come back within 7.5 m of the ego, so the
    # passed nodes are not a prefix of the scan.
    u = np.linspace(0, math.pi, 60)[1:]
    hx = np.concatenate([np.linspace(0, 60, 601), 60 + 3 * np.sin(u), np.linspace(60, 0, 601)[1:]])
    hy = np.concatenate([np.zeros(601), 3 - 3 * np.cos(u), np.full(600, 6.0)])
    cases.append((route_log(hx, hy, v=5.0)[0], SPEC))
    for sign in (1.0, -1.0):
        cases.append((route_log(*junction_turn(sign)[:2])[0], SPEC))
        cases.append((route_log(*lane_change(sign)[:2], v=4.0)[0], SPEC))
    total, seen = 0, set()
    for tab, spec in cases:
        n, counts = check_fast_nav_against_reference(tab, spec)
        total += n
        seen |= {int(k) for k, v in counts["commands"].items() if v}
    assert total > 600 and seen == {1, 2, 4, 5, 6}


def synthetic_drive(duration_s: float, seed: int, hz: float = 10.0) -> tuple[np.ndarray, ...]:
    """A seeded drive: speed ramps with stops, 90-degree turns (R 10-60 m), lane changes and
    gentle curves along arc length, 1 cm position noise, ending at a standstill.
    Returns ``(t, x, y, yaw)``."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * hz) + 1
    t = np.arange(n) / hz
    v, cur, i = np.empty(n), 10.0, 0
    while i < n:
        k = int(rng.uniform(5, 40) * hz)
        tgt = 0.0 if rng.random() < 0.15 else rng.uniform(2, 18)
        v[i : i + k] = np.linspace(cur, tgt, k)[: n - i]
        cur, i = tgt, i + k
    stop = int(6 * hz)  # brake to a stop 6 s before the end: the route-end clamps
    v[-stop:] = 0.0
    v[-3 * stop : -stop] = np.linspace(v[-3 * stop], 0.0, 2 * stop)
    s = np.concatenate([[0.0], np.cumsum(v[:-1] / hz)])
    grid = np.arange(0, s[-1] + 100, 0.1)
    kappa, lat, pos = np.zeros(len(grid)), np.zeros(len(grid)), 30.0
    while pos < grid[-1]:
        kind = rng.integers(3)
        if kind == 0:  # a junction turn
            rad, ang = rng.uniform(10, 60), math.pi / 2 * rng.choice([-1, 1])
            ln = rad * abs(ang)
            kappa[(grid >= pos) & (grid < pos + ln)] = ang / ln
        elif kind == 1:  # a lane change
            ln, width = rng.uniform(20, 50), rng.uniform(2.8, 4.0) * rng.choice([-1, 1])
            lat += width * (1 - np.cos(math.pi * np.clip((grid - pos) / ln, 0, 1))) / 2
        else:  # a gentle curve
            ln = rng.uniform(30, 120)
            kappa[(grid >= pos) & (grid < pos + ln)] = rng.choice([-1, 1]) / rng.uniform(150, 600)
        pos += ln + rng.uniform(10, 120)
    th = np.concatenate([[0.0], np.cumsum(kappa[:-1] * 0.1)])
    cx = np.concatenate([[0.0], np.cumsum(np.cos(th[:-1]) * 0.1)])
    cy = np.concatenate([[0.0], np.cumsum(np.sin(th[:-1]) * 0.1)])
    x = np.interp(s, grid, cx - np.sin(th) * lat) + rng.normal(0, 0.01, n)
    y = np.interp(s, grid, cy + np.cos(th) * lat) + rng.normal(0, 0.01, n)
    return t, x, y, np.interp(s, grid, th)


@pytest.mark.parametrize("seed", range(6))
def test_fast_nav_is_identical_on_random_synthetic_logs(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    t, x, y, yaw = synthetic_drive(rng.uniform(120, 400), seed)
    theta = rng.uniform(-math.pi, math.pi)  # a far-away world frame: large coordinates
    c, s = math.cos(theta), math.sin(theta)
    xw, yw = c * x - s * y + rng.uniform(-5e4, 5e4), s * x + c * y + rng.uniform(-5e4, 5e4)
    seg = np.zeros(len(t), int)
    if seed % 2:
        seg[len(t) // 3 :] += 1  # a gap: two segments
        keep = np.ones(len(t), bool)
        keep[len(t) // 3 : len(t) // 3 + 20] = False
        t, xw, yw, yaw, seg = t[keep], xw[keep], yw[keep], yaw[keep] + theta, seg[keep]
    else:
        yaw = yaw + theta
    spec = from_preset(
        ["simlingo", "navsim"][seed % 2],
        smooth=["none", "savgol"][seed // 2 % 2],
        path_short=["pad", "drop"][seed // 3 % 2],
        route_spacing_m=float(rng.choice([5.0, 10.0, 12.5])),
        command_distance_m=float(rng.choice([25.0, 40.0])),
        stride_s=float(rng.choice([0.2, 0.5])),
    )
    n, counts = check_fast_nav_against_reference(poses(t, xw, yw, yaw, segment=seg), spec)
    assert n > 100 and counts["samples"] > 100
    # The logs exercise every command the rules can give and the route-end clamps.
    cmds = counts["commands"]
    assert cmds["4"] > 0 and cmds["1"] + cmds["2"] > 0 and cmds["5"] + cmds["6"] > 0
    nav = counts["nav"]
    assert nav["target_point_short"] + counts["dropped"]["path_short"] > 0


def test_fast_nav_blocks_and_decimation_match_their_definitions(monkeypatch) -> None:
    from anchortools.normalize import nav
    from anchortools.normalize.resample import decimate

    t, x, y, yaw = synthetic_drive(200.0, seed=11)
    monkeypatch.setattr(nav, "_BLOCK", 37)  # many blocks, a ragged last one
    check_fast_nav_against_reference(poses(t, x, y, yaw), SPEC)
    rng = np.random.default_rng(5)
    for trial in range(300):
        n = int(rng.integers(1, 300))
        steps = [
            rng.uniform(0, 0.3, n),
            np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0.05, 2, n)),
            rng.choice([0.0, 0.1, 0.05, 1.0], n),
            rng.uniform(0.1, 2, n),
        ][trial % 4]
        th = np.cumsum(rng.normal(0, 0.3, n))
        px, py = np.cumsum(steps * np.cos(th)), np.cumsum(steps * np.sin(th))
        if trial % 7 == 0 and n > 5:
            px[-3:], py[-3:] = px[-4], py[-4]  # ends standing still
        for m in (0.1, 0.0, 0.5):
            np.testing.assert_array_equal(nav.decimate_fast(px, py, m), decimate(px, py, m))
