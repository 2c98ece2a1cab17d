"""The fields of one message of each role: pose, transforms, GNSS fix, agents, camera frame."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from anchortools.geometry import quat_to_yaw
from anchortools.ingest.messages.duck import _g, _header, _pose7, _vec, stamp_ns

__all__ = ["fix_from_msg", "pose_from_msg", "transforms_from_msg"]


def pose_from_msg(ctype: str, msg: Any) -> tuple[int | None, str, str, tuple[float, ...], float]:
    """``(stamp_ns, frame, child_frame, (x, y, z, qx, qy, qz, qw), speed)`` of one pose message.

    ``speed`` is the norm of ``twist.twist.linear`` for Odometry (body frame), else NaN.
    """
    t, frame = _header(msg)
    child = ""
    speed = float("nan")
    if ctype == "nav_msgs/msg/Odometry":
        child = str(_g(msg, "child_frame_id") or "")
        p = _pose7(_g(_g(msg, "pose"), "pose"))
        lin = _vec(_g(_g(_g(msg, "twist"), "twist"), "linear"), ("x", "y", "z"))
        speed = math.sqrt(sum(v * v for v in lin))
    elif ctype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        p = _pose7(_g(_g(msg, "pose"), "pose"))
    elif ctype == "geometry_msgs/msg/TransformStamped":
        child = str(_g(msg, "child_frame_id") or "")
        tr = _g(msg, "transform")
        p = _vec(_g(tr, "translation"), ("x", "y", "z")) + _vec(
            _g(tr, "rotation"), ("x", "y", "z", "w")
        )
    elif ctype == "foxglove.PosesInFrame":
        poses = _g(msg, "poses") or []
        if not len(poses):
            return t, frame, child, (float("nan"),) * 7, speed
        p = _pose7(poses[0])
    else:  # PoseStamped, foxglove.PoseInFrame
        p = _pose7(_g(msg, "pose"))
    return t, frame, child, p, speed


def transforms_from_msg(
    ctype: str, msg: Any
) -> list[tuple[int | None, str, str, tuple[float, ...]]]:
    """Every transform in a TF-like message: ``(stamp_ns, parent, child, (tx..tz, qx..qw))``."""
    out = []
    if ctype == "tf2_msgs/msg/TFMessage":
        for tr in _g(msg, "transforms") or []:
            t, parent = _header(tr)
            child = str(_g(tr, "child_frame_id") or "")
            x = _g(tr, "transform")
            out.append((t, parent, child, _vec(_g(x, "translation"), ("x", "y", "z"))
                        + _vec(_g(x, "rotation"), ("x", "y", "z", "w"))))
    elif ctype in ("foxglove.FrameTransform", "foxglove.FrameTransforms"):
        items = _g(msg, "transforms") if ctype == "foxglove.FrameTransforms" else [msg]
        for tr in items or []:
            out.append((
                stamp_ns(_g(tr, "timestamp")),
                str(_g(tr, "parent_frame_id") or ""),
                str(_g(tr, "child_frame_id") or ""),
                _vec(_g(tr, "translation"), ("x", "y", "z"))
                + _vec(_g(tr, "rotation"), ("x", "y", "z", "w")),
            ))
    return out


def fix_from_msg(ctype: str, msg: Any) -> tuple[int | None, str, int, float, float, float]:
    """``(stamp_ns, frame, status, lat, lon, alt)`` of a GNSS fix (status 0 when unknown)."""
    t, frame = _header(msg)
    status = 0
    if ctype == "sensor_msgs/msg/NavSatFix":
        st = _g(msg, "status")
        s = _g(st, "status") if st is not None and not isinstance(st, (int, np.integer)) else st
        status = int(s) if s is not None else 0
    lat = float(_g(msg, "latitude") if _g(msg, "latitude") is not None else float("nan"))
    lon = float(_g(msg, "longitude") if _g(msg, "longitude") is not None else float("nan"))
    alt = _g(msg, "altitude")
    return t, frame, status, lat, lon, float(alt) if alt is not None else 0.0


def _agents_from_msg(ctype: str, msg: Any) -> list[tuple[int | None, str, str, str, tuple]]:
    """``(stamp_ns, frame, agent_id, category, (x, y, yaw, length, width))`` per object."""
    out = []
    if ctype == "vision_msgs/msg/Detection3DArray":
        t0, frame0 = _header(msg)
        for i, det in enumerate(_g(msg, "detections") or []):
            t, frame = _header(det)
            t, frame = (t or t0), (frame or frame0)
            res = _g(det, "results") or []
            cat = "unknown"
            if len(res):
                hyp = _g(res[0], "hypothesis")
                cid = _g(hyp, "class_id") if hyp is not None else None
                if cid is None:
                    cid = _g(res[0], "id", "class_id")
                if cid is not None and str(cid) != "":
                    cat = str(cid)
            aid = _g(det, "id")
            aid = str(aid) if aid not in (None, "") else f"#{i}"
            bbox = _g(det, "bbox")
            p = _pose7(_g(bbox, "center"))
            size = _vec(_g(bbox, "size"), ("x", "y"))
            yaw = float(quat_to_yaw(*p[3:]))
            out.append((t, frame, aid, cat, (p[0], p[1], yaw, size[0], size[1])))
    elif ctype == "foxglove.SceneUpdate":
        for ent in _g(msg, "entities") or []:
            cubes = _g(ent, "cubes") or []
            if not len(cubes):
                continue
            t = stamp_ns(_g(ent, "timestamp"))
            frame = str(_g(ent, "frame_id") or "")
            cat = "unknown"
            for kv in _g(ent, "metadata") or []:
                if str(_g(kv, "key")) in ("category", "class", "label", "type"):
                    cat = str(_g(kv, "value"))
            p = _pose7(_g(cubes[0], "pose"))
            size = _vec(_g(cubes[0], "size"), ("x", "y"))
            yaw = float(quat_to_yaw(*p[3:]))
            out.append((t, frame, str(_g(ent, "id") or ""), cat,
                        (p[0], p[1], yaw, size[0], size[1])))
    return out


def _frame_from_msg(ctype: str, msg: Any) -> tuple[int | None, str]:
    t, _ = _header(msg)
    fmt = _g(msg, "format") if "CompressedImage" in ctype else _g(msg, "encoding")
    return t, str(fmt or "")
