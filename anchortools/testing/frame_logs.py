"""Driving logs with camera frames of known pixels, for tests and benchmarks.

:func:`write_camera_log` writes an ego pose topic (``/odom``, nav_msgs/Odometry, 20 Hz, driving
straight) and one camera topic (10 Hz) in one container: ``mcap`` (ROS 2 CDR), ``mcap-ros1``,
``mcap-protobuf`` / ``mcap-json`` (Foxglove schemas), ``ros1`` (a .bag; ``ros1-lz4`` /
``ros1-bz2`` with compressed chunks), ``ros2`` (rosbag2, sqlite3; ``ros2-zstd-message`` /
``ros2-zstd-file`` compressed) or ``ros2-mcap`` (rosbag2, mcap storage). Frame ``i`` shows
:func:`frame_pixels`; the function returns the pixels a reader must give back for each frame.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.images import encode_image

__all__ = ["CONTAINERS", "GARBAGE", "CameraLog", "encode_raw", "frame_pixels", "write_camera_log"]

CONTAINERS = ("mcap", "mcap-ros1", "mcap-protobuf", "mcap-json", "ros1", "ros1-lz4", "ros1-bz2",
              "ros2", "ros2-mcap", "ros2-zstd-message", "ros2-zstd-file")
T0 = 1_700_000_000_000_000_000
POSE_DT = 50_000_000  # 20 Hz
CAM_TOPIC = "/camera/front/image"


def frame_pixels(i: int, width: int = 64, height: int = 48) -> np.ndarray:
    """Frame ``i``: a smooth gradient plus a per-frame blue level, constant on 2x2 cells (so
    a Bayer mosaic of it demosaics exactly)."""
    y, x = np.mgrid[0:height, 0:width] // 2 * 2
    r = (x * 255) // max(width - 1, 1)
    g = (y * 255) // max(height - 1, 1)
    b = np.full_like(x, (37 * i + 11) % 256)
    return np.stack([r, g, b], axis=-1).astype(np.uint8)


def _grey(rgb: np.ndarray) -> np.ndarray:
    return np.repeat(rgb[:, :, :1], 3, axis=2)


def encode_raw(rgb: np.ndarray, encoding: str, pad: int = 0,
               bigendian: bool = False) -> tuple[bytes, int, np.ndarray]:
    """``(data, step, expected RGB)`` of ``rgb`` as a ``sensor_msgs/Image`` buffer in
    ``encoding``, each row followed by ``pad`` bytes."""
    h, w, _ = rgb.shape
    expect = rgb
    if encoding in ("rgb8", "bgr8", "rgba8", "bgra8"):
        px = rgb[:, :, ::-1] if encoding.startswith("bgr") else rgb
        if encoding.endswith("a8"):
            px = np.concatenate([px, np.full((h, w, 1), 255, np.uint8)], axis=2)
    elif encoding == "mono8":
        px, expect = rgb[:, :, :1], _grey(rgb)
    elif encoding == "mono16":
        px = (rgb[:, :, :1].astype(np.uint16) * 257).astype(">u2" if bigendian else "<u2")
        px, expect = px.view(np.uint8), _grey(rgb)
    elif encoding == "bayer_rggb8":
        m = np.empty((h, w), np.uint8)
        m[0::2, 0::2], m[0::2, 1::2] = rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1]
        m[1::2, 0::2], m[1::2, 1::2] = rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]
        px = m[:, :, None]
    else:
        raise ValueError(f"no test encoder for {encoding!r}")
    rows = np.ascontiguousarray(px).reshape(h, -1)
    rows = np.concatenate([rows, np.full((h, pad), 0xAB, np.uint8)], axis=1)
    return rows.tobytes(), rows.shape[1], expect


@dataclass
class CameraLog:
    """What :func:`write_camera_log` wrote: the path, and per camera message its header stamp,
    log time and the pixels a reader must return (``None`` for a message made corrupt)."""

    path: Path
    stamps: list[int] = field(default_factory=list)
    log_times: list[int] = field(default_factory=list)
    expected: list[np.ndarray | None] = field(default_factory=list)


@dataclass
class _Frame:
    """One camera message's content before serialisation."""

    stamp: int
    log_time: int
    compressed: bool
    fmt: str  # CompressedImage format / Image encoding
    data: bytes
    width: int = 0
    height: int = 0
    step: int = 0
    bigendian: bool = False
    garbage: bool = False  # the whole message replaced by :data:`GARBAGE`
    write_at: int = 0  # where in the file it goes, in log-time terms (0: its log time)


#: A camera message that is no message at all (a CDR header, then 3 bytes).
GARBAGE = b"\x00\x01\x00\x00\x07\x07\x07"


def _ser(ser: Callable[[Any, str], Any], msg: Any, typ: str) -> bytes:
    return msg if isinstance(msg, bytes) else bytes(ser(msg, typ))


def _frames(n: int, image: str, size: tuple[int, int], pad: int, corrupt: set[int],
            quality: int, relabel: Mapping[int, str], garbage: set[int], noise: int,
            late: set[int]) -> tuple[list[_Frame], list[np.ndarray | None]]:
    w, h = size
    out, expect = [], []
    rng = np.random.default_rng(0)
    for i in range(n):
        rgb = frame_pixels(i, w, h)
        if noise:
            grain = rng.integers(-noise, noise + 1, rgb.shape)
            rgb = np.clip(rgb.astype(np.int16) + grain, 0, 255).astype(np.uint8)
        t = T0 + 2 * i * POSE_DT + 1_000
        stamp = t - 2_000_000
        if image in ("jpeg", "png"):
            data = encode_image(rgb, image, quality)
            exp: np.ndarray | None = rgb
            if i in corrupt:
                data, exp = data[: len(data) // 3], None
            out.append(_Frame(stamp, t, True, image, data))
        else:
            big = image.endswith("-be")
            enc = image.removesuffix("-be")
            data, step, exp = encode_raw(rgb, enc, pad, big)
            if i in corrupt:
                data, exp = data[: len(data) // 3], None
            out.append(_Frame(stamp, t, False, enc, data, w, h, step, big))
        if i in relabel:
            out[-1].fmt, exp = relabel[i], None
        if i in garbage:
            out[-1].garbage, exp = True, None
        if i in late:  # written after the next camera frame (its log time unchanged)
            out[-1].write_at = t + 3 * POSE_DT
        expect.append(exp)
    return out, expect


# --------------------------------------------------------------------------- ROS messages


def _typestore(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header(ts: Any, t: int, frame: str, ros1: bool) -> Any:
    g = ts.types
    stamp = g["builtin_interfaces/msg/Time"](t // 10**9, t % 10**9)
    return g["std_msgs/msg/Header"](0, stamp, frame) if ros1 else \
        g["std_msgs/msg/Header"](stamp, frame)


def _odom(ts: Any, k: int, ros1: bool) -> tuple[int, Any]:
    g = ts.types
    t = T0 + k * POSE_DT
    cov = np.zeros(36)
    pose = g["geometry_msgs/msg/Pose"](g["geometry_msgs/msg/Point"](0.5 * k, 0.0, 0.0),
                                       g["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0))
    vec = g["geometry_msgs/msg/Vector3"]
    twist = g["geometry_msgs/msg/Twist"](vec(10.0, 0.0, 0.0), vec(0.0, 0.0, 0.0))
    msg = g["nav_msgs/msg/Odometry"](
        _header(ts, t - 1_000, "odom", ros1), "base_link",
        g["geometry_msgs/msg/PoseWithCovariance"](pose, cov),
        g["geometry_msgs/msg/TwistWithCovariance"](twist, cov))
    return t, msg


def _ros_image(ts: Any, f: _Frame, ros1: bool) -> tuple[str, Any]:
    g = ts.types
    hdr = _header(ts, f.stamp, "camera", ros1)
    data = np.frombuffer(f.data, np.uint8)
    if f.compressed:
        return "sensor_msgs/msg/CompressedImage", g["sensor_msgs/msg/CompressedImage"](
            hdr, f.fmt, data)
    return "sensor_msgs/msg/Image", g["sensor_msgs/msg/Image"](
        hdr, f.height, f.width, f.fmt, int(f.bigendian), f.step, data)


def _ros_events(frames: list[_Frame], ros1: bool, vanish_after: int | None
                ) -> tuple[Any, list[tuple[int, str, str, Any]]]:
    """``(typestore, [(log time, topic, type, message)])`` in log-time order; a message is
    ``bytes`` where it is already serialised (a garbage one)."""
    ts = _typestore(ros1)
    ev: list[tuple[int, int, str, str, Any]] = []  # write key first
    for k in range(2 * len(frames) + 2):
        t, msg = _odom(ts, k, ros1)
        ev.append((t, t, "/odom", "nav_msgs/msg/Odometry", msg))
    for i, f in enumerate(frames):
        if vanish_after is not None and i >= vanish_after:
            break
        typ, msg = _ros_image(ts, f, ros1)
        ev.append((f.write_at or f.log_time, f.log_time, CAM_TOPIC, typ,
                   GARBAGE if f.garbage else msg))
    ev.sort(key=lambda e: e[0])
    return ts, [e[1:] for e in ev]


# --------------------------------------------------------------------------- containers


def _write_mcap_ros(path: Path, frames: list[_Frame], ros1: bool, chunk_size: int,
                    vanish_after: int | None) -> None:
    from mcap.writer import CompressionType, Writer

    ts, ev = _ros_events(frames, ros1, vanish_after)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="ros1" if ros1 else "ros2", library="anchortools-test")
        chans: dict[str, int] = {}
        for t, topic, typ, msg in ev:
            if topic not in chans:
                text, _ = ts.generate_msgdef(typ, ros_version=1 if ros1 else 2)
                name = typ.replace("/msg/", "/") if ros1 else typ
                sid = w.register_schema(name, "ros1msg" if ros1 else "ros2msg", text.encode())
                chans[topic] = w.register_channel(topic, "ros1" if ros1 else "cdr", sid)
            w.add_message(chans[topic], t, _ser(ser, msg, typ), t)
        w.finish()


def _foxglove_dicts(frames: list[_Frame], vanish_after: int | None
                    ) -> list[tuple[int, str, dict[str, Any]]]:
    """``(log time, topic, fields)`` of PoseInFrame poses and Foxglove camera messages, in
    file order."""
    ev: list[tuple[int, int, str, dict[str, Any]]] = []  # write key first
    for k in range(2 * len(frames) + 2):
        t = T0 + k * POSE_DT
        ev.append((t, t, "/ego/pose", {
            "timestamp": t - 1_000, "frame_id": "map",
            "pose": {"position": {"x": 0.5 * k, "y": 0.0, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}))
    for i, f in enumerate(frames):
        if vanish_after is not None and i >= vanish_after:
            break
        d: dict[str, Any] = {"timestamp": f.stamp, "frame_id": "camera", "data": f.data}
        if f.compressed:
            d["format"] = f.fmt
        else:
            d.update(width=f.width, height=f.height, encoding=f.fmt, step=f.step)
        ev.append((f.write_at or f.log_time, f.log_time, CAM_TOPIC, d))
    ev.sort(key=lambda e: e[0])
    return [e[1:] for e in ev]


def _protobuf(topic: str, d: dict[str, Any]) -> Any:
    """A Foxglove protobuf message of one :func:`_foxglove_dicts` entry."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    d = dict(d)
    stamp = d.pop("timestamp")
    if topic == "/ego/pose":
        pose = d.pop("pose")
        msg: Any = PoseInFrame(**d)
        for part in ("position", "orientation"):
            for k, v in pose[part].items():
                setattr(getattr(msg.pose, part), k, v)
    else:
        msg = (CompressedImage if "format" in d else RawImage)(**d)
    msg.timestamp.FromNanoseconds(stamp)
    return msg


def _write_mcap_protobuf(path: Path, frames: list[_Frame], chunk_size: int,
                         vanish_after: int | None) -> None:
    from mcap_protobuf.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size)
        for t, topic, d in _foxglove_dicts(frames, vanish_after):
            w.write_message(topic, _protobuf(topic, d), log_time=t, publish_time=t)
        w.finish()


def _json_time(ns: int) -> dict[str, int]:
    return {"sec": ns // 10**9, "nsec": ns % 10**9}


def _write_mcap_json(path: Path, frames: list[_Frame], chunk_size: int,
                     vanish_after: int | None) -> None:
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library="anchortools-test")
        chans: dict[str, int] = {}
        for t, topic, d in _foxglove_dicts(frames, vanish_after):
            title = ("foxglove.PoseInFrame" if topic == "/ego/pose" else
                     "foxglove.CompressedImage" if "format" in d else "foxglove.RawImage")
            if topic not in chans:
                schema = {"type": "object", "title": title}
                sid = w.register_schema(title, "jsonschema", json.dumps(schema).encode())
                chans[topic] = w.register_channel(topic, "json", sid)
            d = dict(d, timestamp=_json_time(d["timestamp"]))
            if "data" in d:
                d["data"] = base64.b64encode(d["data"]).decode()
            w.add_message(chans[topic], t, json.dumps(d).encode(), t)
        w.finish()


def _write_ros1(path: Path, frames: list[_Frame], chunk_size: int,
                vanish_after: int | None, compression: str = "") -> None:
    from rosbags.rosbag1 import Writer

    ts, ev = _ros_events(frames, True, vanish_after)
    w = Writer(path)
    w.chunk_threshold = chunk_size
    if compression:
        w.set_compression(Writer.CompressionFormat[compression.upper()])
    with w:
        conns: dict[str, Any] = {}
        for t, topic, typ, msg in ev:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, _ser(ts.serialize_ros1, msg, typ))


def _write_ros2(path: Path, frames: list[_Frame], vanish_after: int | None,
                storage: str, compression: str = "") -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    ts, ev = _ros_events(frames, False, vanish_after)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    w = Writer(path, version=8, storage_plugin=plugin)
    if compression:
        w.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with w:
        conns: dict[str, Any] = {}
        for t, topic, typ, msg in ev:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, _ser(ts.serialize_cdr, msg, typ))


_WRITERS: dict[str, Callable[..., None]] = {
    "mcap": lambda p, f, c, v: _write_mcap_ros(p, f, False, c, v),
    "mcap-ros1": lambda p, f, c, v: _write_mcap_ros(p, f, True, c, v),
    "mcap-protobuf": _write_mcap_protobuf,
    "mcap-json": _write_mcap_json,
    "ros1": _write_ros1,
    "ros1-lz4": lambda p, f, c, v: _write_ros1(p, f, c, v, "lz4"),
    "ros1-bz2": lambda p, f, c, v: _write_ros1(p, f, c, v, "bz2"),
    "ros2": lambda p, f, c, v: _write_ros2(p, f, v, "sqlite3"),
    "ros2-mcap": lambda p, f, c, v: _write_ros2(p, f, v, "mcap"),
    "ros2-zstd-message": lambda p, f, c, v: _write_ros2(p, f, v, "sqlite3", "message"),
    "ros2-zstd-file": lambda p, f, c, v: _write_ros2(p, f, v, "sqlite3", "file"),
}


def write_camera_log(path: str | Path, container: str, n: int = 20, image: str = "png",
                     size: tuple[int, int] = (64, 48), *, pad: int = 0,
                     corrupt: frozenset[int] = frozenset(), quality: int = 95,
                     chunk_size: int = 64 * 1024, vanish_after: int | None = None,
                     relabel: Mapping[int, str] | None = None,
                     garbage: frozenset[int] = frozenset(), noise: int = 0,
                     late: frozenset[int] = frozenset()) -> CameraLog:
    """Write a log of ``n`` camera frames (see the module docstring).

    Args:
        path: the file (a folder for ``ros2`` / ``ros2-mcap``).
        container: one of :data:`CONTAINERS`.
        image: ``jpeg``, ``png`` (CompressedImage) or a raw encoding of :func:`encode_raw`
            (Image; ``mono16-be`` for big-endian 16-bit).
        size: ``(width, height)``.
        pad: bytes of row padding (raw images).
        corrupt: frame indices whose data is cut to a third.
        quality: JPEG quality.
        chunk_size: MCAP chunk size / ROS 1 chunk threshold in bytes.
        vanish_after: the camera topic stops after this many frames (the poses go on).
        relabel: frame index -> the format / encoding written in its message instead (the
            pixels unchanged; the expected frame is then ``None``).
        garbage: frame indices whose whole message is :data:`GARBAGE` (ROS containers).
        noise: add uniform grain of +-``noise`` levels (camera-like JPEG sizes; the frames are
            then no longer constant on 2x2 cells).
        late: frame indices written after the next camera frame (log times out of order in
            the file; ROS readers then differ from MCAP file order).
    """
    path = Path(path)
    frames, expect = _frames(n, image, size, pad, set(corrupt), quality, relabel or {},
                             set(garbage), noise, set(late))
    _WRITERS[container](path, frames, chunk_size, vanish_after)
    keep = len(frames) if vanish_after is None else min(vanish_after, len(frames))
    return CameraLog(path, [f.stamp for f in frames[:keep]], [f.log_time for f in frames[:keep]],
                     expect[:keep])
