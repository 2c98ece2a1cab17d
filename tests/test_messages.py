"""Message semantics (anchortools.ingest.messages) and the vectorised CDR decoder."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from anchortools.errors import InputError
from anchortools.ingest.base import IngestOptions
from anchortools.ingest.cdr_fast import decode_pose_cdr, decode_pose_ros1, peek_image
from anchortools.ingest.messages import (
    LogAssembler,
    canonical_type,
    choose_clock,
    fixes_to_enu,
    header_stamps_valid,
    rank_pose_sources,
    solve_tf_chain,
    stamp_ns,
)

TS2 = get_typestore(Stores.ROS2_HUMBLE)


def _to_ros2(msg):
    """A ROS1-typestore message rebuilt with the ROS2 Humble classes (drops header.seq)."""
    cls = TS2.types[msg.__msgtype__]
    kw = {}
    for name in cls.__dataclass_fields__:
        v = getattr(msg, name)
        kw[name] = _to_ros2(v) if hasattr(v, "__msgtype__") else v
    return cls(**kw)


def _read_topic(path: Path, topic: str):
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        out = [(raw, r.deserialize(raw, c.msgtype)) for c, _, raw in r.messages(conns)]
        return conns[0].msgtype, out


# ----------------------------------------------------------------------------- names / ranking


@pytest.mark.parametrize(
    ("name", "want"),
    [
        ("nav_msgs/Odometry", "nav_msgs/msg/Odometry"),
        ("nav_msgs/msg/Odometry", "nav_msgs/msg/Odometry"),
        ("nav_msgs::msg::dds_::Odometry_", "nav_msgs/msg/Odometry"),
        ("foxglove.PoseInFrame", "foxglove.PoseInFrame"),
        ("foxglove_msgs/msg/LocationFix", "foxglove.LocationFix"),
        ("tf2_msgs/TFMessage", "tf2_msgs/msg/TFMessage"),
    ],
)
def test_canonical_type(name: str, want: str) -> None:
    assert canonical_type(name) == want


def test_ranking_type_then_name_then_count() -> None:
    topics = {
        "ORB-SLAM": "geometry_msgs/PoseStamped",
        "groundtruth": "geometry_msgs/PoseStamped",
        "/fix": "sensor_msgs/NavSatFix",
        "/tf": "tf2_msgs/TFMessage",
        "/tf_static": "tf2_msgs/TFMessage",
        "/amcl_pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/imu": "sensor_msgs/Imu",
    }
    counts = {"ORB-SLAM": 9000, "groundtruth": 100, "/fix": 5, "/tf": 10, "/amcl_pose": 3}
    ranked = [s.topic for s in rank_pose_sources(topics, counts)]
    assert ranked == ["/amcl_pose", "groundtruth", "ORB-SLAM", "/tf", "/fix"]
    topics["/odom"] = "nav_msgs/Odometry"
    assert rank_pose_sources(topics, counts)[0].topic == "/odom"


def test_no_pose_source_and_bad_topic() -> None:
    with pytest.raises(InputError, match=r"no pose source; topics: /imu \[sensor_msgs/msg/Imu\]"):
        LogAssembler("x.bag", {"/imu": "sensor_msgs/Imu"})
    topics = {"/odom": "nav_msgs/Odometry", "/imu": "sensor_msgs/Imu"}
    with pytest.raises(InputError, match=r"'/nope' not in the log; pose candidates: /odom"):
        LogAssembler("x.bag", topics, IngestOptions(topic="/nope"))
    with pytest.raises(InputError, match="not a pose type"):
        LogAssembler("x.bag", topics, IngestOptions(topic="/imu"))


# ----------------------------------------------------------------------------- clock


def test_clock_rules() -> None:
    log = np.arange(100, dtype=np.int64) * 10**8 + 1_700_000_000 * 10**9
    sim = np.arange(100, dtype=np.int64) * 10**8 + 928 * 10**9
    assert choose_clock(sim, log) == ("header", None)
    assert choose_clock(np.zeros(100, np.int64), log)[0] == "log"
    assert choose_clock(np.full(100, 5, np.int64), log)[0] == "log"
    jitter = sim.copy()
    jitter[5] = jitter[4] - 1000  # 1 us back: jitter, tolerated
    assert header_stamps_valid(jitter)[0]
    back = sim.copy()
    back[50:] -= 10**9  # a 1 s jump back
    clock, warn = choose_clock(back, log)
    assert clock == "log" and "back" in warn
    assert choose_clock(sim, log, "log") == ("log", None)


def test_stamp_spellings() -> None:
    assert stamp_ns({"sec": 3, "nanosec": 5}) == 3_000_000_005
    assert stamp_ns({"secs": 3, "nsecs": 5}) == 3_000_000_005
    assert stamp_ns({"seconds": 3, "nanos": 5}) == 3_000_000_005


# ----------------------------------------------------------------------------- dicts / protobuf


def test_json_dict_messages_and_log_clock() -> None:
    asm = LogAssembler("j.json", {"/odom": "nav_msgs/Odometry"})
    for i in range(5):
        msg = {
            "header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "odom"},
            "child_frame_id": "base_link",
            "pose": {"pose": {"position": {"x": float(i), "y": 2.0 * i, "z": 0.0},
                              "orientation": {"x": 0, "y": 0, "z": math.sin(0.25),
                                              "w": math.cos(0.25)}}},
            "twist": {"twist": {"linear": {"x": 3.0, "y": 4.0, "z": 0.0}}},
        }
        asm.add("/odom", msg, 1_000 + i)
    raw = asm.finish("j", Path("j.json"), "json")
    assert raw.info["clock"] == "log" and raw.warnings  # zero header stamps
    np.testing.assert_array_equal(raw.poses.t_ns, 1_000 + np.arange(5))
    np.testing.assert_allclose(raw.poses.yaw, 0.5)
    np.testing.assert_allclose(raw.poses.speed, 5.0)
    assert raw.info["pose_source"]["child_frame"] == "base_link"


def test_foxglove_protobuf_pose_in_frame() -> None:
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    asm = LogAssembler("f.mcap", {"/pose": "foxglove.PoseInFrame"})
    for i in range(3):
        m = PoseInFrame(frame_id="map")
        m.timestamp.seconds, m.timestamp.nanos = 10 + i, 7
        m.pose.position.x, m.pose.position.y = 1.0 * i, -1.0 * i
        m.pose.orientation.z, m.pose.orientation.w = math.sin(-0.4), math.cos(-0.4)
        asm.add("/pose", m, 99 + i)
    raw = asm.finish("f", Path("f.mcap"), "mcap")
    np.testing.assert_array_equal(raw.poses.t_ns, (10 + np.arange(3)) * 10**9 + 7)
    np.testing.assert_allclose(raw.poses.yaw, -0.8)
    assert raw.info["world_frame"] == "map" and raw.info["clock"] == "header"


def test_detection3d_agents_velocity_by_finite_differences() -> None:
    topics = {"/odom": "nav_msgs/Odometry", "/dets": "vision_msgs/msg/Detection3DArray"}
    asm = LogAssembler("a.mcap", topics)
    assert asm.role("/dets") == "agents"
    for i in range(4):
        t = {"sec": 100 + i, "nanosec": 0}
        asm.add("/odom", {"header": {"stamp": t, "frame_id": "odom"}, "child_frame_id": "base_link",
                          "pose": {"pose": {"position": {"x": 0, "y": 0, "z": 0},
                                            "orientation": {"w": 1.0}}}}, i)
        det = {"header": {"stamp": t, "frame_id": "odom"}, "id": "car7",
               "results": [{"hypothesis": {"class_id": "car", "score": 0.9}}],
               "bbox": {"center": {"position": {"x": 2.0 * i, "y": 1.0, "z": 0},
                                   "orientation": {"w": 1.0}},
                        "size": {"x": 4.5, "y": 1.8, "z": 1.5}}}
        asm.add("/dets", {"header": {"stamp": t, "frame_id": "odom"}, "detections": [det]}, i)
    raw = asm.finish("a", Path("a.mcap"), "mcap")
    a = raw.agents
    assert a is not None and len(a) == 4
    assert set(a.category) == {"car"} and set(a.agent_id) == {"car7"}
    np.testing.assert_allclose(a.vx, 2.0)
    np.testing.assert_allclose(a.vy, 0.0, atol=1e-12)
    np.testing.assert_allclose(a.length, 4.5)
    np.testing.assert_allclose(a.width, 1.8)


# ----------------------------------------------------------------------------- TF chain


def _yaw_q(yaw: float) -> tuple[float, ...]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def test_tf_chain_interpolates_and_never_extrapolates() -> None:
    # map->odom at 0 s and 10 s (rotating 0 -> 0.2 rad, translating), odom->base at 1 Hz 0..12 s
    t_mo = np.array([0, 10], dtype=np.int64) * 10**9
    v_mo = np.array([(0, 0, 0, *_yaw_q(0.0)), (10, 0, 0, *_yaw_q(0.2))])
    t_ob = np.arange(13, dtype=np.int64) * 10**9
    v_ob = np.array([(float(k), 1.0, 0, *_yaw_q(0.1)) for k in range(13)])
    wheel = (np.arange(13, dtype=np.int64) * 10**9, np.tile([0, 0.2, 0, *_yaw_q(1.0)], (13, 1)))
    out = solve_tf_chain(
        {("map", "odom"): (t_mo, v_mo), ("odom", "base_footprint"): (t_ob, v_ob),
         ("base_link", "left_wheel"): wheel},
        {("base_footprint", "base_link"): np.array([0.5, 0, 0, *_yaw_q(0.0)]),
         ("base_link", "laser"): np.array([0.1, 0, 0.3, *_yaw_q(3.0)])},
    )
    assert out["chain"] == ["map", "odom", "base_footprint", "base_link"]
    assert out["dropped"] == 2  # 11 s and 12 s are past map->odom's last stamp
    assert len(out["t_ns"]) == 11
    # independent float64 reference at t = 5 s: map->odom interpolated halfway
    k = 5
    a = 0.1  # slerp halfway between yaw 0 and 0.2
    tx, ty = 5.0, 0.0
    bx, by = float(k), 1.0
    px = tx + math.cos(a) * bx - math.sin(a) * by
    py = ty + math.sin(a) * bx + math.cos(a) * by
    yaw = a + 0.1
    px, py = px + math.cos(yaw) * 0.5, py + math.sin(yaw) * 0.5
    i = int(np.flatnonzero(out["t_ns"] == k * 10**9)[0])
    assert out["x"][i] == pytest.approx(px, abs=1e-9)
    assert out["y"][i] == pytest.approx(py, abs=1e-9)
    assert out["yaw"][i] == pytest.approx(yaw, abs=1e-9)


# ----------------------------------------------------------------------------- GNSS


def test_fixes_to_enu_yaw_from_motion() -> None:
    lat0, lon0 = 42.3758, -71.1474
    # 10 fixes heading north-east at 1 m steps, the first 3 standing still
    d = np.r_[0, 0, 0, np.arange(1, 8)].astype(float)
    lat = lat0 + d * math.cos(math.pi / 4) / 111_000.0
    lon = lon0 + d * math.sin(math.pi / 4) / (111_000.0 * math.cos(math.radians(lat0)))
    enu = fixes_to_enu(lat, lon, np.zeros(10))
    assert enu["x"][0] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(enu["yaw"], math.pi / 4, atol=0.01)
    assert enu["yaw_carried"] == 3


# ----------------------------------------------------------------------------- vectorised CDR


@pytest.fixture(scope="module")
def real_messages(shared_data: Path):
    rl = shared_data / "robot_localization" / "test1.bag"
    return {
        "odom": _read_topic(rl, "/husky_velocity_controller/odom"),
        "fix": _read_topic(rl, "/fix"),
        "pose": _read_topic(shared_data / "evo" / "ROS_example.bag", "groundtruth"),
    }


def _reference(typ: str, msg) -> dict[str, float]:
    ref = {"stamp_ns": msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec}
    if typ == "sensor_msgs/msg/NavSatFix":
        ref.update(status=msg.status.status, latitude=msg.latitude, longitude=msg.longitude,
                   altitude=msg.altitude)
        return ref
    pose = msg.pose.pose if typ == "nav_msgs/msg/Odometry" else msg.pose
    p, q = pose.position, pose.orientation
    ref.update(x=p.x, y=p.y, z=p.z, qx=q.x, qy=q.y, qz=q.z, qw=q.w)
    if typ == "nav_msgs/msg/Odometry":
        v = msg.twist.twist.linear
        ref.update(vx=v.x, vy=v.y, vz=v.z)
    return ref


@pytest.mark.parametrize("which", ["odom", "fix", "pose"])
@pytest.mark.parametrize("encoding", ["ros1", "cdr_le", "cdr_be"])
def test_vectorised_decoder_matches_rosbags_on_every_message(real_messages, which, encoding):
    typ, items = real_messages[which]
    msgs = [m for _, m in items]
    if encoding == "ros1":
        cols = decode_pose_ros1([raw for raw, _ in items], typ)
    else:
        m2 = [_to_ros2(m) for m in msgs]
        payloads = [TS2.serialize_cdr(m, typ, little_endian=encoding == "cdr_le") for m in m2]
        # the reference for CDR is rosbags' own CDR deserializer
        msgs = [TS2.deserialize_cdr(p, typ) for p in payloads]
        cols = decode_pose_cdr(payloads, typ)
    assert cols is not None
    for k, (_, msg) in enumerate(zip(items, msgs, strict=True)):
        for key, val in _reference(typ, msg).items():
            assert cols[key][k] == val, (key, k)
    assert cols["frame_id"] == msgs[0].header.frame_id


def _odom_cdr(frame: str, child: str, big: bool, t: int = 7) -> tuple[bytes, object]:
    Odom = TS2.types["nav_msgs/msg/Odometry"]
    H, T = TS2.types["std_msgs/msg/Header"], TS2.types["builtin_interfaces/msg/Time"]
    g = TS2.types
    pose = g["geometry_msgs/msg/Pose"](
        g["geometry_msgs/msg/Point"](1.5 + t, -2.0, 0.25),
        g["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.6, 0.8),
    )
    cov = np.arange(36, dtype=np.float64)
    tw = g["geometry_msgs/msg/Twist"](g["geometry_msgs/msg/Vector3"](3.0, 4.0, 12.0),
                                     g["geometry_msgs/msg/Vector3"](0.0, 0.0, 1.0))
    msg = Odom(H(T(t, 123), frame), child, g["geometry_msgs/msg/PoseWithCovariance"](pose, cov),
               g["geometry_msgs/msg/TwistWithCovariance"](tw, cov))
    return bytes(TS2.serialize_cdr(msg, "nav_msgs/msg/Odometry", little_endian=not big)), msg


@pytest.mark.parametrize("big", [False, True])
def test_vectorised_decoder_odd_alignment_mixed_lengths(big: bool) -> None:
    # frame ids of 1..9 chars put the doubles at every alignment offset
    frames = ["o" * k for k in range(1, 10)]
    items = [_odom_cdr(f, "b" * (k % 4 + 1), big, t=k) for k, f in enumerate(frames)]
    payloads = [p for p, _ in items]
    cols = decode_pose_cdr(payloads, "nav_msgs/msg/Odometry")
    assert cols is not None
    for k, (p, _) in enumerate(items):
        ref = TS2.deserialize_cdr(p, "nav_msgs/msg/Odometry")
        assert cols["x"][k] == ref.pose.pose.position.x
        assert cols["qz"][k] == ref.pose.pose.orientation.z
        assert cols["vz"][k] == ref.twist.twist.linear.z
        assert cols["stamp_ns"][k] == k * 10**9 + 123
    # a mixed-endian batch decodes too
    le = [_odom_cdr("odom", "base", False, t=1)[0], _odom_cdr("odom", "base", True, t=2)[0]]
    mixed = decode_pose_cdr(le, "nav_msgs/msg/Odometry")
    assert mixed is not None and list(mixed["x"]) == [2.5, 3.5]


def test_vectorised_decoder_refuses_bad_layouts() -> None:
    good, _ = _odom_cdr("odom", "base_link", False)
    assert decode_pose_cdr([good[:-40]], "nav_msgs/msg/Odometry") is None  # truncated
    assert decode_pose_cdr([good + b"\0" * 16], "nav_msgs/msg/Odometry") is None  # too long
    assert decode_pose_cdr([b"\x00\x03" + good[2:]], "nav_msgs/msg/Odometry") is None  # PL_CDR
    bad_len = bytearray(good)
    bad_len[12:16] = struct.pack("<I", 10_000)  # frame_id length past the end
    assert decode_pose_cdr([bytes(bad_len)], "nav_msgs/msg/Odometry") is None
    assert decode_pose_cdr([good], "sensor_msgs/msg/Imu") is None  # not a fast type
    # the same message as a prefix plus its true length
    cols = decode_pose_cdr(
        (good[:412], np.array([0]), np.array([412])), "nav_msgs/msg/Odometry",
        full_lengths=np.array([len(good)]),
    )
    assert cols is not None and cols["vx"][0] == 3.0


def test_peek_image_header_and_format() -> None:
    g = TS2.types
    H, T = g["std_msgs/msg/Header"], g["builtin_interfaces/msg/Time"]
    ci = g["sensor_msgs/msg/CompressedImage"](H(T(5, 6), "cam"), "jpeg",
                                             np.zeros(100, np.uint8))
    raw = TS2.serialize_cdr(ci, "sensor_msgs/msg/CompressedImage")
    assert peek_image(raw, "sensor_msgs/msg/CompressedImage", cdr=True) == (5_000_000_006, "jpeg")
    im = g["sensor_msgs/msg/Image"](H(T(1, 2), "c"), 2, 3, "rgb8", 0, 9, np.zeros(18, np.uint8))
    raw = TS2.serialize_cdr(im, "sensor_msgs/msg/Image", little_endian=False)
    assert peek_image(raw, "sensor_msgs/msg/Image", cdr=True) == (1_000_000_002, "rgb8")
