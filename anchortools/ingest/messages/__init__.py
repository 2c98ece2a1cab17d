"""ROS / Foxglove message semantics shared by every message-log reader (bags, MCAP).

Nothing here knows about containers. Messages are read by attribute name ("duck typing"), so
the same code handles rosbags dataclasses, ``mcap_ros1`` / ``mcap_ros2`` decoded objects,
protobuf messages (``foxglove_schemas_protobuf``) and JSON dicts (wrapped by :func:`wrap`).

How a reader uses it (the whole API)::

    asm = LogAssembler(path, {topic: type_name, ...}, options, counts={topic: n, ...})
    # decide what to decode BEFORE reading: ranking needs only names, types and counts
    for topic, raw, log_time_ns in container:           # in file order
        if not asm.wants(topic):
            continue                                     # images, IMU, ... never decoded
        if asm.role(topic) == "frames":                  # camera: time + format only
            asm.add_frame(topic, log_time_ns, header_ns, fmt)   # or asm.add(topic, msg, t)
        elif (ct := asm.fast_type(topic)) and batch_is_cdr:
            cols = cdr_fast.decode_pose_cdr(payloads, ct)       # vectorised, or None
            asm.add_decoded(topic, cols, log_times) if cols else [asm.add(...) ...]
        else:
            asm.add(topic, decode(raw), log_time_ns)
    raw_log = asm.finish(log_id, path, "mcap")           # RawLog, poses in read order

- :attr:`LogAssembler.source` is the chosen :class:`PoseSource`; ``asm.candidates`` the
  ranked list. ``options.topic`` forces a topic (a TF topic selects the TF chain).
- Roles: ``pose`` (Odometry, PoseStamped, PoseWithCovarianceStamped, TransformStamped,
  Foxglove PoseInFrame / PosesInFrame), ``tf`` / ``tf_static`` (TFMessage, Foxglove
  FrameTransform(s); ``static`` in the topic name marks static ones), ``gnss`` (NavSatFix,
  Foxglove LocationFix), ``agents`` (vision_msgs Detection3DArray, Foxglove SceneUpdate),
  ``frames`` (sensor_msgs Image / CompressedImage, Foxglove CompressedImage / RawImage).
- ``route`` (nav_msgs Path): one route topic per log, chosen by :func:`rank_route_sources`
  (a route or global plan over a plain plan over a local plan / trajectory);
  ``options.route_topic`` forces one. Its points land in ``RawLog.routes`` in the poses' world
  frame (a route in the ego's body frame is moved there with the ego pose of its stamp; one in
  another frame is skipped with a warning).
- Clock: every message keeps its header stamp and its log time; ``finish`` picks one with
  :func:`choose_clock` (``auto``: header stamps when valid, else log time with a warning).
- ``finish`` raises :class:`~anchortools.errors.InputError` when the chosen source yielded no
  pose (e.g. a TF tree with no chain, GNSS without a valid fix).

Functions usable alone: :func:`canonical_type`, :func:`rank_pose_sources`,
:func:`choose_pose_source`, :func:`pose_from_msg`, :func:`transforms_from_msg`,
:func:`fix_from_msg`, :func:`choose_clock`, :func:`solve_tf_chain`, :func:`fixes_to_enu`.

One job a module: :mod:`.type_names` (spellings, the types of each role), :mod:`.duck`
(attribute access, stamps), :mod:`.extract` (the fields of one message), :mod:`.ranking`
(pose and route sources), :mod:`.clock`, :mod:`.tf` (the TF chain), :mod:`.gnss` (fixes to
ENU) and :mod:`.assembler` (:class:`LogAssembler`); everything above is importable from here.
"""

from __future__ import annotations

from anchortools.ingest.messages.assembler import LogAssembler
from anchortools.ingest.messages.clock import choose_clock, header_stamps_valid
from anchortools.ingest.messages.duck import stamp_ns, wrap
from anchortools.ingest.messages.extract import fix_from_msg, pose_from_msg, transforms_from_msg
from anchortools.ingest.messages.gnss import fixes_to_enu
from anchortools.ingest.messages.ranking import (
    PoseSource,
    RouteSource,
    choose_pose_source,
    rank_pose_sources,
    rank_route_sources,
)
from anchortools.ingest.messages.tf import solve_tf_chain
from anchortools.ingest.messages.type_names import FRAME_TYPES, IMAGE_TYPES, canonical_type

__all__ = [
    "FRAME_TYPES",
    "IMAGE_TYPES",
    "LogAssembler",
    "PoseSource",
    "RouteSource",
    "canonical_type",
    "choose_clock",
    "choose_pose_source",
    "fix_from_msg",
    "fixes_to_enu",
    "header_stamps_valid",
    "pose_from_msg",
    "rank_pose_sources",
    "rank_route_sources",
    "solve_tf_chain",
    "stamp_ns",
    "transforms_from_msg",
    "wrap",
]
