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
"""

from __future__ import annotations

import math
import re
from collections import Counter, defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError
from anchortools.geometry import quat_to_rotmat, quat_to_yaw, rotmat_to_yaw, wrap_angle
from anchortools.ingest.base import (
    AgentArrays,
    FrameRefs,
    IngestOptions,
    PoseArrays,
    RawLog,
    RouteArrays,
)
from anchortools.ingest.cdr_fast import FAST_TYPES

__all__ = [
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

# --------------------------------------------------------------------------- type names

_FOXGLOVE = {
    "PoseInFrame", "PosesInFrame", "FrameTransform", "FrameTransforms", "LocationFix",
    "SceneUpdate", "CompressedImage", "RawImage",
}


def canonical_type(name: str) -> str:
    """One spelling per message type: ``pkg/msg/Name`` for ROS, ``foxglove.Name`` for Foxglove.

    Accepts ``nav_msgs/Odometry``, ``nav_msgs/msg/Odometry``, ``nav_msgs::msg::Odometry``,
    ``nav_msgs::msg::dds_::Odometry_``, ``foxglove.PoseInFrame``, ``foxglove_msgs/msg/PoseInFrame``.
    """
    s = str(name).strip().replace("::", "/").replace(".", "/") if name else ""
    parts = [p for p in s.split("/") if p and p != "dds_"]
    if not parts:
        return str(name)
    base = parts[-1]
    if base.endswith("_") and "dds_" in s:
        base = base[:-1]
    pkg = parts[0]
    if pkg in ("foxglove", "foxglove_msgs") and base in _FOXGLOVE:
        return f"foxglove.{base}"
    if len(parts) == 1:
        return base
    return f"{pkg}/msg/{base}"


_POSE_TYPES = {
    "nav_msgs/msg/Odometry": 0,
    "geometry_msgs/msg/PoseWithCovarianceStamped": 1,
    "geometry_msgs/msg/PoseStamped": 2,
    "geometry_msgs/msg/TransformStamped": 3,
    "foxglove.PoseInFrame": 4,
    "foxglove.PosesInFrame": 4,
}
_TF_TYPES = {
    "tf2_msgs/msg/TFMessage": 3, "foxglove.FrameTransform": 4, "foxglove.FrameTransforms": 4,
}
_GNSS_TYPES = {"sensor_msgs/msg/NavSatFix": 5, "foxglove.LocationFix": 5}
_AGENT_TYPES = {"vision_msgs/msg/Detection3DArray", "foxglove.SceneUpdate"}
_ROUTE_TYPES = {"nav_msgs/msg/Path"}
_FRAME_TYPES = {
    "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image",
    "foxglove.CompressedImage", "foxglove.RawImage",
}

# --------------------------------------------------------------------------- duck typing


class _Attr:
    """Attribute access over a JSON dict (recursively)."""

    __slots__ = ("_d",)

    def __init__(self, d: Mapping[str, Any]) -> None:
        self._d = d

    def __getattr__(self, name: str) -> Any:
        try:
            return wrap(self._d[name])
        except KeyError:
            raise AttributeError(name) from None


def wrap(obj: Any) -> Any:
    """Make a decoded JSON value attribute-accessible (dicts and lists of dicts)."""
    if isinstance(obj, Mapping):
        return _Attr(obj)
    if isinstance(obj, list):
        return [wrap(v) for v in obj]
    return obj


def _g(obj: Any, *names: str) -> Any:
    """First present attribute among ``names`` (None if none)."""
    if obj is None:
        return None
    if isinstance(obj, Mapping):
        obj = _Attr(obj)
    for n in names:
        v = getattr(obj, n, None)
        if v is not None:
            return wrap(v) if isinstance(v, (Mapping, list)) else v
    return None


def stamp_ns(stamp: Any) -> int | None:
    """Nanoseconds of a ROS 1/2 Time, protobuf Timestamp or JSON time dict; None if absent."""
    if stamp is None:
        return None
    if isinstance(stamp, (int, np.integer)):
        return int(stamp)
    sec = _g(stamp, "sec", "secs", "seconds")
    nsec = _g(stamp, "nanosec", "nsec", "nsecs", "nanos")
    if sec is None:
        to_nsec = getattr(stamp, "to_nsec", None)
        return int(to_nsec()) if callable(to_nsec) else None
    return int(sec) * 1_000_000_000 + int(nsec or 0)


def _vec(v: Any, names: tuple[str, ...]) -> tuple[float, ...]:
    return tuple(float(_g(v, n) or 0.0) for n in names)


def _header(msg: Any) -> tuple[int | None, str]:
    h = _g(msg, "header")
    if h is not None:
        return stamp_ns(_g(h, "stamp")), str(_g(h, "frame_id") or "")
    return stamp_ns(_g(msg, "timestamp")), str(_g(msg, "frame_id") or "")


def _pose7(pose: Any) -> tuple[float, ...]:
    p = _vec(_g(pose, "position"), ("x", "y", "z"))
    q = _vec(_g(pose, "orientation"), ("x", "y", "z", "w"))
    if q == (0.0, 0.0, 0.0, 0.0):
        q = (0.0, 0.0, 0.0, 1.0)
    return p + q


# --------------------------------------------------------------------------- per message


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


# --------------------------------------------------------------------------- ranking


@dataclass
class PoseSource:
    """A candidate source of ego poses.

    Attributes:
        topic: the topic (for a TF chain: the dynamic TF topic).
        type: canonical message type.
        role: ``pose``, ``tf`` or ``gnss``.
        count: messages on the topic (``-1`` when unknown).
        tier: type preference (0 best: Odometry ... 5 GNSS).
        name_score: +1 for names suggesting ground truth / ego localisation, -1 for SLAM/VO.
    """

    topic: str
    type: str
    role: str
    count: int
    tier: int
    name_score: int

    def as_dict(self) -> dict[str, Any]:
        return {"topic": self.topic, "type": self.type, "count": self.count}


_GOOD = ("groundtruth", "ground_truth", "odom", "ego", "localization", "localisation", "pose")
_BAD = ("slam", "estimate", "vo", "vio", "orb", "ptam")


def _name_score(topic: str) -> int:
    low = topic.lower()
    tokens = set(re.split(r"[^a-z0-9]+", low))
    if any(g in low for g in _GOOD) or "gt" in tokens:
        return 1
    if any(b in tokens for b in _BAD) or "slam" in low:
        return -1
    return 0


def _is_static_topic(topic: str) -> bool:
    return "static" in topic.lower()


def rank_pose_sources(
    topics: Mapping[str, str], counts: Mapping[str, int] | None = None
) -> list[PoseSource]:
    """Pose-source candidates, best first: by type, then name, then message count."""
    counts = counts or {}
    out = []
    for topic, typ in topics.items():
        ct = canonical_type(typ)
        n = int(counts.get(topic, -1))
        if ct in _POSE_TYPES:
            out.append(PoseSource(topic, ct, "pose", n, _POSE_TYPES[ct], _name_score(topic)))
        elif ct in _TF_TYPES and not _is_static_topic(topic):
            out.append(PoseSource(topic, ct, "tf", n, _TF_TYPES[ct], 0))
        elif ct in _GNSS_TYPES:
            out.append(PoseSource(topic, ct, "gnss", n, _GNSS_TYPES[ct], _name_score(topic)))
    out.sort(key=lambda s: (s.tier, -s.name_score, -s.count, s.topic))
    return out


def _topic_list(topics: Mapping[str, str]) -> str:
    return ", ".join(f"{t} [{canonical_type(y)}]" for t, y in sorted(topics.items())) or "none"


def choose_pose_source(
    path: str | Path,
    topics: Mapping[str, str],
    counts: Mapping[str, int] | None = None,
    topic: str | None = None,
) -> tuple[PoseSource, list[PoseSource]]:
    """The pose source to read and the ranked candidates.

    Raises:
        InputError: ``topic`` given but absent or not a pose type (lists the candidates), or
            no pose source at all (lists every topic with its type).
    """
    cands = rank_pose_sources(topics, counts)
    if topic is not None:
        names = [topic, "/" + topic.lstrip("/"), topic.lstrip("/")]
        for s in cands:
            if s.topic in names:
                return s, cands
        listed = ", ".join(f"{s.topic} [{s.type}]" for s in cands) or "none"
        why = "not in the log" if not any(n in topics for n in names) else "not a pose type"
        raise InputError(path, f"topic {topic!r} {why}; pose candidates: {listed}")
    if not cands:
        raise InputError(path, f"no pose source; topics: {_topic_list(topics)}")
    return cands[0], cands


@dataclass
class RouteSource:
    """A candidate route topic: ``tier`` 0 a route / global plan, 1 a plan or path, 2 a local
    plan or trajectory (the controller's short horizon, the least like a route)."""

    topic: str
    type: str
    count: int
    tier: int

    def as_dict(self) -> dict[str, Any]:
        return {"topic": self.topic, "type": self.type, "count": self.count}


_ROUTE_WORDS = ("route", "global", "mission")
_LOCAL_WORDS = ("local", "trajectory", "traj", "controller", "smoothed")


def _route_tier(topic: str) -> int:
    low = topic.lower()
    if any(w in low for w in _LOCAL_WORDS):
        return 2
    if any(w in low for w in _ROUTE_WORDS):
        return 0
    return 1


def rank_route_sources(
    topics: Mapping[str, str], counts: Mapping[str, int] | None = None
) -> list[RouteSource]:
    """Route candidates (``nav_msgs/Path`` topics), best first: by name tier, then topic."""
    counts = counts or {}
    out = [
        RouteSource(t, canonical_type(y), int(counts.get(t, -1)), _route_tier(t))
        for t, y in topics.items()
        if canonical_type(y) in _ROUTE_TYPES
    ]
    out.sort(key=lambda r: (r.tier, r.topic))
    return out


# --------------------------------------------------------------------------- clock


def header_stamps_valid(h: np.ndarray, jitter_s: float = 0.05) -> tuple[bool, str]:
    """Whether header stamps can serve as the clock, and why not.

    Valid: all non-zero, not all equal, non-decreasing apart from small jitter (backward
    steps of at most ``jitter_s`` seconds, on at most 5 % of the steps).
    """
    h = np.asarray(h, dtype=np.int64)
    if len(h) == 0:
        return False, "no header stamps"
    if np.any(h <= 0):
        return False, f"{int(np.sum(h <= 0))} zero or negative header stamps"
    if len(h) > 1 and np.all(h == h[0]):
        return False, "all header stamps are equal"
    d = np.diff(h)
    back = d < 0
    if np.any(d < -int(jitter_s * 1e9)):
        return False, f"header stamps go back by up to {-d.min() / 1e9:.3f} s"
    if back.sum() > 0.05 * max(len(d), 1):
        return False, f"header stamps go back on {int(back.sum())} of {len(d)} steps"
    return True, "header stamps valid"


def choose_clock(
    header_ns: np.ndarray, log_ns: np.ndarray, clock: str = "auto"
) -> tuple[str, str | None]:
    """``("header" | "log", warning or None)`` for a pose stream."""
    if clock == "log":
        return "log", None
    if clock == "header":
        ok, why = header_stamps_valid(header_ns)
        return "header", None if ok else f"clock=header requested but {why}"
    ok, why = header_stamps_valid(header_ns)
    if ok:
        return "header", None
    return "log", f"{why}; using log (receive) time"


# --------------------------------------------------------------------------- TF chain


@dataclass
class _Edge:
    h: list[int] = field(default_factory=list)
    log: list[int] = field(default_factory=list)
    v: list[tuple[float, ...]] = field(default_factory=list)


def _slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    small = s < 1e-9
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, s))
    b = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, s))
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _interp_edge(t_edge: np.ndarray, v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation and quaternion of an edge at times ``t`` (inside its range), plus validity."""
    order = np.argsort(t_edge, kind="stable")
    te, ve = t_edge[order], v[order]
    keep = np.r_[te[1:] != te[:-1], True]  # last of equal stamps
    te, ve = te[keep], ve[keep]
    ok = (t >= te[0]) & (t <= te[-1])
    out = np.full((len(t), 7), np.nan)
    if not ok.any():
        return out, ok
    tt = t[ok]
    if len(te) == 1:
        out[ok] = ve[0]
        return out, ok
    j = np.clip(np.searchsorted(te, tt, side="right") - 1, 0, len(te) - 2)
    w = ((tt - te[j]) / np.maximum(te[j + 1] - te[j], 1)).astype(np.float64)
    out[ok, :3] = ve[j, :3] + w[:, None] * (ve[j + 1, :3] - ve[j, :3])
    out[ok, 3:] = _slerp(ve[j, 3:], ve[j + 1, 3:], w)
    return out, ok


_BASE_NAMES = ("base_link", "base_footprint", "base", "ego", "ego_vehicle", "vehicle", "body",
               "chassis")


def solve_tf_chain(
    dynamic: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray]],
    static: Mapping[tuple[str, str], np.ndarray],
) -> dict[str, Any] | None:
    """Ego poses from a TF tree.

    Args:
        dynamic: ``(parent, child) -> (t_ns (n,), values (n, 7) tx ty tz qx qy qz qw)``.
        static: ``(parent, child) -> values (7,)``.

    The base frame is the end of the longest dynamic chain, preferring frames named like a
    vehicle body (``base_link``, ``base_footprint`` ...) and never a wheel; from there static
    links down to ``base_link`` are followed. The chain runs from the tree's root (the fixed
    frame). Other dynamic links are interpolated (linear / slerp) at the stamps of the link
    nearest the base; poses outside any link's time range are dropped, never extrapolated.

    Returns:
        ``None`` when there is no dynamic link, else a dict with ``t_ns``, ``x y z yaw``,
        ``chain`` (frames root -> base), ``static_links``, ``dropped`` (poses outside a link's
        range), ``root``, ``base``.
    """
    if not dynamic:
        return None
    parent_of: dict[str, tuple[str, bool]] = {}
    weight: dict[str, int] = {}
    for (p, c), (t, _) in dynamic.items():
        if c not in parent_of or len(t) > weight[c]:
            parent_of[c], weight[c] = (p, False), len(t)
    for p, c in static:
        if c not in parent_of:
            parent_of[c], weight[c] = (p, True), 0

    def chain_of(frame: str) -> list[tuple[str, str, bool]]:
        links, seen = [], {frame}
        while frame in parent_of:
            p, st = parent_of[frame]
            if p in seen:
                break
            links.append((p, frame, st))
            seen.add(p)
            frame = p
        return links[::-1]

    def score(frame: str) -> tuple[int, int, int]:
        n_dyn = sum(1 for *_, st in chain_of(frame) if not st)
        low = frame.lower().lstrip("/")
        named = 2 if low in _BASE_NAMES else (1 if low.startswith("base") else 0)
        if "wheel" in low:
            named = -1
        return (named, n_dyn, weight.get(frame, 0))

    ends = sorted({c for (_, c) in dynamic}, key=lambda f: (score(f), f), reverse=True)
    end = ends[0]
    # follow static links down to base_link when the end is not itself base_link
    base = end
    if end.lstrip("/") != "base_link":
        for c, (_p, st) in parent_of.items():
            if c.lstrip("/") == "base_link" and st:
                links = chain_of(c)
                frames = [links[0][0]] + [lk[1] for lk in links] if links else []
                idx = frames.index(end) if end in frames else -1
                if idx >= 0 and all(lk[2] for lk in links[idx:]):
                    base = c
                break
    links = chain_of(base)
    dyn_links = [(p, c) for p, c, st in links if not st]
    t_base = np.asarray(dynamic[dyn_links[-1]][0], dtype=np.int64)
    order = np.argsort(t_base, kind="stable")
    t_base = t_base[order]
    n = len(t_base)
    rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    pos = np.zeros((n, 3))
    ok = np.ones(n, dtype=bool)
    static_links = []
    for p, c, st in links:
        if st:
            v = np.broadcast_to(np.asarray(static[(p, c)], dtype=np.float64), (n, 7))
            static_links.append(f"{p}->{c}")
        elif (p, c) == dyn_links[-1]:
            v = np.asarray(dynamic[(p, c)][1], dtype=np.float64)[order]
        else:
            te, ve = dynamic[(p, c)]
            v, inside = _interp_edge(np.asarray(te, np.int64), np.asarray(ve, np.float64), t_base)
            ok &= inside
            v = np.where(inside[:, None], v, np.array([0, 0, 0, 0, 0, 0, 1.0]))
        r = quat_to_rotmat(v[:, 3], v[:, 4], v[:, 5], v[:, 6])
        pos = pos + np.einsum("nij,nj->ni", rot, v[:, :3])
        rot = rot @ r
    return {
        "t_ns": t_base[ok],
        "x": pos[ok, 0], "y": pos[ok, 1], "z": pos[ok, 2],
        "yaw": rotmat_to_yaw(rot[ok]),
        "chain": [links[0][0]] + [c for _, c, _ in links],
        "static_links": static_links,
        "dropped": int((~ok).sum()),
        "root": links[0][0],
        "base": base,
        "stamp_edge": dyn_links[-1],
    }


# --------------------------------------------------------------------------- GNSS


def fixes_to_enu(
    lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, min_move_m: float = 0.5
) -> dict[str, Any]:
    """Local ENU metres at the first fix, and yaw from the direction of motion.

    Yaw is the heading from the last fix where it was set to the first one more than
    ``min_move_m`` away; in between it is carried forward (and backwards before the first move).
    """
    import pymap3d

    lat0, lon0, alt0 = float(lat[0]), float(lon[0]), float(alt[0])
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, lat0, lon0, alt0)
    e, n, u = (np.asarray(a, dtype=np.float64) for a in (e, n, u))
    yaw = np.full(len(e), np.nan)
    ai = 0
    for i in range(1, len(e)):
        de, dn = e[i] - e[ai], n[i] - n[ai]
        if de * de + dn * dn > min_move_m * min_move_m:
            yaw[i] = math.atan2(dn, de)
            ai = i
    measured = int(np.isfinite(yaw).sum())
    if measured:
        idx = np.where(np.isfinite(yaw), np.arange(len(yaw)), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.flatnonzero(np.isfinite(yaw))[0])
        yaw = yaw[idx]
        yaw[:first] = yaw[first]
    return {"x": e, "y": n, "z": u, "yaw": yaw, "origin": (lat0, lon0, alt0),
            "yaw_measured": measured, "yaw_carried": len(e) - measured}


# --------------------------------------------------------------------------- assembler


class _Cols:
    """Column chunks: per-message rows appended, vectorised chunks appended."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self.rows: list[tuple] = []
        self.chunks: list[dict[str, np.ndarray]] = []

    def flush(self) -> None:
        if self.rows:
            a = np.array(self.rows, dtype=object)
            self.chunks.append({n: a[:, i] for i, n in enumerate(self.names)})
            self.rows = []

    def get(self, name: str, dtype: Any) -> np.ndarray:
        self.flush()
        if not self.chunks:
            return np.zeros(0, dtype=dtype)
        return np.concatenate([np.asarray(c[name]).astype(dtype) for c in self.chunks])

    def __len__(self) -> int:
        return len(self.rows) + sum(len(c[self.names[0]]) for c in self.chunks)


_POSE_COLS = ("h", "log", "x", "y", "z", "qx", "qy", "qz", "qw", "speed")


class LogAssembler:
    """Collect decoded messages of one log and turn them into a :class:`RawLog`.

    Args:
        path: the log (named in errors).
        topics: ``{topic: message type}`` of the whole log (any spelling of the type).
        options: the ingest options (``topic``, ``clock``, ``agents_topic``).
        counts: ``{topic: message count}`` where known (used to rank pose sources).

    Raises:
        InputError: no pose source, or ``options.topic`` absent / not a pose type.
    """

    def __init__(
        self,
        path: str | Path,
        topics: Mapping[str, str],
        options: IngestOptions | None = None,
        counts: Mapping[str, int] | None = None,
    ) -> None:
        self.path = Path(path)
        self.options = options or IngestOptions()
        self.topics = {t: canonical_type(y) for t, y in topics.items()}
        self.counts = dict(counts or {})
        self.source, cands = choose_pose_source(path, topics, counts, self.options.topic)
        self.candidates = cands
        self._roles: dict[str, str] = {}
        s = self.source
        if s.role == "tf":
            fam = _TF_TYPES
            for t, ct in self.topics.items():
                if ct in fam and (t == s.topic or _is_static_topic(t)):
                    self._roles[t] = "tf_static" if _is_static_topic(t) else "tf"
        else:
            self._roles[s.topic] = s.role
        for t, ct in self.topics.items():
            if ct in _AGENT_TYPES and (self.options.agents_topic in (None, t)):
                self._roles.setdefault(t, "agents")
            elif ct in _FRAME_TYPES:
                self._roles.setdefault(t, "frames")
        self.route_candidates = rank_route_sources(self.topics, self.counts)
        self.route_source: RouteSource | None = None
        forced = self.options.route_topic
        if forced is not None:
            names = [forced, "/" + forced.lstrip("/"), forced.lstrip("/")]
            hit = [r for r in self.route_candidates if r.topic in names]
            if not hit:
                listed = ", ".join(r.topic for r in self.route_candidates) or "none"
                raise InputError(self.path, f"route topic {forced!r} is not a nav_msgs/Path "
                                            f"topic of this log; route candidates: {listed}")
            self.route_source = hit[0]
        elif self.route_candidates:
            self.route_source = self.route_candidates[0]
        if self.route_source is not None:
            self._roles.setdefault(self.route_source.topic, "route")
        self._routes: list[tuple[int, int, str, np.ndarray]] = []
        self._pose = _Cols(_POSE_COLS)
        self._frame_ids: Counter[str] = Counter()
        self._child_ids: Counter[str] = Counter()
        self._fix = _Cols(("h", "log", "status", "lat", "lon", "alt"))
        self._dyn: dict[tuple[str, str], _Edge] = defaultdict(_Edge)
        self._static: dict[tuple[str, str], tuple[float, ...]] = {}
        self._agents: list[tuple] = []
        self._frames: list[tuple[int, int | None, str, str, int]] = []
        self._frame_count: Counter[str] = Counter()
        self.warnings: list[str] = []
        self.skipped = 0

    # -- what to decode
    def role(self, topic: str) -> str | None:
        """``pose``, ``tf``, ``tf_static``, ``gnss``, ``agents``, ``frames``, ``route`` or None."""
        return self._roles.get(topic)

    def wants(self, topic: str) -> bool:
        """Whether messages of ``topic`` are needed at all."""
        return topic in self._roles

    def fast_type(self, topic: str) -> str | None:
        """The canonical type when raw bytes of ``topic`` may go to ``cdr_fast`` decoders."""
        ct = self.topics.get(topic)
        if self._roles.get(topic) in ("pose", "gnss") and ct in FAST_TYPES:
            return ct
        return None

    @property
    def decode_topics(self) -> list[str]:
        """Topics whose messages must be decoded (everything :meth:`wants`)."""
        return sorted(self._roles)

    # -- adding
    def add(
        self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Add one decoded message (duck-typed object or JSON dict) logged at ``log_time_ns``."""
        role = self._roles.get(topic)
        if role is None:
            return
        if isinstance(msg, Mapping):
            msg = _Attr(msg)
        ct = self.topics[topic]
        log_time_ns = int(log_time_ns)
        if role == "pose":
            t, frame, child, p, speed = pose_from_msg(ct, msg)
            self._pose.rows.append((t if t is not None else 0, log_time_ns, *p, speed))
            self._frame_ids[frame] += 1
            self._child_ids[child] += 1
        elif role in ("tf", "tf_static"):
            for t, parent, child, v in transforms_from_msg(ct, msg):
                if role == "tf_static":
                    self._static[(parent, child)] = v
                else:
                    e = self._dyn[(parent, child)]
                    e.h.append(t if t is not None else 0)
                    e.log.append(log_time_ns)
                    e.v.append(v)
        elif role == "gnss":
            t, frame, status, lat, lon, alt = fix_from_msg(ct, msg)
            self._fix.rows.append((t if t is not None else 0, log_time_ns, status, lat, lon, alt))
            self._frame_ids[frame] += 1
        elif role == "agents":
            for t, frame, aid, cat, vals in _agents_from_msg(ct, msg):
                t = t if t is not None else 0
                self._agents.append((t, log_time_ns, frame, aid, cat, *vals))
        elif role == "frames":
            t, fmt = _frame_from_msg(ct, msg)
            self.add_frame(topic, log_time_ns, t, fmt)
        elif role == "route":
            t, frame = _header(msg)
            pts = [_pose7(_g(p, "pose"))[:2] for p in (_g(msg, "poses") or [])]
            xy = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
            self._routes.append((t if t is not None else 0, log_time_ns, frame, xy))

    def add_decoded(self, topic: str, cols: Mapping[str, Any], log_time_ns: Any) -> None:
        """Add a batch decoded by :mod:`anchortools.ingest.cdr_fast` (same topic, read order)."""
        role = self._roles.get(topic)
        log = np.asarray(log_time_ns, dtype=np.int64)
        n = len(log)
        if role == "pose":
            speed = (
                np.sqrt(cols["vx"] ** 2 + cols["vy"] ** 2 + cols["vz"] ** 2)
                if "vx" in cols else np.full(n, np.nan)
            )
            self._pose.flush()
            chunk = {k: cols[k] for k in ("x", "y", "z", "qx", "qy", "qz", "qw")}
            chunk.update(h=cols["stamp_ns"], log=log, speed=speed)
            self._pose.chunks.append(chunk)
            self._frame_ids[cols.get("frame_id", "")] += n
            self._child_ids[cols.get("child_frame_id", "")] += n
        elif role == "gnss":
            self._fix.flush()
            self._fix.chunks.append({
                "h": cols["stamp_ns"], "log": log, "status": cols["status"],
                "lat": cols["latitude"], "lon": cols["longitude"], "alt": cols["altitude"],
            })
            self._frame_ids[cols.get("frame_id", "")] += n
        else:
            raise ValueError(f"topic {topic!r} has role {role!r}: no vectorised batches")

    def add_frame(
        self, topic: str, log_time_ns: int, header_ns: int | None = None, fmt: str = "",
        offset: int | None = None,
    ) -> None:
        """Add a camera-frame reference (no pixels); ``offset`` defaults to the message's
        index within its topic."""
        k = self._frame_count[topic]
        self._frame_count[topic] += 1
        loc = k if offset is None else offset
        self._frames.append((int(log_time_ns), header_ns, topic, fmt, loc))

    # -- finishing
    def _clock(self, h: np.ndarray, log: np.ndarray) -> str:
        clock, warn = choose_clock(h, log, self.options.clock)
        if warn:
            self.warnings.append(f"{self.source.topic}: {warn}")
        return clock

    def finish(self, log_id: str, source: str | Path, format: str) -> RawLog:
        """Build the :class:`RawLog` (poses in read order)."""
        s = self.source
        info: dict[str, Any] = {
            "candidates": [c.as_dict() for c in self.candidates if c.topic != s.topic],
        }
        pose_source: dict[str, Any] = {"topic": s.topic, "type": s.type}
        if s.role == "pose":
            poses, clock = self._finish_pose(pose_source)
            world = pose_source["frame"]
        elif s.role == "tf":
            poses, clock, world = self._finish_tf(pose_source, info)
        else:
            poses, clock, world = self._finish_gnss(pose_source, info)
        if len(poses) == 0:
            raise InputError(self.path, f"pose source {s.topic} [{s.type}] yielded no poses")
        info.update(pose_source=pose_source, clock=clock, world_frame=world or "unknown")
        info["pose_count"] = len(poses)
        agents = self._finish_agents(poses, clock, world, pose_source.get("child_frame", ""), info)
        frames = self._finish_frames(clock)
        if frames is not None:
            info["frame_topics"] = dict(self._frame_count)
        routes = self._finish_routes(poses, clock, world, pose_source.get("child_frame", ""), info)
        return RawLog(log_id=log_id, source=Path(source), format=format, poses=poses,
                      agents=agents, frames=frames, info=info, warnings=list(self.warnings),
                      routes=routes)

    def _finish_routes(
        self, poses: PoseArrays, clock: str, world: str, base: str, info: dict[str, Any]
    ) -> RouteArrays | None:
        """Route messages in the world frame, in time order (``info["route_source"]``)."""
        rs = self.route_source
        others = [r.as_dict() for r in self.route_candidates if rs is None or r.topic != rs.topic]
        if rs is None:
            info["route_source"] = None
            return None
        kept: list[tuple[int, np.ndarray]] = []
        skipped: Counter[str] = Counter()
        order = np.argsort(poses.t_ns, kind="stable")
        pt = poses.t_ns[order]
        frames_seen: Counter[str] = Counter()
        for h, log_t, frame, xy in self._routes:
            t = h if clock == "header" else log_t
            frames_seen[frame] += 1
            if clock == "header" and h <= 0:
                skipped["no header stamp"] += 1
                continue
            xy = xy[np.isfinite(xy).all(axis=1)]
            if len(xy) == 0:
                skipped["no points"] += 1
                continue
            f = frame.lstrip("/")
            if f == "" or f == world.lstrip("/"):
                kept.append((t, xy))
            elif base and f == base.lstrip("/"):
                if len(pt) == 0 or not pt[0] <= t <= pt[-1]:
                    skipped["body frame, outside the poses' time range"] += 1
                    continue
                ex = float(np.interp(t, pt, poses.x[order]))
                ey = float(np.interp(t, pt, poses.y[order]))
                eyaw = float(np.interp(t, pt, np.unwrap(poses.yaw[order])))
                c, s_ = math.cos(eyaw), math.sin(eyaw)
                kept.append((t, np.stack([ex + c * xy[:, 0] - s_ * xy[:, 1],
                                          ey + s_ * xy[:, 0] + c * xy[:, 1]], axis=1)))
            else:
                skipped[f"frame {frame!r} is neither {world!r} nor {base!r}"] += 1
        for why, n in sorted(skipped.items()):
            self.warnings.append(f"{rs.topic}: {n} route message(s) skipped ({why})")
        info["route_source"] = {
            "topic": rs.topic, "type": rs.type,
            "frame": frames_seen.most_common(1)[0][0] if frames_seen else "",
            "messages": len(kept), "points": int(sum(len(xy) for _, xy in kept)),
            "skipped": int(sum(skipped.values())), "candidates": others,
        }
        if not kept:
            return None
        kept.sort(key=lambda m: m[0])
        sizes = [len(xy) for _, xy in kept]
        allxy = np.concatenate([xy for _, xy in kept])
        return RouteArrays(
            t_ns=np.repeat([t for t, _ in kept], sizes),
            seq=np.repeat(np.arange(len(kept)), sizes),
            point=np.concatenate([np.arange(k) for k in sizes]),
            x=allxy[:, 0], y=allxy[:, 1],
        )

    def _finish_pose(self, ps: dict[str, Any]) -> tuple[PoseArrays, str]:
        c = self._pose
        h, log = c.get("h", np.int64), c.get("log", np.int64)
        clock = self._clock(h, log)
        t = h if clock == "header" else log
        q = [c.get(k, np.float64) for k in ("qx", "qy", "qz", "qw")]
        yaw = quat_to_yaw(*q) if len(t) else np.zeros(0)
        ps["frame"] = self._frame_ids.most_common(1)[0][0] if self._frame_ids else ""
        child = self._child_ids.most_common(1)[0][0] if self._child_ids else ""
        ps["child_frame"] = child
        return PoseArrays(t, c.get("x", np.float64), c.get("y", np.float64),
                          c.get("z", np.float64), yaw, c.get("speed", np.float64)), clock

    def _finish_tf(self, ps: dict[str, Any], info: dict[str, Any]) -> tuple[PoseArrays, str, str]:
        if not self._dyn:
            raise InputError(self.path, f"{self.source.topic}: no dynamic transforms, no TF chain")
        # clock on the link with the most messages nearest to a base frame: decide on all links
        probe = solve_tf_chain(
            {k: (np.asarray(e.h, np.int64), np.asarray(e.v)) for k, e in self._dyn.items()},
            {k: np.asarray(v) for k, v in self._static.items()},
        )
        assert probe is not None
        e = self._dyn[probe["stamp_edge"]]
        clock = self._clock(np.asarray(e.h, np.int64), np.asarray(e.log, np.int64))
        if clock == "log":
            probe = solve_tf_chain(
                {k: (np.asarray(e.log, np.int64), np.asarray(e.v)) for k, e in self._dyn.items()},
                {k: np.asarray(v) for k, v in self._static.items()},
            )
            assert probe is not None
        ps.update(frame=probe["root"], child_frame=probe["base"], chain=probe["chain"],
                  static_links=probe["static_links"],
                  static_topics=[t for t, r in self._roles.items() if r == "tf_static"])
        if probe["dropped"]:
            self.warnings.append(
                f"{self.source.topic}: {probe['dropped']} poses outside the time range of a "
                "TF link were dropped (no extrapolation)"
            )
        info["tf_dropped"] = probe["dropped"]
        n = len(probe["t_ns"])
        poses = PoseArrays(probe["t_ns"], probe["x"], probe["y"], probe["z"], probe["yaw"],
                           np.full(n, np.nan))
        return poses, clock, probe["root"]

    def _finish_gnss(self, ps: dict[str, Any], info: dict[str, Any]) -> tuple[PoseArrays, str, str]:
        c = self._fix
        h, log = c.get("h", np.int64), c.get("log", np.int64)
        status = c.get("status", np.int64)
        lat, lon, alt = (c.get(k, np.float64) for k in ("lat", "lon", "alt"))
        good = (status >= 0) & np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt)
        info["gnss_skipped"] = {"no_fix": int((status < 0).sum()),
                                "nan": int((~(np.isfinite(lat) & np.isfinite(lon))).sum())}
        ps["frame"] = self._frame_ids.most_common(1)[0][0] if self._frame_ids else ""
        ps["child_frame"] = ps["frame"]
        if not good.any():
            raise InputError(self.path, f"{self.source.topic}: no valid GNSS fix")
        clock = self._clock(h[good], log[good])
        t = (h if clock == "header" else log)[good]
        enu = fixes_to_enu(lat[good], lon[good], alt[good])
        lat0, lon0, alt0 = enu["origin"]
        world = f"enu@{lat0:.7f},{lon0:.7f},{alt0:.2f}"
        info["yaw_source"] = "direction of motion (> 0.5 m between fixes), carried forward"
        info["yaw_measured"] = enu["yaw_measured"]
        info["yaw_carried"] = enu["yaw_carried"]
        if enu["yaw_carried"]:
            self.warnings.append(
                f"{self.source.topic}: yaw from the direction of motion; carried forward on "
                f"{enu['yaw_carried']} of {len(t)} fixes that moved <= 0.5 m"
            )
        return PoseArrays(t, enu["x"], enu["y"], enu["z"], enu["yaw"], np.full(len(t), np.nan)), \
            clock, world

    def _finish_agents(
        self, poses: PoseArrays, clock: str, world: str, base: str, info: dict[str, Any]
    ) -> AgentArrays | None:
        if not self._agents:
            return None
        rows = self._agents
        t = np.array([r[0] if clock == "header" else r[1] for r in rows], dtype=np.int64)
        frames = [r[2] for r in rows]
        aid = np.array([r[3] for r in rows], dtype=object)
        cat = np.array([r[4] for r in rows], dtype=object)
        v = np.array([r[5:] for r in rows], dtype=np.float64)
        x, y, yaw = v[:, 0].copy(), v[:, 1].copy(), v[:, 2].copy()
        keep = np.ones(len(rows), dtype=bool)
        in_base = np.array([f.lstrip("/") == base.lstrip("/") and f != "" for f in frames])
        in_world = np.array([f.lstrip("/") == world.lstrip("/") or f == "" for f in frames])
        if in_base.any():
            order = np.argsort(poses.t_ns, kind="stable")
            pt = poses.t_ns[order]
            tb = t[in_base]
            inside = (tb >= pt[0]) & (tb <= pt[-1])
            ex = np.interp(tb, pt, poses.x[order])
            ey = np.interp(tb, pt, poses.y[order])
            eyaw = np.interp(tb, pt, np.unwrap(poses.yaw[order]))
            c, s = np.cos(eyaw), np.sin(eyaw)
            bx, by = x[in_base], y[in_base]
            x[in_base] = ex + c * bx - s * by
            y[in_base] = ey + s * bx + c * by
            yaw[in_base] = yaw[in_base] + eyaw
            sub = keep[in_base]
            sub &= inside
            keep[in_base] = sub
        other = ~(in_base | in_world)
        if other.any():
            bad = sorted({f for f, o in zip(frames, other, strict=True) if o})
            self.warnings.append(f"agents in frames {bad} (not {world} or {base}) were skipped")
            keep &= ~other
        if not keep.any():
            return None
        t, aid, cat, x, y, yaw = t[keep], aid[keep], cat[keep], x[keep], y[keep], yaw[keep]
        length, width = v[keep, 3], v[keep, 4]
        vx, vy = np.full(len(t), np.nan), np.full(len(t), np.nan)
        untracked = np.array([a.startswith("#") for a in aid])
        for a in np.unique(aid[~untracked]):
            idx = np.flatnonzero(aid == a)
            idx = idx[np.argsort(t[idx], kind="stable")]
            tt = t[idx].astype(np.float64) / 1e9
            if len(idx) >= 2 and np.all(np.diff(tt) > 0):
                vx[idx] = np.gradient(x[idx], tt)
                vy[idx] = np.gradient(y[idx], tt)
        if untracked.any():
            self.warnings.append(f"{int(untracked.sum())} detections without a tracking id")
        info["agents_velocity"] = "finite differences of each id's track"
        return AgentArrays(t, aid, cat, x, y, wrap_angle(yaw), length, width, vx, vy)

    def _finish_frames(self, clock: str) -> FrameRefs | None:
        if not self._frames:
            return None
        fr = self._frames
        t = np.array([(r[1] if (clock == "header" and r[1]) else r[0]) for r in fr], np.int64)
        return FrameRefs(t, [r[2] for r in fr], [r[3] for r in fr],
                         np.array([r[4] for r in fr], dtype=np.int64))

