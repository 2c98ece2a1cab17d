"""Simulator state -> ROS2 messages (as plain dicts for the CDR encoder), in a right-handed frame.

highway-env draws x to the right along the road and y *down* the screen, and measures heading
clockwise on screen. The logs use a right-handed world frame ``map``: ``x_w = x``,
``y_w = -y``, ``yaw = -heading`` (counter-clockwise from +x, DESIGN.md's convention). The ego's
twist is in its body frame (REP-103: x forward, y left): the simulator's bicycle model moves the
car at slip angle ``beta = atan(tan(steering) / 2)`` off its heading, so
``v_body = speed * (cos beta, -sin beta)`` (the sign flips with the y axis) and
``yaw_rate = -speed * sin(beta) / (length / 2)``.

This module does not import highway-env: it reads the vehicles' attributes.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np

__all__ = [
    "HEIGHTS",
    "Recorder",
    "encode_png",
    "sim_to_world",
    "stamp",
    "yaw_quaternion",
]

#: Box heights (m) by category: highway-env is 2-D, so the logs give each class a typical one.
HEIGHTS = {"car": 1.5, "truck": 3.5, "barrier": 1.0}

_ZERO36 = [0.0] * 36


def sim_to_world(x: float, y: float, heading: float) -> tuple[float, float, float]:
    """Simulator (y down, heading clockwise) -> world (y up, yaw counter-clockwise, wrapped)."""
    yaw = math.remainder(-float(heading), 2.0 * math.pi)
    return float(x), -float(y), yaw


def yaw_quaternion(yaw: float) -> dict[str, float]:
    """Quaternion (ROS order x, y, z, w) of a rotation by ``yaw`` about +z."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * yaw), "w": math.cos(0.5 * yaw)}


def stamp(t_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` of an int64 nanosecond time."""
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 frame (Pillow, a dependency of matplotlib)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), "RGB").save(buf, format="PNG")
    return buf.getvalue()


def category_of(obj: Any) -> str:
    """``car``, ``truck`` (our long traffic vehicles) or ``barrier`` (static road objects)."""
    cat = getattr(obj, "anchor_category", None)
    if cat:
        return str(cat)
    return "car" if hasattr(obj, "action") else "barrier"


class Recorder:
    """Builds the episode's messages; gives every road user a stable id on first sight.

    Ids are small integers as strings in order of first appearance (``"0"`` is the ego), kept
    on the simulator objects themselves, so they survive the traffic list being rebuilt.

    Args:
        frame_id: the world frame's name.
        sensor_range: road users farther than this from the ego (m) are not detected.
    """

    def __init__(self, frame_id: str = "map", sensor_range: float = 100.0) -> None:
        self.frame_id = frame_id
        self.sensor_range = float(sensor_range)
        self._next_id = 0

    def id_of(self, obj: Any) -> str:
        oid = getattr(obj, "anchor_id", None)
        if oid is None:
            oid = str(self._next_id)
            self._next_id += 1
            obj.anchor_id = oid
        return oid

    def _header(self, t_ns: int) -> dict[str, Any]:
        return {"stamp": stamp(t_ns), "frame_id": self.frame_id}

    def odometry(self, t_ns: int, ego: Any) -> dict[str, Any]:
        """``nav_msgs/msg/Odometry`` of the ego (pose in ``map``, twist in ``base_link``)."""
        self.id_of(ego)
        x, y, yaw = sim_to_world(ego.position[0], ego.position[1], ego.heading)
        speed = float(ego.speed)
        beta = math.atan(0.5 * math.tan(float(ego.action.get("steering", 0.0))))
        return {
            "header": self._header(t_ns),
            "child_frame_id": "base_link",
            "pose": {
                "pose": {"position": {"x": x, "y": y, "z": 0.0},
                         "orientation": yaw_quaternion(yaw)},
                "covariance": _ZERO36,
            },
            "twist": {
                "twist": {
                    "linear": {"x": speed * math.cos(beta), "y": -speed * math.sin(beta),
                               "z": 0.0},
                    "angular": {"x": 0.0, "y": 0.0,
                                "z": -speed * math.sin(beta) / (0.5 * float(ego.LENGTH))},
                },
                "covariance": _ZERO36,
            },
        }

    def detections(self, t_ns: int, ego: Any, others: list[Any]) -> dict[str, Any]:
        """``vision_msgs/msg/Detection3DArray`` of the road users within sensor range."""
        header = self._header(t_ns)
        dets = []
        for obj in others:
            if obj is ego:
                continue
            if float(np.hypot(*(obj.position - ego.position))) > self.sensor_range:
                continue
            oid = self.id_of(obj)
            cat = category_of(obj)
            x, y, yaw = sim_to_world(obj.position[0], obj.position[1], obj.heading)
            pose = {"position": {"x": x, "y": y, "z": 0.0}, "orientation": yaw_quaternion(yaw)}
            dets.append({
                "header": header,
                "results": [{"hypothesis": {"class_id": cat, "score": 1.0},
                             "pose": {"pose": pose, "covariance": _ZERO36}}],
                "bbox": {"center": pose,
                         "size": {"x": float(obj.LENGTH), "y": float(obj.WIDTH),
                                  "z": HEIGHTS.get(cat, 1.5)}},
                "id": oid,
            })
        return {"header": header, "detections": dets}

    def path(self, t_ns: int, points: np.ndarray, headings: np.ndarray) -> dict[str, Any]:
        """``nav_msgs/msg/Path`` of a route given in the simulator frame."""
        header = self._header(t_ns)
        poses = []
        for (px, py), h in zip(points, headings, strict=True):
            x, y, yaw = sim_to_world(px, py, h)
            poses.append({"header": header,
                          "pose": {"position": {"x": x, "y": y, "z": 0.0},
                                   "orientation": yaw_quaternion(yaw)}})
        return {"header": header, "poses": poses}

    def image(self, t_ns: int, rgb: np.ndarray) -> dict[str, Any]:
        """``sensor_msgs/msg/CompressedImage`` (PNG) of a rendered frame."""
        return {"header": {"stamp": stamp(t_ns), "frame_id": "camera_front"},
                "format": "png", "data": encode_png(rgb)}
