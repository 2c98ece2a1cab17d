"""Write one episode as a ROS2 MCAP file (``ros2`` profile, CDR messages, zstd chunks).

Message definitions are embedded the way ROS2 bag recorders embed them: the ``ros2msg``
concatenated text (the type's own fields, then every nested type after a line of 80 ``=`` and a
``MSG: pkg/Name`` line). Standard types come from the rosbags ROS2 Humble typestore;
``vision_msgs`` (not in rosbags' stores) is registered from the official ROS2 Humble
definitions (vision_msgs 4.x) below, so the same typestore can also decode the files.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path
from typing import Any

__all__ = ["TOPICS", "VISION_MSGS", "Message", "msgdef", "typestore", "write_mcap"]

#: Field lists of the vision_msgs (ROS2 Humble, 4.x) types the logs use.
VISION_MSGS: dict[str, str] = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection3DArray": (
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n"
    ),
}

#: Topic -> message type of everything a simulated log can hold.
TOPICS: dict[str, str] = {
    "/route": "nav_msgs/msg/Path",
    "/ego/odom": "nav_msgs/msg/Odometry",
    "/perception/objects": "vision_msgs/msg/Detection3DArray",
    "/camera/front/compressed": "sensor_msgs/msg/CompressedImage",
}

#: Topics recorded as latched (transient-local durability): a late subscriber still gets them.
LATCHED = frozenset({"/route"})


def _qos_yaml(durability: int) -> str:
    """``offered_qos_profiles`` as rosbag2 records it (1 = transient local, 2 = volatile)."""
    inf = "    sec: 2147483647\n    nsec: 4294967295\n"
    return (
        f"- history: 3\n  depth: 0\n  reliability: 1\n  durability: {durability}\n"
        f"  deadline:\n{inf}  lifespan:\n{inf}  liveliness: 1\n"
        f"  liveliness_lease_duration:\n{inf}  avoid_ros_namespace_conventions: false\n"
    )


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS2 Humble typestore with ``vision_msgs`` registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


@cache
def msgdef(datatype: str) -> str:
    """The ``ros2msg`` concatenated definition text of ``datatype`` (e.g. nav_msgs/msg/Path)."""
    text, _digest = typestore().generate_msgdef(datatype, ros_version=2)
    return text


@dataclass(frozen=True)
class Message:
    """One message to write: topic, time (int64 ns, used as log, publish and header time)."""

    topic: str
    t_ns: int
    data: dict[str, Any]


def write_mcap(path: str | Path, messages: Iterable[Message],
               metadata: dict[str, str] | None = None,
               topics: dict[str, str] | None = None) -> dict[str, int]:
    """Write ``messages`` (in time order) to a ROS2 MCAP file; returns counts per topic.

    ``topics`` maps topic -> message type (default :data:`TOPICS`).

    The file is written next to ``path`` and renamed into place when complete. Nothing in it
    depends on the wall clock, so the same messages always give the same bytes.
    """
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    counts: dict[str, int] = {}
    try:
        with open(tmp, "wb") as fh:
            writer = Writer(fh, compression=CompressionType.ZSTD)
            schemas: dict[str, Any] = {}
            sequence: dict[str, int] = {}
            for msg in messages:
                datatype = (topics or TOPICS)[msg.topic]
                if datatype not in schemas:
                    schemas[datatype] = writer.register_msgdef(
                        datatype, msgdef(datatype)
                    )
                schema = schemas[datatype]
                if msg.topic not in sequence:
                    _register_channel(writer, msg.topic, schema.id)
                    sequence[msg.topic] = 0
                writer.write_message(msg.topic, schema, msg.data, log_time=msg.t_ns,
                                     publish_time=msg.t_ns, sequence=sequence[msg.topic])
                sequence[msg.topic] += 1
                counts[msg.topic] = counts.get(msg.topic, 0) + 1
            if metadata:
                writer.add_metadata("anchortools.sim", {k: str(v) for k, v in metadata.items()})
            writer.finish()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return counts


def _register_channel(writer: Any, topic: str, schema_id: int) -> None:
    """Register ``topic`` with rosbag2's QoS metadata (mcap_ros2's own call records none)."""
    inner = getattr(writer, "_writer", None)
    ids = getattr(writer, "_channel_ids", None)
    if inner is None or ids is None:  # another mcap_ros2 layout: plain channel, no QoS
        return
    durability = 1 if topic in LATCHED else 2
    ids[topic] = inner.register_channel(
        topic=topic, message_encoding="cdr", schema_id=schema_id,
        metadata={"offered_qos_profiles": _qos_yaml(durability)},
    )
