"""One spelling per message type, and the types of each role (pose, TF, GNSS, agents,
route, camera frames)."""

from __future__ import annotations

__all__ = ["FRAME_TYPES", "IMAGE_TYPES", "canonical_type"]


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
#: ROS camera messages whose header stamp and format the readers peek from the raw bytes
#: (:func:`anchortools.ingest.cdr_fast.peek_image`), never decoding the pixels.
IMAGE_TYPES: tuple[str, ...] = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
#: Every camera-frame type (role ``frames``): the ROS ones and Foxglove's.
FRAME_TYPES: frozenset[str] = frozenset(
    {*IMAGE_TYPES, "foxglove.CompressedImage", "foxglove.RawImage"}
)
