"""Nav inputs from the log's route (never its driven future) and the split decided once by log."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from anchortools.normalize.pipeline import normalize, normalize_log, normalize_log_with
from anchortools.normalize.route_nav import (
    prepare_route,
    route_nav,
    route_nav_batch,
    route_nav_batch_reference,
)
from anchortools.normalize.spec import TrajectorySpec
from anchortools.normalize.split import assign_log_splits
from anchortools.schema import POSES_SCHEMA, ROUTES_SCHEMA

SPEC = TrajectorySpec()
V = 10.0  # m/s
LANE = 3.5


def _lane_change_drive(hz: float = 10.0, dur: float = 30.0) -> dict[str, np.ndarray]:
    """The ego drives along y = 0, changes lane to y = LANE over 8-12 s, then stays there."""
    t = np.arange(0.0, dur, 1.0 / hz)
    x = V * t
    u = np.clip((t - 8.0) / 4.0, 0.0, 1.0)
    y = LANE * (3 * u**2 - 2 * u**3)
    dy = LANE * (6 * u - 6 * u**2) / 4.0 * ((t > 8.0) & (t < 12.0))
    yaw = np.arctan2(dy, np.full_like(t, V))
    return {"t_ns": (t * 1e9).astype(np.int64) + 10**9, "x": x, "y": y, "yaw": yaw}


def _route_xy() -> np.ndarray:
    """The route: the original lane's centre line, y = 0, every 2 m."""
    xs = np.arange(-20.0, 400.0, 2.0)
    return np.stack([xs, np.zeros_like(xs)], axis=1)


def _poses_table(d: dict[str, np.ndarray], log_id: str = "lc") -> pa.Table:
    n = len(d["t_ns"])
    return pa.Table.from_pydict(
        {"log_id": [log_id] * n, "segment": np.zeros(n, np.int32), "t_ns": d["t_ns"],
         "x": d["x"], "y": d["y"], "z": np.zeros(n), "yaw": d["yaw"],
         "speed": np.full(n, V, np.float32)},
        schema=POSES_SCHEMA,
    )


def _routes_table(messages: list[tuple[int, np.ndarray]], log_id: str = "lc") -> pa.Table:
    rows: dict[str, list] = {k: [] for k in ROUTES_SCHEMA.names}
    for seq, (t, xy) in enumerate(messages):
        for i, (x, y) in enumerate(xy):
            for k, v in zip(ROUTES_SCHEMA.names, (log_id, t, seq, i, x, y), strict=True):
                rows[k].append(v)
    return pa.Table.from_pydict(rows, schema=ROUTES_SCHEMA)


def _world(samples: pa.Table, d: dict[str, np.ndarray], col: str) -> np.ndarray:
    """A sample column's ego-frame points (W, 2) in the world, from the t0 poses."""
    t0 = samples.column("t0_ns").to_numpy()
    i = np.searchsorted(d["t_ns"], t0)
    assert np.array_equal(d["t_ns"][i], t0)
    p = np.asarray(samples.column(col).to_pylist(), np.float64)
    c, s = np.cos(d["yaw"][i]), np.sin(d["yaw"][i])
    return np.stack([d["x"][i] + c * p[:, 0] - s * p[:, 1],
                     d["y"][i] + s * p[:, 0] + c * p[:, 1]], axis=1)


def test_target_points_lie_on_the_route_not_on_the_driven_path() -> None:
    d = _lane_change_drive()
    route = _routes_table([(int(d["t_ns"][0]), _route_xy())])
    with_route, c_route = normalize_log(_poses_table(d), SPEC, routes=route)
    driven, _ = normalize_log(_poses_table(d), SPEC)
    assert set(with_route.column("nav_source").to_pylist()) == {"route"}
    assert set(driven.column("nav_source").to_pylist()) == {"driven"}
    assert c_route["nav_source"] == {"route": with_route.num_rows, "driven": 0}
    for col in ("target_point", "target_point_next"):
        w = _world(with_route, d, col)
        assert np.abs(w[:, 1]).max() < 1e-4  # on the route (y = 0) ...
        t0 = with_route.column("t0_ns").to_numpy()
        after = t0 > d["t_ns"][0] + 12 * 10**9  # ... while the ego drives in the next lane
        assert after.sum() > 10
        wd = _world(driven, d, col)
        assert np.abs(wd[after, 1] - LANE).max() < 1e-3  # the driven path's are in its lane
        # target point at least 7.5 m ahead along the route, as SimLingo
        ego_x = d["x"][np.searchsorted(d["t_ns"], t0)]
        assert (w[:, 0] - ego_x >= SPEC.target_min_m - 1e-9).all()
    # the command: the route says follow the lane; the driven path shows the lane change
    assert set(with_route.column("command").to_pylist()) == {4}
    assert 5 in driven.column("command").to_pylist()
    # the learning target (the future) is the driven one either way
    assert with_route.column("future").equals(driven.column("future"))


def test_rigid_transform_invariance_with_a_route() -> None:
    d = _lane_change_drive()
    xy = _route_xy()
    a, b = _poses_table(d), _routes_table([(int(d["t_ns"][0]), xy)])
    th, ox, oy = 0.7, 123.0, -45.0
    c, s = math.cos(th), math.sin(th)
    moved = dict(d, x=ox + c * d["x"] - s * d["y"], y=oy + s * d["x"] + c * d["y"],
                 yaw=d["yaw"] + th)
    mxy = np.stack([ox + c * xy[:, 0] - s * xy[:, 1], oy + s * xy[:, 0] + c * xy[:, 1]], 1)
    out, _ = normalize_log(a, SPEC, routes=b)
    out2, _ = normalize_log(_poses_table(moved), SPEC,
                            routes=_routes_table([(int(d["t_ns"][0]), mxy)]))
    assert out.column("command").equals(out2.column("command"))
    for col in ("target_point", "target_point_next", "future"):
        np.testing.assert_allclose(np.asarray(out.column(col).to_pylist()),
                                   np.asarray(out2.column(col).to_pylist()), atol=1e-3)


def test_a_later_route_message_is_never_used_before_it_exists() -> None:
    d = _lane_change_drive()
    t_switch = int(d["t_ns"][0]) + 15 * 10**9
    second = _route_xy() + np.array([0.0, LANE])  # a replanned route in the new lane, sent at 15 s
    out, _ = normalize_log(_poses_table(d), SPEC, routes=_routes_table(
        [(t_switch, second), (int(d["t_ns"][0]), _route_xy())]))  # rows in any order
    w = _world(out, d, "target_point")
    t0 = out.column("t0_ns").to_numpy()
    assert np.abs(w[t0 < t_switch, 1]).max() < 1e-4
    assert np.abs(w[t0 >= t_switch, 1] - LANE).max() < 1e-4


def test_fallbacks_are_marked_and_counted() -> None:
    d = _lane_change_drive()
    late = int(d["t_ns"][0]) + 10 * 10**9
    out, c = normalize_log(_poses_table(d), SPEC, routes=_routes_table([(late, _route_xy())]))
    src = np.array(out.column("nav_source").to_pylist())
    t0 = out.column("t0_ns").to_numpy()
    assert (src[t0 < late] == "driven").all() and (src[t0 >= late] == "route").all()
    assert c["nav"]["before_route"] == int((t0 < late).sum()) > 0
    far = _route_xy() + np.array([0.0, 50.0])
    out, c = normalize_log(_poses_table(d), SPEC,
                           routes=_routes_table([(int(d["t_ns"][0]), far)]))
    assert set(out.column("nav_source").to_pylist()) == {"driven"}
    assert c["nav"]["route_far"] == out.num_rows


def _wiggly_route(rng: np.random.Generator) -> np.ndarray:
    head = np.cumsum(rng.normal(0.0, 0.08, 400))
    step = rng.uniform(0.5, 3.0, 400)
    return np.cumsum(np.stack([step * np.cos(head), step * np.sin(head)], 1), axis=0)


def test_vectorised_route_nav_matches_the_per_window_definition() -> None:
    rng = np.random.default_rng(4)
    for _ in range(3):
        xy = _wiggly_route(rng)
        route = prepare_route(xy[:, 0], xy[:, 1], SPEC)
        k = rng.integers(0, len(xy) - 1, 300)
        x0 = xy[k, 0] + rng.normal(0, 2, 300)
        y0 = xy[k, 1] + rng.normal(0, 2, 300)
        d = xy[k + 1] - xy[k]
        yaw0 = np.arctan2(d[:, 1], d[:, 0]) + rng.normal(0, 0.2, 300)
        fast = route_nav_batch(route, x0, y0, yaw0, SPEC)
        ref = route_nav_batch_reference(route, x0, y0, yaw0, SPEC)
        for f in ("target_point", "target_point_next", "s0", "offset"):
            np.testing.assert_allclose(getattr(fast, f), getattr(ref, f), atol=1e-6, err_msg=f)
        for f in ("target_point_short", "target_point_next_short", "command", "command_short"):
            assert np.array_equal(getattr(fast, f), getattr(ref, f)), f
    # the pipeline with the reference route step gives the same table
    d = _lane_change_drive()
    from anchortools.normalize.nav import segment_nav

    r = _routes_table([(int(d["t_ns"][0]), _route_xy())])
    a, ca = normalize_log(_poses_table(d), SPEC, routes=r)
    b, cb = normalize_log_with(_poses_table(d), SPEC, segment_nav, routes=r,
                               route_fn=route_nav_batch_reference)
    assert ca == cb and a.equals(b)


def test_route_nav_one_pose() -> None:
    """A left turn ahead: command 1 from the route; the target point is a route node."""
    straight = np.stack([np.arange(0.0, 30.0, 1.0), np.zeros(30)], 1)
    a = np.linspace(0, np.pi / 2, 40)[1:]
    turn = np.stack([30 + 15 * np.sin(a), 15 - 15 * np.cos(a)], 1)
    nav = route_nav(np.concatenate([straight, turn]), (8.0, 1.0, 0.0), SPEC)
    assert nav.command[0] == 1 and abs(nav.offset[0] - 1.0) < 1e-9 and nav.s0[0] == 8.0
    assert nav.target_point[0] == pytest.approx((12.0, -1.0))  # node at s = 20 m
    with pytest.raises(ValueError):
        route_nav(np.zeros((3, 2)), (0.0, 0.0, 0.0), SPEC)


def test_split_is_deterministic_stratified_and_by_log() -> None:
    groups = {f"{g}_{i}": g for g in ("highway", "merge", "roundabout") for i in range(7)}
    groups.update({"solo_0": "solo"})
    a, warn = assign_log_splits(list(groups), (0.8, 0.1, 0.1), seed=5, groups=groups)
    assert set(a) == set(groups)
    for g in ("highway", "merge", "roundabout"):
        got = [a[k] for k in groups if groups[k] == g]
        assert got.count("val") == 1 and got.count("test") == 1 and got.count("train") == 5
    assert any("solo" in w for w in warn)
    b, _ = assign_log_splits(list(reversed(list(groups))), (0.8, 0.1, 0.1), 5, groups)
    assert a == b
    c, _ = assign_log_splits(list(groups), (0.8, 0.1, 0.1), seed=6, groups=groups)
    assert a != c


def test_ingest_normalize_fit_and_dataset_share_one_split(tmp_path: Path) -> None:
    """An MCAP with a /route and a scenario: routes table, nav_source, the split end to end."""
    from anchortools.anchors.codebook import build_codebook
    from anchortools.anchors.residuals import build_residual_stats
    from anchortools.dataset.build import make_dataset
    from anchortools.ingest.pipeline import ingest
    from anchortools.sim.mcap_writer import Message, write_mcap
    from anchortools.sim.recorder import stamp, yaw_quaternion

    def odom(t: int, x: float, y: float, yaw: float) -> dict:
        h = {"stamp": stamp(t), "frame_id": "map"}
        return {"header": h, "child_frame_id": "base_link",
                "pose": {"pose": {"position": {"x": x, "y": y, "z": 0.0},
                                  "orientation": yaw_quaternion(yaw)}, "covariance": [0.0] * 36},
                "twist": {"twist": {"linear": {"x": V, "y": 0.0, "z": 0.0},
                                    "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                          "covariance": [0.0] * 36}}

    src = tmp_path / "mcap"
    src.mkdir()
    scen = {0: "a", 1: "a", 2: "a", 3: "b", 4: "b", 5: "b"}
    for k, sc in scen.items():
        d = _lane_change_drive(dur=20.0 + k)
        t0 = int(d["t_ns"][0])
        h = {"stamp": stamp(t0), "frame_id": "map"}
        path = {"header": h, "poses": [
            {"header": h, "pose": {"position": {"x": float(x), "y": float(y), "z": 0.0},
                                   "orientation": yaw_quaternion(0.0)}} for x, y in _route_xy()]}
        msgs = [Message("/route", t0, path)] + [
            Message("/ego/odom", int(t), odom(int(t), float(x), float(y), float(yw)))
            for t, x, y, yw in zip(d["t_ns"], d["x"], d["y"], d["yaw"], strict=True)]
        write_mcap(src / f"ep{k}.mcap", msgs, {"scenario": sc})
    ingest([src], tmp_path / "logs", progress=False)
    man = json.loads((tmp_path / "logs" / "manifest.json").read_text())
    rec = {r["log_id"]: r for r in man["logs"]}
    assert rec["ep0"]["route_source"]["topic"] == "/route" and rec["ep3"]["scenario"] == "b"
    routes = pq.read_table(tmp_path / "logs" / "routes" / "log_id=ep0" / "part-0.parquet")
    np.testing.assert_allclose(np.stack([routes.column("x").to_numpy(),
                                         routes.column("y").to_numpy()], 1), _route_xy())
    m = normalize(tmp_path / "logs", tmp_path / "samples", SPEC, progress=False)
    split = m["split"]["logs"]
    for g in ("a", "b"):
        assert sorted(split[k] for k in split if scen[int(k[2:])] == g) == [
            "test", "train", "val"]
    assert set(m["nav"]["sources"].values()) == {"route"}
    for lid, s in split.items():
        t = pq.read_table(tmp_path / "samples" / "samples" / f"log_id={lid}")
        assert set(t.column("split").to_pylist()) == {s}
    # the codebook fit on train logs only == a fit on a store that holds only those rows
    cb = build_codebook(tmp_path / "samples", tmp_path / "cb", k=4, seed=0)
    assert cb["fit_split"] == "train"
    train = sorted(k for k, v in split.items() if v == "train")
    only = tmp_path / "only_train"
    (only / "samples").mkdir(parents=True)
    for lid in train:
        src_dir = tmp_path / "samples" / "samples" / f"log_id={lid}"
        (only / "samples" / f"log_id={lid}").mkdir()
        for f in src_dir.glob("*.parquet"):
            (only / "samples" / f"log_id={lid}" / f.name).write_bytes(f.read_bytes())
    sm = json.loads((tmp_path / "samples" / "manifest.json").read_text())
    sm["split"]["logs"] = {k: "train" for k in train}
    (only / "manifest.json").write_text(json.dumps(sm))
    build_codebook(only, tmp_path / "cb_only", k=4, seed=0)
    a = np.load(tmp_path / "cb" / "anchors.npy")
    assert np.array_equal(a, np.load(tmp_path / "cb_only" / "anchors.npy"))
    n_train = sum(m["logs"][k]["samples"] for k in train)
    assert cb["n_samples"] == n_train < m["counts"]["samples"]
    info = json.loads((tmp_path / "cb" / "codebook.json").read_text())
    assert info["fit"]["held_out"] == sorted(k for k, v in split.items() if v != "train")
    assert info["coverage_held_out"] is not None
    all_cb = build_codebook(tmp_path / "samples", tmp_path / "cb_all", k=4, fit_split="all")
    assert all_cb["n_samples"] == m["counts"]["samples"]
    assert any("all splits" in w for w in all_cb["warnings"])
    res = build_residual_stats(tmp_path / "samples", tmp_path / "cb", tmp_path / "res")
    assert res["n_samples"] == n_train and res["fit_split"] == "train"
    ds = make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds",
                      logs_dir=tmp_path / "logs", top_n=2)
    for s in ("train", "val", "test"):
        assert ds["splits"][s]["logs"] == sorted(k for k, v in split.items() if v == s)
        rows = pq.read_table(tmp_path / "ds" / s)
        assert set(rows.column("nav_source").to_pylist()) == {"route"}


def _write_ros1_with_plans(path: Path) -> None:
    """/odom (ego at (i, 0), heading +y), a global plan in odom, a local plan in base_link."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    g = ts.types
    hdr, tm = g["std_msgs/msg/Header"], g["builtin_interfaces/msg/Time"]
    pt, qt, pose = (g["geometry_msgs/msg/Point"], g["geometry_msgs/msg/Quaternion"],
                    g["geometry_msgs/msg/Pose"])
    q = qt(0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))  # yaw = 90 deg
    cov = np.zeros(36)

    def path_msg(i: int, frame: str, pts: list[tuple[float, float]]) -> object:
        h = hdr(i, tm(100 + i, 0), frame)
        return g["nav_msgs/msg/Path"](h, [g["geometry_msgs/msg/PoseStamped"](
            h, pose(pt(x, y, 0.0), qt(0.0, 0.0, 0.0, 1.0))) for x, y in pts])

    with Writer(path) as w:
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        glob_ = w.add_connection("/move_base/GlobalPlanner/plan", "nav_msgs/msg/Path",
                                 typestore=ts)
        local = w.add_connection("/move_base/local_plan", "nav_msgs/msg/Path", typestore=ts)
        for i in range(6):
            msg = g["nav_msgs/msg/Odometry"](
                hdr(i, tm(100 + i, 0), "odom"), "base_link",
                g["geometry_msgs/msg/PoseWithCovariance"](pose(pt(float(i), 0.0, 0.0), q), cov),
                g["geometry_msgs/msg/TwistWithCovariance"](g["geometry_msgs/msg/Twist"](
                    g["geometry_msgs/msg/Vector3"](1.0, 0.0, 0.0),
                    g["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)), cov))
            t = 10**9 * (i + 1)
            w.write(odom, t, ts.serialize_ros1(msg, "nav_msgs/msg/Odometry"))
            if i in (1, 3):
                w.write(glob_, t + 1, ts.serialize_ros1(
                    path_msg(i, "odom", [(float(i), 0.0), (float(i), 10.0 + i)]),
                    "nav_msgs/msg/Path"))
                w.write(local, t + 2, ts.serialize_ros1(
                    path_msg(i, "base_link", [(0.0, 0.0), (2.0, 1.0)]), "nav_msgs/msg/Path"))


def test_bags_routes_ranked_and_moved_into_the_world_frame(tmp_path: Path) -> None:
    from rosbags.convert import convert

    from anchortools.ingest.bag_reader import read_ros1, read_ros2
    from anchortools.ingest.base import IngestOptions
    from anchortools.ingest.mcap_reader import read_mcap

    bag = tmp_path / "plans.bag"
    _write_ros1_with_plans(bag)
    cases = [(read_ros1, bag)]
    for storage in ("sqlite3", "mcap"):
        dst = tmp_path / f"plans_{storage}"
        convert([bag], dst, storage, 8, None, "none", None, None, [], [], [], [])
        cases.append((read_ros2, dst))
    cases.append((read_mcap, next((tmp_path / "plans_mcap").glob("*.mcap"))))  # CDR in MCAP
    for fn, path in cases:
        raw = next(iter(fn(path, IngestOptions())))
        src = raw.info["route_source"]
        assert src["topic"] == "/move_base/GlobalPlanner/plan" and src["messages"] == 2
        assert [c["topic"] for c in src["candidates"]] == ["/move_base/local_plan"]
        r = raw.routes
        np.testing.assert_array_equal(r.seq, [0, 0, 1, 1])
        np.testing.assert_array_equal(r.t_ns, np.repeat([101, 103], 2) * 10**9)
        np.testing.assert_allclose(np.stack([r.x, r.y], 1), [[1, 0], [1, 11], [3, 0], [3, 13]])
        # the local plan is in base_link: ego at (i, 0) heading +y, so (2, 1) -> (i - 1, 2)
        raw = next(iter(fn(path, IngestOptions(route_topic="/move_base/local_plan"))))
        np.testing.assert_allclose(np.stack([raw.routes.x, raw.routes.y], 1),
                                   [[1, 0], [0, 2], [3, 0], [2, 2]], atol=1e-9)


def test_pruned_projection_equals_the_search_over_every_segment(monkeypatch) -> None:
    from anchortools.normalize import route_nav as rn

    rng = np.random.default_rng(11)
    for _ in range(3):
        xy = _wiggly_route(rng) * rng.uniform(0.3, 1.0)  # tighter: the route crosses itself
        route = prepare_route(xy[:, 0], xy[:, 1], SPEC)
        k = rng.integers(0, len(xy), 700)
        x0 = np.r_[xy[k, 0] + rng.normal(0, 3, 700), rng.uniform(-900, 900, 100)]
        y0 = np.r_[xy[k, 1] + rng.normal(0, 3, 700), rng.uniform(-900, 900, 100)]
        yaw0 = rng.uniform(-np.pi, np.pi, 800)
        fast = rn.project_onto_route(route, x0, y0, yaw0)
        monkeypatch.setattr(rn, "_LOCAL_M", -1.0)  # no local pass: every segment, every block
        full = rn.project_onto_route(route, x0, y0, yaw0)
        monkeypatch.undo()
        for a, b in zip(fast, full, strict=True):
            np.testing.assert_array_equal(a, b)


def test_projection_when_a_box_distance_rounds_above_the_point_distance(monkeypatch) -> None:
    """A nearly vertical segment (dx = -2e-16, from a drive episode) whose bounding box's
    distance rounds one ulp above the distance of its nearest point: the pruned search used
    to keep no segment at all and crash. It must give the full search's answer."""
    from anchortools.normalize import route_nav as rn

    route = prepare_route(np.array([1.9999999999999798, 1.9999999999999796]),
                          np.array([109.60273978615606, 111.60273978615606]), SPEC)
    assert route is not None
    pose = ([0.4252490538742856], [111.45724285967948], [1.600041305655618])
    fast = rn.project_onto_route(route, *pose)
    monkeypatch.setattr(rn, "_LOCAL_M", -1.0)
    full = rn.project_onto_route(route, *pose)
    for a, b in zip(fast, full, strict=True):
        np.testing.assert_array_equal(a, b)
    assert fast[4][0] == pytest.approx(2.0 - 0.4252490538742856, abs=1e-9)
