"""Messages read by attribute name: rosbags dataclasses, ``mcap_ros1`` / ``mcap_ros2`` objects,
protobuf messages and JSON dicts (wrapped by :func:`wrap`) alike."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["stamp_ns", "wrap"]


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
