"""MCAP reader: real nav2 log against an independent mcap_ros2 read, fast path against the
library path, every encoding (ROS 2, ROS 1, protobuf, JSON) written from real content, and
robustness (empty, random, truncated, no pose source, unknown encodings, conformance files)."""

from __future__ import annotations

import io
import json
import math
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from anchortools.errors import InputError
from anchortools.ingest.base import IngestOptions
from anchortools.ingest.mcap_reader import read_mcap

REPO = Path(__file__).resolve().parents[1]


def _read(path: Path, **kw) -> object:
    fast = kw.pop("fast", True)
    logs = list(read_mcap(path, IngestOptions(**kw), fast=fast))
    assert len(logs) == 1
    return logs[0]


def _yaw(qx, qy, qz, qw) -> float:
    return math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


@pytest.fixture(scope="module")
def nav2(shared_data: Path) -> Path:
    return shared_data / "evo" / "nav2_turtlebot.mcap"


@pytest.fixture(scope="module")
def nav2_ref(nav2: Path) -> dict[str, object]:
    """/odom and /amcl_pose decoded independently with mcap_ros2 (float64, Python objects)."""
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, dict[str, list]] = {}
    schema_text = {}
    with open(nav2, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, ch, m, msg in reader.iter_decoded_messages(
            topics=["/odom", "/amcl_pose"], log_time_order=False
        ):
            schema_text[ch.topic] = (schema.name, schema.data.decode())
            d = out.setdefault(ch.topic, {k: [] for k in
                                          ("h", "log", "x", "y", "z", "yaw", "speed", "msg")})
            st = msg.header.stamp
            d["h"].append(st.sec * 10**9 + st.nanosec)
            d["log"].append(m.log_time)
            p = msg.pose.pose.position
            q = msg.pose.pose.orientation
            d["x"].append(p.x)
            d["y"].append(p.y)
            d["z"].append(p.z)
            d["yaw"].append(_yaw(q.x, q.y, q.z, q.w))
            if ch.topic == "/odom":
                v = msg.twist.twist.linear
                d["speed"].append(math.sqrt(v.x**2 + v.y**2 + v.z**2))
                d["msg"].append((msg.header.frame_id, msg.child_frame_id, (st.sec, st.nanosec),
                                 (p.x, p.y, p.z), (q.x, q.y, q.z, q.w), (v.x, v.y, v.z)))
    ref = {t: {k: np.array(v) if k != "msg" else v for k, v in d.items()} for t, d in out.items()}
    ref["schemas"] = schema_text
    return ref


def _same_poses(log, t_ns, x, y, yaw, z=None, tol=1e-9) -> None:
    p = log.poses
    assert len(p) == len(t_ns)
    np.testing.assert_array_equal(p.t_ns, np.asarray(t_ns, dtype=np.int64))
    np.testing.assert_allclose(p.x, x, atol=tol, rtol=0)
    np.testing.assert_allclose(p.y, y, atol=tol, rtol=0)
    if z is not None:
        np.testing.assert_allclose(p.z, z, atol=tol, rtol=0)
    d = np.angle(np.exp(1j * (p.yaw - np.asarray(yaw))))
    assert np.max(np.abs(d)) < 1e-9 + tol


# --------------------------------------------------------------------------- the real log


def test_nav2_default_clock_is_header_and_matches_independent_read(nav2, nav2_ref):
    log = _read(nav2)
    ref = nav2_ref["/odom"]
    assert log.format == "mcap" and log.log_id == "nav2_turtlebot"
    assert log.info["pose_source"] == {"topic": "/odom", "type": "nav_msgs/msg/Odometry",
                                       "frame": "odom", "child_frame": "base_link"}
    assert log.info["clock"] == "header" and log.info["world_frame"] == "odom"
    assert log.info["reader_path"] == "fast"
    assert {c["topic"] for c in log.info["candidates"]} >= {"/amcl_pose"}
    assert len(log.poses) == 2639
    # sim-time stamps (~928 s), not the 2026 wall-clock log times
    assert 900e9 < log.poses.t_ns[0] < 1000e9
    _same_poses(log, ref["h"], ref["x"], ref["y"], ref["yaw"], ref["z"])
    np.testing.assert_allclose(log.poses.speed, ref["speed"], rtol=1e-6, atol=1e-7)
    o = np.argsort(log.poses.t_ns, kind="stable")
    length = np.sum(np.hypot(np.diff(log.poses.x[o]), np.diff(log.poses.y[o])))
    assert abs(length - 34.3) < 0.1


def test_nav2_log_clock_and_amcl_topic(nav2, nav2_ref):
    log = _read(nav2, clock="log")
    assert log.info["clock"] == "log"
    np.testing.assert_array_equal(log.poses.t_ns, nav2_ref["/odom"]["log"])
    assert log.poses.t_ns[0] > 1.7e18  # 2026 wall clock
    amcl = _read(nav2, topic="/amcl_pose")
    ref = nav2_ref["/amcl_pose"]
    assert amcl.info["pose_source"]["frame"] == "map" and len(amcl.poses) == 135
    _same_poses(amcl, ref["h"], ref["x"], ref["y"], ref["yaw"])
    assert np.all(np.isnan(amcl.poses.speed))


def test_nav2_fast_and_library_paths_identical(nav2):
    fast, slow = _read(nav2), _read(nav2, fast=False)
    assert fast.info["decoding"]["vectorised"] == 2639
    assert slow.info["reader_path"] == "library" and slow.info["decoding"]["vectorised"] == 0
    for k in ("t_ns", "x", "y", "z", "yaw", "speed"):
        np.testing.assert_array_equal(getattr(fast.poses, k), getattr(slow.poses, k))
    assert fast.info["pose_source"] == slow.info["pose_source"]


def test_nav2_tf_chain_topic(nav2, nav2_ref):
    log = _read(nav2, topic="/tf")
    assert log.info["reader_path"] == "library"
    assert log.info["pose_source"]["topic"] == "/tf" and len(log.poses) > 100
    assert log.info["clock"] == "header"


# --------------------------------------------------------------------------- writing helpers


def _odom_rows(nav2_ref):
    return nav2_ref["/odom"]["msg"], nav2_ref["/odom"]["log"]


def _write_ros2(path: Path, nav2_ref, *, chunk_size=1024 * 1024, images=False,
                compression=CompressionType.ZSTD, **writer_kw) -> None:
    """The real /odom messages re-encoded with mcap_ros2 (and optionally fake camera frames)."""
    from mcap_ros2._dynamic import serialize_dynamic

    name, text = nav2_ref["schemas"]["/odom"]
    enc = serialize_dynamic(name, text)[name]
    img_def = ("std_msgs/Header header\nstring format\nuint8[] data\n" + "=" * 80 +
               "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" +
               "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
    img_enc = serialize_dynamic("sensor_msgs/msg/CompressedImage", img_def)[
        "sensor_msgs/msg/CompressedImage"]
    rows, logs = _odom_rows(nav2_ref)
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=compression, **writer_kw)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(name, "ros2msg", text.encode())
        cid = w.register_channel("/odom", "cdr", sid)
        if images:
            isid = w.register_schema("sensor_msgs/msg/CompressedImage", "ros2msg", img_def.encode())
            icid = w.register_channel("/cam/compressed", "cdr", isid)
            blob = bytes(random.Random(0).randbytes(20000))
        for i, ((frame, child, st, p, q, v), lt) in enumerate(zip(rows, logs, strict=True)):
            msg = {"header": {"stamp": {"sec": st[0], "nanosec": st[1]}, "frame_id": frame},
                   "child_frame_id": child,
                   "pose": {"pose": {"position": dict(zip("xyz", p, strict=True)),
                                     "orientation": dict(zip("xyzw", q, strict=True))},
                            "covariance": [0.0] * 36},
                   "twist": {"twist": {"linear": dict(zip("xyz", v, strict=True)),
                                       "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                             "covariance": [0.0] * 36}}
            w.add_message(cid, int(lt), enc(msg), int(lt), sequence=i)
            if images and i % 3 == 0:
                im = {"header": {"stamp": {"sec": st[0], "nanosec": st[1]}, "frame_id": "cam"},
                      "format": "jpeg", "data": blob}
                w.add_message(icid, int(lt) + 1, img_enc(im), int(lt) + 1, sequence=i)
        w.finish()


# --------------------------------------------------------------------------- encodings


def test_ros2_rewritten_indexed_unindexed_and_lz4_agree(nav2_ref, tmp_path):
    ref = nav2_ref["/odom"]
    variants = {
        "zstd_small_chunks": {"chunk_size": 16 * 1024},
        "lz4": {"compression": CompressionType.LZ4, "chunk_size": 64 * 1024},
        "uncompressed": {"compression": CompressionType.NONE, "chunk_size": 64 * 1024},
        "no_index": {"index_types": IndexType.NONE, "use_summary_offsets": False,
                     "use_statistics": False, "repeat_channels": False, "repeat_schemas": False},
        "no_chunks": {"use_chunking": False},
    }
    paths = {}
    for name, kw in variants.items():
        paths[name] = tmp_path / f"{name}.mcap"
        _write_ros2(paths[name], nav2_ref, images=True, **kw)
    for name, p in paths.items():
        log = _read(p)
        _same_poses(log, ref["h"], ref["x"], ref["y"], ref["yaw"], ref["z"])
        assert log.frames is not None and len(log.frames) == (len(ref["h"]) + 2) // 3
        assert set(log.frames.format) == {"jpeg"}
        assert log.warnings == []
        expect = "fast" if name in ("zstd_small_chunks", "lz4", "uncompressed") else None
        if expect:
            assert log.info["reader_path"] == "fast", name
        else:
            assert log.info["reader_path"] != "fast", name
        slow = _read(p, fast=False)
        np.testing.assert_array_equal(slow.poses.x, log.poses.x)
        np.testing.assert_array_equal(slow.frames.t_ns, log.frames.t_ns)


def test_ros1_encoding_from_real_groundtruth_bag(shared_data, tmp_path):
    """evo's ROS_example.bag groundtruth (read by rosbags) written with mcap_ros1.writer."""
    from mcap_ros1.writer import Writer as Ros1Writer
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    text, _md5 = ts.generate_msgdef("geometry_msgs/msg/PoseStamped", ros_version=1)

    class _Msg:  # what mcap_ros1.writer expects of a genpy message
        _type = "geometry_msgs/PoseStamped"
        _full_text = text

        def __init__(self, raw: bytes) -> None:
            self.raw = raw

        def serialize(self, buf: io.BytesIO) -> None:
            buf.write(self.raw)

    out = tmp_path / "groundtruth_ros1.mcap"
    ref = {"t": [], "x": [], "y": [], "yaw": []}
    with AnyReader([shared_data / "evo" / "ROS_example.bag"]) as r, open(out, "wb") as fh:
        w = Ros1Writer(fh, chunk_size=64 * 1024)
        conns = [c for c in r.connections if c.topic == "groundtruth"]
        for conn, t, raw in r.messages(connections=conns):
            m = r.deserialize(raw, conn.msgtype)
            st = m.header.stamp
            ref["t"].append(st.sec * 10**9 + st.nanosec)
            p, q = m.pose.position, m.pose.orientation
            ref["x"].append(p.x)
            ref["y"].append(p.y)
            ref["yaw"].append(_yaw(q.x, q.y, q.z, q.w))
            w.write_message("groundtruth", _Msg(bytes(raw)), log_time=t, publish_time=t)
        w.finish()
    assert len(ref["t"]) == 12765
    for fast in (True, False):
        log = _read(out, fast=fast)
        assert log.info["pose_source"]["topic"] == "groundtruth"
        assert log.info["container"]["topics"]["groundtruth"]["encoding"] == "ros1"
        _same_poses(log, ref["t"], ref["x"], ref["y"], ref["yaw"])
    assert log.info["reader_path"] == "library"


def _pb_time(ns: int):
    from google.protobuf.timestamp_pb2 import Timestamp

    return Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)


def test_protobuf_foxglove_pose_transform_and_fix(nav2_ref, tmp_path):
    import pymap3d
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from foxglove_schemas_protobuf.Pose_pb2 import Pose
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from mcap_protobuf.writer import Writer as PbWriter

    ref = nav2_ref["/odom"]
    rows, logs = _odom_rows(nav2_ref)
    lat0, lon0, alt0 = 48.137, 11.575, 520.0
    files = {k: tmp_path / f"{k}.mcap" for k in ("pose", "tf", "fix")}
    with open(files["pose"], "wb") as f1, open(files["tf"], "wb") as f2, \
            open(files["fix"], "wb") as f3:
        w1, w2, w3 = PbWriter(f1), PbWriter(f2), PbWriter(f3)
        for (frame, child, st, p, q, _v), lt in zip(rows, logs, strict=True):
            ns = st[0] * 10**9 + st[1]
            pose = Pose(position=Vector3(x=p[0], y=p[1], z=p[2]),
                        orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
            w1.write_message("/ego/pose", PoseInFrame(timestamp=_pb_time(ns), frame_id=frame,
                                                      pose=pose), int(lt), int(lt))
            w2.write_message("/tf", FrameTransform(
                timestamp=_pb_time(ns), parent_frame_id=frame, child_frame_id=child,
                translation=Vector3(x=p[0], y=p[1], z=p[2]),
                rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])), int(lt), int(lt))
            lat, lon, alt = pymap3d.enu2geodetic(p[0], p[1], p[2], lat0, lon0, alt0)
            w3.write_message("/gps/fix", LocationFix(timestamp=_pb_time(ns), frame_id="gps",
                                                     latitude=lat, longitude=lon, altitude=alt),
                             int(lt), int(lt))
        for w in (w1, w2, w3):
            w.finish()
    log = _read(files["pose"])
    assert log.info["pose_source"]["type"] == "foxglove.PoseInFrame"
    _same_poses(log, ref["h"], ref["x"], ref["y"], ref["yaw"], ref["z"])
    tf = _read(files["tf"])
    assert tf.info["pose_source"]["frame"] == "odom"
    assert tf.info["pose_source"]["child_frame"] == "base_link"
    _same_poses(tf, ref["h"], ref["x"], ref["y"], ref["yaw"], tol=1e-7)
    fix = _read(files["fix"])
    assert fix.info["world_frame"].startswith("enu@")
    # ENU anchored at the first fix: positions relative to the first pose
    np.testing.assert_array_equal(fix.poses.t_ns, ref["h"])
    np.testing.assert_allclose(fix.poses.x, ref["x"] - ref["x"][0], atol=1e-3)
    np.testing.assert_allclose(fix.poses.y, ref["y"] - ref["y"][0], atol=1e-3)


def test_json_schema_channel(nav2_ref, tmp_path):
    ref = nav2_ref["/odom"]
    rows, logs = _odom_rows(nav2_ref)
    schema = {"type": "object", "title": "foxglove.PoseInFrame",
              "properties": {"timestamp": {"type": "object"}, "frame_id": {"type": "string"},
                             "pose": {"type": "object"}}}
    out = tmp_path / "json.mcap"
    with open(out, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        sid = w.register_schema("foxglove.PoseInFrame", "jsonschema", json.dumps(schema).encode())
        cid = w.register_channel("/ego/pose_json", "json", sid)
        for (frame, _c, st, p, q, _v), lt in zip(rows, logs, strict=True):
            msg = {"timestamp": {"sec": st[0], "nsec": st[1]}, "frame_id": frame,
                   "pose": {"position": dict(zip("xyz", p, strict=True)),
                            "orientation": dict(zip("xyzw", q, strict=True))}}
            w.add_message(cid, int(lt), json.dumps(msg).encode(), int(lt))
        w.finish()
    log = _read(out)
    assert log.info["container"]["topics"]["/ego/pose_json"]["encoding"] == "json"
    _same_poses(log, ref["h"], ref["x"], ref["y"], ref["yaw"], ref["z"])


# --------------------------------------------------------------------------- robustness


def test_empty_and_random_files(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        _read(empty)
    rnd = tmp_path / "random.mcap"
    rnd.write_bytes(np.random.default_rng(1).bytes(100_000))
    with pytest.raises(InputError, match="not an MCAP file"):
        _read(rnd)
    # random bytes after a valid magic: damage at once, nothing readable
    fake = tmp_path / "magic_then_noise.mcap"
    fake.write_bytes(b"\x89MCAP0\r\n" + np.random.default_rng(2).bytes(50_000))
    with pytest.raises(InputError, match="damaged"):
        _read(fake)


def test_truncated_files_yield_what_precedes_the_damage(nav2_ref, tmp_path):
    full = tmp_path / "full.mcap"
    _write_ros2(full, nav2_ref, chunk_size=32 * 1024)
    data = full.read_bytes()
    whole = _read(full)
    with open(full, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    assert len(chunks) > 5
    # in the middle of chunk 3, just after chunk 3 (and its message index), in the summary
    c3 = chunks[3]
    cuts = {
        "inside_chunk": c3.chunk_start_offset + c3.chunk_length // 2,
        "after_chunk": c3.chunk_start_offset + c3.chunk_length + c3.message_index_length,
        "in_summary": len(data) - 100,
    }
    for name, cut in cuts.items():
        p = tmp_path / f"cut_{name}.mcap"
        p.write_bytes(data[:cut])
        log = _read(p)
        assert log.warnings and "damaged MCAP" in log.warnings[0], name
        n = len(log.poses)
        assert 0 < n <= len(whole.poses)
        # exactly the messages of the complete chunks before the cut, in order
        np.testing.assert_array_equal(log.poses.t_ns, whole.poses.t_ns[:n])
        np.testing.assert_array_equal(log.poses.x, whole.poses.x[:n])
        if name != "in_summary":
            before = sum(1 for c in chunks if c.chunk_start_offset + c.chunk_length <= cut)
            # messages were written in time order: the complete chunks end at this log time
            last = chunks[before - 1].message_end_time
            assert n == int(np.sum(nav2_ref["/odom"]["log"] <= last))
        else:
            assert n == len(whole.poses)
    for cut in (8, 20, chunks[0].chunk_start_offset + 100):
        p = tmp_path / f"cut_{cut}.mcap"
        p.write_bytes(data[:cut])
        with pytest.raises(InputError, match="damaged"):
            _read(p)


def test_no_pose_source_lists_topics(tmp_path):
    p = tmp_path / "chatter.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        cid = w.register_channel("/chatter", "cdr", sid)
        w.add_message(cid, 1, b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00", 1)
        w.finish()
    with pytest.raises(InputError, match=r"no pose source.*/chatter"):
        _read(p)


def test_unknown_encoding_names_topic_and_encoding(nav2_ref, tmp_path):
    p = tmp_path / "weird.mcap"
    with open(p, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        sid = w.register_schema("nav_msgs/msg/Odometry", "flatbuffer", b"\x00\x01")
        cid = w.register_channel("/odom", "flatbuffer", sid)
        w.add_message(cid, 1, b"\x00" * 64, 1)
        w.finish()
    with pytest.raises(InputError, match=r"/odom.*'flatbuffer'"):
        _read(p)
    # a CDR channel whose ros2msg schema does not parse
    q = tmp_path / "bad_schema.mcap"
    with open(q, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("geometry_msgs/msg/PoseStamped", "ros2msg", b"%% not a msg %%")
        cid = w.register_channel("/pose", "cdr", sid)
        w.add_message(cid, 1, b"\x00\x01\x00\x00" + b"\x00" * 64, 1)
        w.finish()
    with pytest.raises(InputError, match=r"/pose.*'cdr'"):
        _read(q)


def test_conformance_suite_files(shared_data):
    """Every file of the conformance folder: a clean InputError (no traceback, no hang)."""
    files = sorted((shared_data / "mcap-conformance").glob("*.mcap"))
    assert len(files) == 416
    for f in files:
        with pytest.raises(InputError) as err:
            _read(f)
        msg = str(err.value)
        assert "\n" not in msg and ("no pose source" in msg or "Git LFS pointer" in msg), msg


def _conformance_like(path: Path, kind: str, **kw) -> None:
    with open(path, "wb") as fh:
        w = Writer(fh, **kw)
        w.start(profile="", library="")
        if kind in ("OneMessage", "TenMessages", "OneSchemalessMessage"):
            sid = 0 if kind == "OneSchemalessMessage" else w.register_schema("Example", "c",
                                                                             b"\x04\x05\x06")
            cid = w.register_channel("example", "a", sid, {"foo": "bar"})
            for i in range(10 if kind == "TenMessages" else 1):
                w.add_message(cid, 2 + i, b"\x01\x02\x03", 1 + i, sequence=10 + i)
        elif kind == "OneAttachment":
            w.add_attachment(2, 1, "myFile", "application/octet-stream", b"\x01\x02\x03")
        elif kind == "OneMetadata":
            w.add_metadata("myMetadata", {"foo": "bar"})
        w.finish()


def test_generated_record_layouts_give_no_pose_source(tmp_path):
    """Every record layout the mcap writer can produce (the conformance suite's variants)."""
    kinds = ("NoData", "OneMessage", "TenMessages", "OneSchemalessMessage", "OneAttachment",
             "OneMetadata")
    layouts = []
    for chunked in (True, False):
        for comp in (CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD):
            if not chunked and comp != CompressionType.NONE:
                continue
            for idx in (IndexType.NONE, IndexType.ALL, IndexType.CHUNK, IndexType.MESSAGE):
                for rep in (True, False):
                    for stats in (True, False):
                        layouts.append(dict(use_chunking=chunked, compression=comp,
                                            index_types=idx, repeat_channels=rep,
                                            repeat_schemas=rep, use_statistics=stats,
                                            use_summary_offsets=stats))
    n = 0
    for kind in kinds:
        for i, kw in enumerate(layouts):
            p = tmp_path / f"{kind}-{i}.mcap"
            _conformance_like(p, kind, **kw)
            with pytest.raises(InputError, match="no pose source"):
                _read(p)
            n += 1
    assert n == len(kinds) * len(layouts)


def test_constant_memory_on_a_large_file(nav2_ref, tmp_path):
    """A ~120 MB MCAP (poses + 20 kB camera frames): the read adds far less than the file."""
    p = tmp_path / "big.mcap"
    # repeat the real odometry with shifted times until the file is large
    from mcap_ros2._dynamic import serialize_dynamic

    name, text = nav2_ref["schemas"]["/odom"]
    enc = serialize_dynamic(name, text)[name]
    rows, logs = _odom_rows(nav2_ref)
    raw = []
    for frame, child, st, p3, q, v in rows:
        raw.append(enc({"header": {"stamp": {"sec": st[0], "nanosec": st[1]}, "frame_id": frame},
                        "child_frame_id": child,
                        "pose": {"pose": {"position": dict(zip("xyz", p3, strict=True)),
                                          "orientation": dict(zip("xyzw", q, strict=True))},
                                 "covariance": [0.0] * 36},
                        "twist": {"twist": {"linear": dict(zip("xyz", v, strict=True)),
                                            "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                                  "covariance": [0.0] * 36}}))
    rng = np.random.default_rng(0)  # JPEG-like entropy: zstd cannot shrink the frames
    head = b"\x00\x01\x00\x00" + b"\x00" * 8 + b"\x04\x00\x00\x00cam\x00" \
        + b"\x05\x00\x00\x00jpeg\x00" + b"\x00\x00\x00" + (40_000).to_bytes(4, "little")
    imgs = [head + rng.bytes(40_000) for _ in range(64)]
    reps = 0
    with open(p, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="test")
        cid = w.register_channel("/odom", "cdr", w.register_schema(name, "ros2msg", text.encode()))
        icid = w.register_channel("/cam", "cdr", w.register_schema(
            "sensor_msgs/msg/CompressedImage", "ros2msg", b"std_msgs/Header header\n"))
        while fh.tell() < 120e6:
            base = reps * 100 * 10**9
            for i, r in enumerate(raw):
                w.add_message(cid, int(logs[i]) + base, r, int(logs[i]) + base)
                if i % 10 == 0:
                    w.add_message(icid, int(logs[i]) + base + 1, imgs[(i // 10) % 64],
                                  int(logs[i]) + base + 1)
            reps += 1
        w.finish()
    code = (
        "import sys, pathlib; sys.path.insert(0, {root!r});"
        "from anchortools.ingest.base import IngestOptions;"
        "from anchortools.ingest.mcap_reader import read_mcap;"
        "import mcap_ros2.decoder, mcap_ros1.decoder, mcap_protobuf.decoder, zstandard;"
        "{body}"
        "print([int(ln.split()[1]) / 1024 for ln in open('/proc/self/status')"
        " if ln.startswith('VmHWM')][0])"
    )
    body = ("[log] = list(read_mcap(pathlib.Path({p!r}), IngestOptions(clock='log'), fast={f}));"
            "assert len(log.poses) == {n}; assert log.info['reader_path'] == {path!r};")
    rss = []
    for b in ("", body.format(p=str(p), f=True, n=reps * len(raw), path="fast"),
              body.format(p=str(p), f=False, n=reps * len(raw), path="library")):
        res = subprocess.run([sys.executable, "-c", code.format(root=str(REPO), body=b)],
                             capture_output=True, text=True, check=True)
        rss.append(float(res.stdout.split()[-1]))
    size_mb = p.stat().st_size / 1e6
    assert size_mb > 120
    for grown in (rss[1] - rss[0], rss[2] - rss[0]):
        assert grown < 40, f"read grew RSS by {grown:.0f} MB on a {size_mb:.0f} MB file"
