"""ROS1 / ROS2 bag reader on the real bags in ../shared/data, conversions and bad input."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from anchortools.errors import InputError
from anchortools.geometry import quat_to_yaw
from anchortools.ingest.bag_reader import read_ros1, read_ros2
from anchortools.ingest.base import IngestOptions, RawLog


def _one(fn, path: Path, **opts) -> RawLog:
    logs = list(fn(path, IngestOptions(**opts)))
    assert len(logs) == 1
    return logs[0]


def _path3(p) -> float:
    return float(np.sum(np.sqrt(np.diff(p.x) ** 2 + np.diff(p.y) ** 2 + np.diff(p.z) ** 2)))


def _independent(path: Path, topic: str) -> dict[str, np.ndarray]:
    """Poses of a pose topic read with rosbags' own deserializer (header stamps)."""
    rows = []
    with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, _, raw in r.messages(conns):
            m = r.deserialize(raw, c.msgtype)
            pose = m.pose.pose if hasattr(m.pose, "pose") else m.pose
            p, q = pose.position, pose.orientation
            rows.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, p.x, p.y, p.z,
                         float(quat_to_yaw(q.x, q.y, q.z, q.w))))
    a = np.array(rows, dtype=object)
    return {"t": a[:, 0].astype(np.int64), "x": a[:, 1].astype(float),
            "y": a[:, 2].astype(float), "z": a[:, 3].astype(float), "yaw": a[:, 4].astype(float)}


def _assert_same_poses(raw: RawLog, ref: dict[str, np.ndarray]) -> None:
    p = raw.poses
    assert len(p) == len(ref["t"])
    np.testing.assert_array_equal(p.t_ns, ref["t"])
    for k in ("x", "y", "z", "yaw"):
        np.testing.assert_allclose(getattr(p, k), ref[k], rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- real bags


def test_ros_example_groundtruth_chosen(shared_data: Path) -> None:
    path = shared_data / "evo" / "ROS_example.bag"
    raw = _one(read_ros1, path)
    assert raw.info["pose_source"]["topic"] == "groundtruth"
    assert {c["topic"] for c in raw.info["candidates"]} == {"ORB-SLAM", "S-PTAM"}
    assert raw.info["clock"] == "header"
    assert len(raw.poses) == 12765
    assert _path3(raw.poses) == pytest.approx(304.2, abs=0.5)
    _assert_same_poses(raw, _independent(path, "groundtruth"))
    assert raw.info["decoding"]["vectorised"] == 12765
    assert raw.log_id == "ROS_example"


def test_ros_example_other_topic(shared_data: Path) -> None:
    path = shared_data / "evo" / "ROS_example.bag"
    raw = _one(read_ros1, path, topic="S-PTAM")
    assert len(raw.poses) == 5439
    _assert_same_poses(raw, _independent(path, "S-PTAM"))


def _tf_reference(path: Path) -> dict[str, np.ndarray]:
    """odom->base_footprint composed with the static base_footprint->base_link, by hand."""
    dyn, static = [], None
    with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as r:
        for c, _, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            for tr in m.transforms:
                if c.topic == "/tf_static":
                    static = tr.transform
                else:
                    dyn.append((tr.header.stamp.sec * 10**9 + tr.header.stamp.nanosec, tr))
    t = np.array([d[0] for d in dyn], dtype=np.int64)
    x, y, yaw = [], [], []
    s = static.translation
    for _, tr in dyn:
        q = tr.transform.rotation
        a = float(quat_to_yaw(q.x, q.y, q.z, q.w))
        x.append(tr.transform.translation.x + math.cos(a) * s.x - math.sin(a) * s.y)
        y.append(tr.transform.translation.y + math.sin(a) * s.x + math.cos(a) * s.y)
        sq = static.rotation
        yaw.append(a + float(quat_to_yaw(sq.x, sq.y, sq.z, sq.w)))
    order = np.argsort(t, kind="stable")
    return {"t": t[order], "x": np.array(x)[order], "y": np.array(y)[order],
            "yaw": np.array(yaw)[order]}


@pytest.mark.parametrize(
    ("rel", "fn"),
    [("evo/tf_example.bag", read_ros1), ("evo/tf_example", read_ros2),
     ("evo/tf_example/tf_example.db3", read_ros2)],
)
def test_tf_chain_ros1_and_ros2_agree(shared_data: Path, rel: str, fn) -> None:
    raw = _one(fn, shared_data / rel)
    ps = raw.info["pose_source"]
    assert ps["chain"] == ["odom", "base_footprint", "base_link"]
    assert ps["frame"] == "odom" and ps["child_frame"] == "base_link"
    assert ps["static_links"] == ["base_footprint->base_link"]
    assert raw.info["world_frame"] == "odom" and raw.info["clock"] == "header"
    assert len(raw.poses) == 517
    assert _path3(raw.poses) == pytest.approx(4.0, abs=0.1)
    ref = _tf_reference(shared_data / "evo" / "tf_example.bag")
    np.testing.assert_array_equal(raw.poses.t_ns, ref["t"])
    np.testing.assert_allclose(raw.poses.x, ref["x"], atol=1e-9)
    np.testing.assert_allclose(raw.poses.y, ref["y"], atol=1e-9)
    np.testing.assert_allclose(np.cos(raw.poses.yaw - ref["yaw"]), 1.0, atol=1e-9)


def test_test1_odometry(shared_data: Path) -> None:
    path = shared_data / "robot_localization" / "test1.bag"
    raw = _one(read_ros1, path)
    ps = raw.info["pose_source"]
    assert ps == {"topic": "/husky_velocity_controller/odom", "type": "nav_msgs/msg/Odometry",
                  "frame": "odom", "child_frame": "base_link"}
    assert len(raw.poses) == 3952
    assert _path3(raw.poses) == pytest.approx(359, abs=2)
    _assert_same_poses(raw, _independent(path, "/husky_velocity_controller/odom"))
    assert np.all(np.isfinite(raw.poses.speed)) and raw.poses.speed.max() > 0.5
    assert [c["topic"] for c in raw.info["candidates"]] == ["/fix"]
    assert raw.info["container"]["topics"]["/imu/data"]["count"] == 11865


def _haversine(lat: np.ndarray, lon: np.ndarray) -> float:
    r = 6_371_008.8
    p1, p2 = np.radians(lat[:-1]), np.radians(lat[1:])
    dl = np.radians(lon[1:] - lon[:-1])
    a = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return float(np.sum(2 * r * np.arcsin(np.sqrt(a))))


def test_test1_navsatfix_enu(shared_data: Path) -> None:
    path = shared_data / "robot_localization" / "test1.bag"
    raw = _one(read_ros1, path, topic="/fix")
    assert raw.info["world_frame"].startswith("enu@42.37581")
    assert "-71.14739" in raw.info["world_frame"]
    lat, lon, st = [], [], []
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic == "/fix"]
        for c, _, b in r.messages(conns):
            m = r.deserialize(b, c.msgtype)
            lat.append(m.latitude)
            lon.append(m.longitude)
            st.append(m.status.status)
    good = (np.array(st) >= 0) & np.isfinite(lat)
    lat, lon = np.array(lat)[good], np.array(lon)[good]
    assert lat[0] == pytest.approx(42.3758, abs=1e-4)
    assert lon[0] == pytest.approx(-71.1474, abs=1e-4)
    p = raw.poses
    assert len(p) == good.sum()
    assert p.x[0] == pytest.approx(0, abs=1e-6) and p.y[0] == pytest.approx(0, abs=1e-6)
    horiz = float(np.sum(np.hypot(np.diff(p.x), np.diff(p.y))))
    assert horiz == pytest.approx(_haversine(lat, lon), rel=2e-3)
    assert np.all(np.isfinite(p.yaw))
    assert raw.info["yaw_carried"] > 0 and any("carried forward" in w for w in raw.warnings)


def test_test2_jackal_sim_time(shared_data: Path) -> None:
    path = shared_data / "robot_localization" / "test2.bag"
    raw = _one(read_ros1, path)
    assert len(raw.poses) == 3060
    assert raw.poses.t_ns[0] / 1e9 == pytest.approx(47.58, abs=0.01)
    assert raw.info["clock"] == "header"
    _assert_same_poses(raw, _independent(path, "/jackal_velocity_controller/odom"))


# ----------------------------------------------------------------------------- conversions


@pytest.fixture(scope="module")
def converted(shared_data: Path, tmp_path_factory) -> dict[str, Path]:
    from rosbags.convert import convert

    out = {}
    src = shared_data / "robot_localization" / "test1.bag"
    for storage in ("sqlite3", "mcap"):
        dst = tmp_path_factory.mktemp(storage) / f"test1_{storage}"
        convert([src], dst, storage, 8, None, "none", None, None, [],
                ["/husky_velocity_controller/odom", "/fix"], [], [])
        out[storage] = dst
    return out


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_converted_ros2_gives_the_same_poses(shared_data: Path, converted, storage: str) -> None:
    src = shared_data / "robot_localization" / "test1.bag"
    ros1 = _one(read_ros1, src)
    bag = converted[storage]
    raw = _one(read_ros2, bag)
    assert raw.format == "ros2" and raw.info["container"]["storage"] == storage
    _assert_same_poses(raw, _independent(bag, "/husky_velocity_controller/odom"))
    np.testing.assert_array_equal(raw.poses.t_ns, ros1.poses.t_ns)
    np.testing.assert_array_equal(raw.poses.x, ros1.poses.x)
    np.testing.assert_array_equal(raw.poses.speed, ros1.poses.speed)
    assert raw.info["decoding"]["vectorised"] == 3952
    fix1 = _one(read_ros1, src, topic="/fix")
    fix2 = _one(read_ros2, bag, topic="/fix")
    np.testing.assert_array_equal(fix1.poses.x, fix2.poses.x)
    assert fix1.info["world_frame"] == fix2.info["world_frame"]
    if storage == "sqlite3":
        lone = _one(read_ros2, next(bag.glob("*.db3")))
        np.testing.assert_array_equal(lone.poses.y, raw.poses.y)


# ----------------------------------------------------------------------------- own types, errors


def _write_ros1(path: Path, with_custom: bool, with_odom: bool) -> None:
    from rosbags.rosbag1 import Writer

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg("float64 level\nstring note\n", "acme_msgs/msg/Blob"))
    with Writer(path) as w:
        if with_custom:
            conn = w.add_connection("/acme/blob", "acme_msgs/msg/Blob", typestore=ts)
            blob = ts.types["acme_msgs/msg/Blob"]
            for i in range(3):
                w.write(conn, 10**9 * (i + 1), ts.serialize_ros1(blob(float(i), "hi"),
                                                                  "acme_msgs/msg/Blob"))
        if with_odom:
            g = ts.types
            conn = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
            cov = np.zeros(36)
            for i in range(5):
                msg = g["nav_msgs/msg/Odometry"](
                    g["std_msgs/msg/Header"](
                        i, g["builtin_interfaces/msg/Time"](100 + i, 0), "odom"
                    ),
                    "base_link",
                    g["geometry_msgs/msg/PoseWithCovariance"](g["geometry_msgs/msg/Pose"](
                        g["geometry_msgs/msg/Point"](float(i), 0.0, 0.0),
                        g["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0)), cov),
                    g["geometry_msgs/msg/TwistWithCovariance"](g["geometry_msgs/msg/Twist"](
                        g["geometry_msgs/msg/Vector3"](1.0, 0.0, 0.0),
                        g["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)), cov),
                )
                w.write(conn, 10**9 * (i + 1) + 5, ts.serialize_ros1(msg, "nav_msgs/msg/Odometry"))


def test_bag_with_its_own_message_type(tmp_path: Path) -> None:
    path = tmp_path / "own.bag"
    _write_ros1(path, with_custom=True, with_odom=True)
    raw = _one(read_ros1, path)
    assert raw.info["container"]["topics"]["/acme/blob"]["type"] == "acme_msgs/msg/Blob"
    np.testing.assert_array_equal(raw.poses.x, np.arange(5.0))
    np.testing.assert_array_equal(raw.poses.t_ns, (100 + np.arange(5)) * 10**9)


def test_no_pose_source_lists_topics(tmp_path: Path) -> None:
    path = tmp_path / "nopose.bag"
    _write_ros1(path, with_custom=True, with_odom=False)
    want = r"no pose source; topics: /acme/blob \[acme_msgs/msg/Blob\]"
    with pytest.raises(InputError, match=want):
        _one(read_ros1, path)


def test_topic_option_errors(shared_data: Path) -> None:
    path = shared_data / "robot_localization" / "test1.bag"
    with pytest.raises(InputError, match="'/imu/data' not a pose type; pose candidates: /husky"):
        _one(read_ros1, path, topic="/imu/data")
    with pytest.raises(InputError, match="'/nope' not in the log"):
        _one(read_ros1, path, topic="/nope")


def _bad(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


def _one_line_error(fn, path: Path) -> str:
    with pytest.raises(InputError) as ei:
        _one(fn, path)
    msg = str(ei.value)
    assert "\n" not in msg and str(path) in msg
    assert ei.value.__cause__ is None
    return msg


def test_bad_bags_one_line_errors(shared_data: Path, tmp_path: Path) -> None:
    src = (shared_data / "robot_localization" / "test2.bag").read_bytes()
    rng = np.random.default_rng(0)
    assert "empty" in _one_line_error(read_ros1, _bad(tmp_path, "zero.bag", b""))
    assert "magic" in _one_line_error(read_ros1, _bad(tmp_path, "rand.bag",
                                                     rng.bytes(5000)))
    # cut inside the first chunk: nothing whole precedes the damage (a later cut is read up
    # to the damage, see test_truncated_ros1_reads_whole_chunks)
    msg = _one_line_error(read_ros1, _bad(tmp_path, "trunc.bag", src[: len(src) // 20]))
    assert "truncated" in msg or "damaged" in msg
    i = src.index(b"index_pos=") + len(b"index_pos=")
    unindexed = src[:i] + b"\0" * 8 + src[i + 8 :]
    # a recording that never closed (index_pos=0) is read by scanning its chunks, with a warning
    (log,) = read_ros1(_bad(tmp_path, "unidx.bag", unindexed), IngestOptions())
    (whole,) = read_ros1(shared_data / "robot_localization" / "test2.bag", IngestOptions())
    assert any("not indexed" in w for w in log.warnings)
    np.testing.assert_array_equal(log.poses.t_ns, whole.poses.t_ns)
    np.testing.assert_array_equal(log.poses.x, whole.poses.x)
    # ROS2: a folder without metadata.yaml, random bytes as .db3, damaged metadata
    (tmp_path / "nometa").mkdir()
    assert "metadata.yaml" in _one_line_error(read_ros2, tmp_path / "nometa")
    _one_line_error(read_ros2, _bad(tmp_path, "rand.db3", rng.bytes(4096)))
    folder = tmp_path / "tf"
    shutil.copytree(shared_data / "evo" / "tf_example", folder)
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 8}\n")
    _one_line_error(read_ros2, folder)


def test_ros1_bag_with_other_suffix(shared_data: Path, tmp_path: Path) -> None:
    p = tmp_path / "renamed.rosbag"
    shutil.copy(shared_data / "robot_localization" / "test2.bag", p)
    raw = _one(read_ros1, p)
    assert len(raw.poses) == 3060 and raw.log_id == "renamed"


# ----------------------------------------------------------------------------- pipeline


def test_cli_ingest_end_to_end(shared_data: Path, tmp_path: Path) -> None:
    import json

    import pyarrow.parquet as pq
    from typer.testing import CliRunner

    from anchortools.cli.main import app

    inputs = tmp_path / "in"
    inputs.mkdir()
    for rel in ("evo/tf_example.bag", "robot_localization/test2.bag"):
        shutil.copy(shared_data / rel, inputs / Path(rel).name)
    shutil.copytree(shared_data / "evo" / "tf_example", inputs / "tf_ros2")
    out = tmp_path / "logs"
    res = CliRunner().invoke(app, ["ingest", str(inputs), "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "manifest.json").read_text())
    text = json.dumps(manifest)
    assert "base_footprint->base_link" in text and "jackal_velocity_controller" in text
    rows = sum(pq.ParquetFile(f).metadata.num_rows for f in (out / "poses").rglob("*.parquet"))
    assert rows == 3060 + 517 + 517


# ----------------------------------------------------------------------------- truncated ROS1


def _chunk_table(path: Path) -> list[tuple[int, dict[str, int]]]:
    """(end byte of each chunk record, {topic: messages in it}) from rosbags' index."""
    from rosbags.rosbag1 import Reader

    with Reader(path) as r:
        topic = {c.id: c.topic for c in r.connections}
        out = []
        for ci in r.chunk_infos:
            ch = r.chunks[ci.pos]
            counts: dict[str, int] = {}
            for cid, n in ci.connection_counts.items():
                counts[topic[cid]] = counts.get(topic[cid], 0) + n
            out.append((ch.datapos + ch.datasize, counts))
    return out


@pytest.mark.parametrize(
    ("rel", "topic", "cuts"),
    [("robot_localization/test1.bag", "/husky_velocity_controller/odom", (0.3, 0.55, 0.8, 0.999)),
     ("evo/ROS_example.bag", "groundtruth", (0.3, 0.5, 0.999))],
)
def test_truncated_ros1_reads_whole_chunks(shared_data: Path, tmp_path: Path, rel: str,
                                           topic: str, cuts: tuple[float, ...]) -> None:
    src = shared_data / rel
    data = src.read_bytes()
    full = _one(read_ros1, src)
    table = _chunk_table(src)
    counts = []
    for frac in cuts:
        cut = int(len(data) * frac)
        p = _bad(tmp_path, f"cut{cut}.bag", data[:cut])
        raw = _one(read_ros1, p)
        whole = [c for end, c in table if end <= cut]
        n_pose = sum(c.get(topic, 0) for c in whole)
        n_all = sum(sum(c.values()) for c in whole)
        assert len(raw.poses) == n_pose > 0
        for k in ("t_ns", "x", "y", "z", "yaw", "speed"):
            np.testing.assert_array_equal(getattr(raw.poses, k), getattr(full.poses, k)[:n_pose])
        assert raw.info["pose_source"] == full.info["pose_source"]
        assert raw.info["container"]["message_count"] == n_all
        want = f"truncated at byte {cut}: read {n_all} messages before the damage"
        assert [w for w in raw.warnings if w.startswith(want)], raw.warnings
        counts.append(len(raw.poses))
    assert counts == sorted(counts) and len(set(counts)) == len(counts)
    assert counts[-1] == len(full.poses)  # a cut inside the index loses nothing


@pytest.mark.parametrize("rel", ["robot_localization/test1.bag", "evo/ROS_example.bag"])
def test_truncated_ros1_inside_first_chunk_errors(shared_data: Path, tmp_path: Path,
                                                  rel: str) -> None:
    data = (shared_data / rel).read_bytes()
    first_end = _chunk_table(shared_data / rel)[0][0]
    for cut in (100, 4000, 4200, first_end - 1):
        msg = _one_line_error(read_ros1, _bad(tmp_path, f"c{cut}.bag", data[:cut]))
        assert "no whole chunk" in msg and "truncated" in msg


def test_truncated_ros1_half_of_test2(shared_data: Path, tmp_path: Path) -> None:
    """The bag the old one-line error was tested on, cut in half: two whole bz2 chunks."""
    src = shared_data / "robot_localization" / "test2.bag"
    data = src.read_bytes()
    raw = _one(read_ros1, _bad(tmp_path, "half.bag", data[: len(data) // 2]))
    full = _one(read_ros1, src)
    n = len(raw.poses)
    assert 0 < n < len(full.poses)
    np.testing.assert_array_equal(raw.poses.t_ns, full.poses.t_ns[:n])
    np.testing.assert_array_equal(raw.poses.y, full.poses.y[:n])
    assert raw.info["container"]["recovered"]["chunks"] == 2


def test_truncated_ros1_tf_lz4_uses_bag_definitions(shared_data: Path, tmp_path: Path) -> None:
    """tf_example.bag: one lz4 chunk, TFMessage decoded with the types from its own msgdefs."""
    src = shared_data / "evo" / "tf_example.bag"
    data = src.read_bytes()
    full = _one(read_ros1, src)
    raw = _one(read_ros1, _bad(tmp_path, "tf.bag", data[: int(len(data) * 0.95)]))
    assert raw.info["pose_source"]["chain"] == ["odom", "base_footprint", "base_link"]
    np.testing.assert_array_equal(raw.poses.x, full.poses.x)
    assert raw.info["decoding"]["deserialized"] == 518


def test_damaged_chunk_stops_the_scan(shared_data: Path, tmp_path: Path) -> None:
    """Garbage inside chunk 5 and the index cut off: chunks 1-4 are read, 'damaged at'."""
    src = shared_data / "robot_localization" / "test1.bag"
    data = bytearray(src.read_bytes())
    table = _chunk_table(src)
    end5 = table[4][0]
    data[end5 - 20000 : end5 - 19900] = b"\x55" * 100  # inside chunk 5's bz2 data
    cut = table[6][0] + 10
    raw = _one(read_ros1, _bad(tmp_path, "dmg.bag", bytes(data[:cut])))
    n_pose = sum(c.get("/husky_velocity_controller/odom", 0) for _, c in table[:4])
    assert len(raw.poses) == n_pose
    assert any(w.startswith("damaged at byte") for w in raw.warnings)
    assert raw.info["container"]["recovered"]["chunks"] == 4


def test_ros1_scan_agrees_with_the_index(shared_data: Path) -> None:
    from rosbags.rosbag1 import Reader

    from anchortools.ingest.ros1_scan import scan_ros1

    for rel in ("robot_localization/test1.bag", "evo/ROS_example.bag", "evo/tf_example.bag"):
        scan = scan_ros1(shared_data / rel)
        assert scan.damage_at is None and scan.end_whole == scan.file_size
        with Reader(shared_data / rel) as r:
            last = scan.chunks[-1]
            assert scan.index_pos >= last.data_offset + last.data_len
            want = {c.id: (c.topic, r.indexes[c.id].__len__()) for c in r.connections}
            assert len(scan.chunks) == len(r.chunk_infos)
            assert [c.offset for c in scan.chunks] == [ci.pos for ci in r.chunk_infos]
            got = {i: (c.topic, scan.counts[i]) for i, c in scan.connections.items()}
            assert got == want
            assert all(c.msgdef for c in scan.connections.values())
            first = {c.id: next(iter(scan.messages({c.id})))[2] for c in r.connections}
            for c in r.connections:
                _, _t, raw = next(iter(r.messages([c])))
                assert first[c.id] == raw


# ----------------------------------------------------------------------------- sqlite fast path


def _write_ros2_mixed(path: Path, order: list[int], tie: bool = False) -> None:
    """Odometry i at t = 10 ms * order[i] (written in list order) between String messages."""
    from rosbags.rosbag2 import Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    g = ts.types
    cov = np.zeros(36)
    with Writer(path, version=8) as w:
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        text = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        for i, k in enumerate(order):
            t = 10**18 + 10_000_000 * (k // 2 if tie else k)
            w.write(text, t, ts.serialize_cdr(g["std_msgs/msg/String"]("x" * (i % 5)),
                                              "std_msgs/msg/String"))
            frame = "odom" if i % 3 else "odom_"  # strings of different lengths
            msg = g["nav_msgs/msg/Odometry"](
                g["std_msgs/msg/Header"](g["builtin_interfaces/msg/Time"](t // 10**9, t % 10**9),
                                         frame),
                "base_link",
                g["geometry_msgs/msg/PoseWithCovariance"](g["geometry_msgs/msg/Pose"](
                    g["geometry_msgs/msg/Point"](float(i), float(k), 0.1 * i),
                    g["geometry_msgs/msg/Quaternion"](0.0, 0.0, np.sin(i / 7), np.cos(i / 7))),
                    cov),
                g["geometry_msgs/msg/TwistWithCovariance"](g["geometry_msgs/msg/Twist"](
                    g["geometry_msgs/msg/Vector3"](float(i), 0.0, 0.0),
                    g["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)), cov),
            )
            w.write(odom, t, ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))


def _log_order(path: Path, topic: str) -> np.ndarray:
    """pose.position.x in rosbags' message order (log time)."""
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return np.array([r.deserialize(b, c.msgtype).pose.pose.position.x
                         for c, _, b in r.messages(conns)])


@pytest.mark.parametrize(
    ("case", "path_used"),
    [("in_order", "aggregated"), ("ties", "aggregated"), ("shuffled", "rows")],
)
def test_sqlite_aggregated_path_matches_rosbags(tmp_path: Path, monkeypatch, case: str,
                                                path_used: str) -> None:
    import anchortools.ingest.bag_reader as br

    monkeypatch.setattr(br, "BATCH", 7)  # many id ranges, each cutting across both topics
    n = 60
    order = list(range(n))
    if case == "shuffled":
        order = [int(k) for k in np.random.default_rng(1).permutation(n)]
    bag = tmp_path / case
    _write_ros2_mixed(bag, order, tie=case == "ties")
    raw = _one(read_ros2, bag, clock="log")
    assert raw.info["decoding"]["sqlite_path"].startswith(path_used)
    assert raw.info["decoding"]["vectorised"] == n
    np.testing.assert_array_equal(raw.poses.x, _log_order(bag, "/odom"))
    ref = _independent(bag, "/odom")
    np.testing.assert_array_equal(np.sort(raw.poses.t_ns), np.sort(ref["t"]))
    if case != "shuffled":
        _assert_same_poses(raw, ref)
        np.testing.assert_array_equal(raw.poses.speed, np.arange(n, dtype=np.float64))


def test_sqlite_converted_real_bag_takes_aggregated_path(converted) -> None:
    raw = _one(read_ros2, converted["sqlite3"])
    assert raw.info["decoding"]["sqlite_path"] == "aggregated"
    _assert_same_poses(raw, _independent(converted["sqlite3"], "/husky_velocity_controller/odom"))


# ----------------------------------------------------------------------------- metadata-only open

_LONG_FMT = "jpeg; " + "compressed bgr8 " * 20  # 326 bytes: ends past the 256-byte head


def _camera_formats(i: int) -> tuple[str, str]:
    """(frame_id, format) of CompressedImage i: odd and even frame-id lengths, the long one."""
    frames = ("cam", "camera_front_left", "", "cam_r", "c")
    fmts = ("jpeg", "png", "rgb8; jpeg compressed bgr8", _LONG_FMT if i == 7 else "jpeg", "")
    return frames[i % 5], fmts[(i // 2) % 5] if i != 7 else _LONG_FMT


def _write_ros2_camera(path: Path, n: int = 60) -> None:
    """Odometry at 100 Hz between CompressedImage (10 Hz: odd frame ids, a long format, one
    big-endian message, one without pixels), Image, TFMessage and NavSatFix messages."""
    from rosbags.rosbag2 import Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    g = ts.types
    cov = np.zeros(36)
    rng = np.random.default_rng(3)

    def header(t: int, frame: str):
        return g["std_msgs/msg/Header"](g["builtin_interfaces/msg/Time"](t // 10**9, t % 10**9),
                                        frame)

    with Writer(path, version=8) as w:
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        cam = w.add_connection("/cam/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts)
        raw = w.add_connection("/cam/raw", "sensor_msgs/msg/Image", typestore=ts)
        tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        fix = w.add_connection("/fix", "sensor_msgs/msg/NavSatFix", typestore=ts)
        for i in range(n):
            t = 10**18 + 10_000_000 * i
            yaw = i / 20
            pose = g["geometry_msgs/msg/Pose"](
                g["geometry_msgs/msg/Point"](0.5 * i, 0.01 * i * i, 0.0),
                g["geometry_msgs/msg/Quaternion"](0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)))
            msg = g["nav_msgs/msg/Odometry"](
                header(t - 1_000_000, "odom"), "base_link",
                g["geometry_msgs/msg/PoseWithCovariance"](pose, cov),
                g["geometry_msgs/msg/TwistWithCovariance"](g["geometry_msgs/msg/Twist"](
                    g["geometry_msgs/msg/Vector3"](5.0, 0.0, 0.0),
                    g["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)), cov))
            w.write(odom, t, ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
            tr = g["geometry_msgs/msg/TransformStamped"](
                header(t - 2_000_000, "odom"), "base_link",
                g["geometry_msgs/msg/Transform"](
                    g["geometry_msgs/msg/Vector3"](0.5 * i, -0.25 * i, 0.0), pose.orientation))
            w.write(tf, t + 1, ts.serialize_cdr(g["tf2_msgs/msg/TFMessage"]([tr]),
                                                "tf2_msgs/msg/TFMessage"))
            if i % 2 == 0:
                st = g["sensor_msgs/msg/NavSatStatus"](0, 1)
                nav = g["sensor_msgs/msg/NavSatFix"](
                    header(t, "gps"), st, 48.1 + 1e-5 * i, 11.5 + 2e-5 * i, 500.0 + 0.1 * i,
                    np.zeros(9), 0)
                w.write(fix, t + 2, ts.serialize_cdr(nav, "sensor_msgs/msg/NavSatFix"))
            if i % 10 == 0 or i % 10 == 7:
                k = i // 5
                frame, fmt = _camera_formats(k)
                pixels = (np.zeros(0, np.uint8) if k == 4
                          else rng.integers(0, 256, 300 + 37 * k, dtype=np.uint8))
                img = g["sensor_msgs/msg/CompressedImage"](header(t - 5_000_000 - k, frame), fmt,
                                                           pixels)
                data = ts.serialize_cdr(img, "sensor_msgs/msg/CompressedImage",
                                        little_endian=k != 9)
                w.write(cam, t + 3, data)
            if i % 15 == 0:
                j = i // 15
                enc = ("rgb8", "mono16", "bayer_rggb8", "")[j % 4]
                im = g["sensor_msgs/msg/Image"](header(t - 7_000_000, "cam_raw"[: 3 + j]), 2, 3,
                                                enc, 0, 9, rng.integers(0, 256, 18, np.uint8))
                w.write(raw, t + 4, ts.serialize_cdr(im, "sensor_msgs/msg/Image"))


@pytest.fixture(scope="module")
def camera_bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cam") / "cam_bag"
    _write_ros2_camera(path)
    return path


def _image_reference(path: Path, topic: str) -> tuple[list[int], list[str]]:
    """Header stamps and formats (encodings) of an image topic, decoded by rosbags."""
    stamps, fmts = [], []
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, _, b in r.messages(conns):
            m = r.deserialize(b, c.msgtype)
            stamps.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            fmts.append(m.format if hasattr(m, "format") else m.encoding)
    return stamps, fmts


def _frames_of(raw: RawLog, topic: str) -> tuple[list[int], list[str], list[int]]:
    f = raw.frames
    sel = [k for k, s in enumerate(f.sensor) if s == topic]
    return ([int(f.t_ns[k]) for k in sel], [f.format[k] for k in sel],
            [int(f.offset[k]) for k in sel])


def _assert_same_log(a: RawLog, b: RawLog, drop: tuple[str, ...] = ("decoding",)) -> None:
    for k in ("t_ns", "x", "y", "z", "yaw", "speed"):
        np.testing.assert_array_equal(getattr(a.poses, k), getattr(b.poses, k))
    assert (a.frames is None) == (b.frames is None)
    if a.frames is not None:
        np.testing.assert_array_equal(a.frames.t_ns, b.frames.t_ns)
        np.testing.assert_array_equal(a.frames.offset, b.frames.offset)
        assert a.frames.sensor == b.frames.sensor and a.frames.format == b.frames.format
    assert {k: v for k, v in a.info.items() if k not in drop} == \
        {k: v for k, v in b.info.items() if k not in drop}


def _through_rosbags(path: Path, **opts) -> RawLog:
    """The rosbags-first path (what read_ros2 did before the metadata-only open)."""
    import anchortools.ingest.bag_reader as br

    return br._read(path, IngestOptions(**opts), "ros2")


def test_metadata_only_open_never_opens_rosbags(camera_bag: Path, monkeypatch) -> None:
    import anchortools.ingest.bag_reader as br

    eager = _through_rosbags(camera_bag)
    assert "metadata" not in eager.info["decoding"]

    def refuse(*_a, **_k):
        raise AssertionError("rosbags' reader opened")

    monkeypatch.setattr(br, "_open_reader", refuse)
    raw = _one(read_ros2, camera_bag)
    dec = raw.info["decoding"]
    assert dec["rosbags_opened"] is False and dec["metadata"].startswith("metadata.yaml")
    assert dec["sqlite_path"] == "aggregated" and dec["vectorised"] == 60
    _assert_same_poses(raw, _independent(camera_bag, "/odom"))
    _assert_same_log(raw, eager)
    c = raw.info["container"]
    assert c["storage"] == "sqlite3" and c["message_count"] == 60 + 60 + 30 + 12 + 4
    assert c["topics"]["/cam/compressed"] == {"type": "sensor_msgs/msg/CompressedImage",
                                              "count": 12}
    # the frame references equal rosbags' decode of every image (header clock)
    assert raw.info["clock"] == "header"
    for topic in ("/cam/compressed", "/cam/raw"):
        stamps, fmts = _image_reference(camera_bag, topic)
        t, f, off = _frames_of(raw, topic)
        assert t == stamps and f == fmts and off == list(range(len(stamps)))
    assert _LONG_FMT in raw.frames.format and "" in raw.frames.format
    assert dec["frames_peeked"] == 16


def test_vectorised_frame_heads_match_peek(camera_bag: Path) -> None:
    from anchortools.ingest import cdr_fast
    from anchortools.ingest.bag_reader import _HEAD, frame_heads

    for topic, ct in (("/cam/compressed", "sensor_msgs/msg/CompressedImage"),
                      ("/cam/raw", "sensor_msgs/msg/Image")):
        with AnyReader([camera_bag]) as r:
            raws = [bytes(b) for c, _, b in r.messages([c for c in r.connections
                                                         if c.topic == topic])]
        heads = np.zeros((len(raws), _HEAD), dtype=np.uint8)
        for k, b in enumerate(raws):
            heads[k, : min(len(b), _HEAD)] = np.frombuffer(b[:_HEAD], np.uint8)
        lengths = np.array([len(b) for b in raws])
        ok, stamps, fmts = frame_heads(heads, lengths, ct)
        want = [cdr_fast.peek_image(b, ct, cdr=True) for b in raws]
        for k in np.flatnonzero(ok):
            assert (int(stamps[k]), fmts[k]) == want[k]
        if topic == "/cam/compressed":
            # not vouched for: the long format (ends past the head), the big-endian message
            assert sorted(np.flatnonzero(~ok).tolist()) == [7, 9]
            assert want[7][1] == _LONG_FMT and raws[9][1] == 0
            assert min(lengths) < _HEAD  # the message without pixels: a zero-padded head
        else:
            assert ok.all()
        # a head shorter than its header is not vouched for either
        short, _, _ = frame_heads(heads, np.minimum(lengths, 12), ct)
        assert not short.any()


@pytest.mark.parametrize("topic", ["/tf", "/fix"])
def test_metadata_open_other_pose_sources(camera_bag: Path, topic: str) -> None:
    """TF needs rosbags' deserializer: opened lazily, in the same read; NavSatFix does not."""
    raw = _one(read_ros2, camera_bag, topic=topic)
    eager = _through_rosbags(camera_bag, topic=topic)
    _assert_same_log(raw, eager)
    dec = raw.info["decoding"]
    assert dec["metadata"].startswith("metadata.yaml")
    assert dec["rosbags_opened"] is (topic == "/tf")
    if topic == "/tf":
        assert dec["deserialized"] == 60 and raw.info["world_frame"] == "odom"
        t = 10**18 + 10_000_000 * np.arange(60) - 2_000_000
        np.testing.assert_array_equal(raw.poses.t_ns, t)
        np.testing.assert_allclose(raw.poses.x, 0.5 * np.arange(60), atol=1e-12)
        np.testing.assert_allclose(raw.poses.y, -0.25 * np.arange(60), atol=1e-12)
        np.testing.assert_allclose(raw.poses.yaw, np.arange(60) / 20, atol=1e-12)
    else:
        assert dec["vectorised"] == 30 and raw.info["world_frame"].startswith("enu@48.1")
    stamps, fmts = _image_reference(camera_bag, "/cam/compressed")
    assert _frames_of(raw, "/cam/compressed")[:2] == (stamps, fmts)


def _edit_metadata(src: Path, dst: Path, edit) -> Path:
    import ruamel.yaml as ry

    shutil.copytree(src, dst)
    y = ry.YAML(typ="safe")
    meta = y.load((dst / "metadata.yaml").read_text())
    edit(meta["rosbag2_bagfile_information"])
    with open(dst / "metadata.yaml", "w") as fh:
        y.dump(meta, fh)
    return dst


def _topic_entry(info: dict, name: str) -> dict:
    return next(x for x in info["topics_with_message_count"]
                if x["topic_metadata"]["name"] == name)


def test_metadata_disagreeing_with_the_db_falls_back(camera_bag: Path, tmp_path: Path) -> None:
    eager = _through_rosbags(camera_bag)

    def more_odom(info: dict) -> None:  # consistent in itself, wrong about the database
        _topic_entry(info, "/odom")["message_count"] += 1
        info["message_count"] += 1

    def image_as_raw(info: dict) -> None:
        _topic_entry(info, "/cam/compressed")["topic_metadata"]["type"] = \
            "sensor_msgs/msg/Image"

    for k, (edit, why) in enumerate([(more_odom, "/odom: 61 listed, 60 stored"),
                                     (image_as_raw, "is not in metadata.yaml as such")]):
        bag = _edit_metadata(camera_bag, tmp_path / f"bag{k}", edit)
        raw = _one(read_ros2, bag)
        assert "metadata" not in raw.info["decoding"]  # read the rosbags way
        assert any(why in w and "read through rosbags" in w for w in raw.warnings), raw.warnings
        np.testing.assert_array_equal(raw.poses.t_ns, eager.poses.t_ns)
        np.testing.assert_array_equal(raw.poses.x, eager.poses.x)
        if edit is more_odom:  # the rosbags way (its container counts are the metadata's)
            _assert_same_log(raw, eager, drop=("decoding", "container"))
            assert raw.info["container"]["topics"]["/odom"]["count"] == 61


def test_lone_db3_and_odd_metadata_keep_the_rosbags_path(camera_bag: Path,
                                                         tmp_path: Path) -> None:
    eager = _through_rosbags(camera_bag)
    lone = _one(read_ros2, next(camera_bag.glob("*.db3")))
    assert "metadata" not in lone.info["decoding"]
    np.testing.assert_array_equal(lone.poses.x, eager.poses.x)
    assert lone.frames.format == eager.frames.format

    def newer(info: dict) -> None:
        info["version"] = 99

    bag = _edit_metadata(camera_bag, tmp_path / "v99", newer)
    assert "version 99" in _one_line_error(read_ros2, bag)


def test_metadata_open_batch_failing_layout_uses_rosbags(camera_bag: Path, monkeypatch) -> None:
    """A pose batch the vectorised decoder refuses is decoded by rosbags, opened for it."""
    from anchortools.ingest import cdr_fast

    fast = _one(read_ros2, camera_bag)
    monkeypatch.setattr(cdr_fast, "decode_pose_cdr", lambda *a, **k: None)
    raw = _one(read_ros2, camera_bag)
    dec = raw.info["decoding"]
    assert dec["rosbags_opened"] is True and dec["deserialized"] == 60 and dec["vectorised"] == 0
    for k in ("t_ns", "x", "y", "z", "yaw"):
        np.testing.assert_allclose(getattr(raw.poses, k), getattr(fast.poses, k), rtol=0,
                                   atol=1e-12)
    assert raw.frames.format == fast.frames.format
