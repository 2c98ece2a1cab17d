"""Small, vectorised rigid-body helpers shared by the readers (SI units, radians)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["quat_to_rotmat", "quat_to_yaw", "rotmat_to_yaw", "to_ego", "to_world", "wrap_angle"]


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def quat_to_yaw(
    qx: npt.ArrayLike, qy: npt.ArrayLike, qz: npt.ArrayLike, qw: npt.ArrayLike
) -> np.ndarray:
    """Heading of the body x axis in the parent's x-y plane (ROS quaternion order x, y, z, w).

    This is the yaw of a Z-Y-X (yaw-pitch-roll) decomposition, counter-clockwise from +x,
    robust for any roll and pitch short of +-90 degrees. The quaternion need not be unit: both
    arguments of the arctangent scale with its squared norm (rounded 6-decimal quaternions, as
    in EuRoC files, would otherwise cost ~1e-3 rad).
    """
    qx, qy, qz, qw = (np.asarray(v, dtype=np.float64) for v in (qx, qy, qz, qw))
    return np.arctan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)


def quat_to_rotmat(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions (normalised here)."""
    q = np.stack([np.asarray(v, dtype=np.float64) for v in (qx, qy, qz, qw)], axis=-1)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty((*q.shape[:-1], 3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def rotmat_to_yaw(r: np.ndarray, forward: np.ndarray | None = None) -> np.ndarray:
    """Heading, in the parent x-y plane, of the body's forward axis under rotations ``r``.

    Args:
        r: (..., 3, 3) rotations body -> parent.
        forward: the body's forward axis (default +x, ROS REP-103). For a camera frame with z
            forward pass ``[0, 0, 1]``.
    """
    f = np.array([1.0, 0.0, 0.0]) if forward is None else np.asarray(forward, dtype=np.float64)
    d = np.asarray(r) @ f
    return np.arctan2(d[..., 1], d[..., 0])


def _pose_axes(
    px: npt.ArrayLike, x0: npt.ArrayLike, y0: npt.ArrayLike, yaw0: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses as float64, each array given trailing axes to broadcast against points ``px``."""

    def axes(v: npt.ArrayLike) -> np.ndarray:
        a = np.asarray(v, np.float64)
        return a[(slice(None),) + (None,) * (np.ndim(px) - a.ndim)] if a.ndim else a

    return axes(x0), axes(y0), axes(yaw0)


def to_ego(
    px: npt.ArrayLike, py: npt.ArrayLike, x0: npt.ArrayLike, y0: npt.ArrayLike,
    yaw0: npt.ArrayLike,
) -> tuple[np.ndarray, np.ndarray]:
    """World points into the ego frame (REP-103: x forward, y left) of poses ``(x0, y0, yaw0)``.

    ``px, py`` have shape ``(W, ...)`` and the pose arrays shape ``(W,)`` (or scalars, or the
    points' own shape). A vector (no translation) is rotated with ``x0 = y0 = 0``.
    """
    x0, y0, yaw0 = _pose_axes(px, x0, y0, yaw0)
    dx, dy = np.asarray(px, np.float64) - x0, np.asarray(py, np.float64) - y0
    c, s = np.cos(yaw0), np.sin(yaw0)
    return c * dx + s * dy, -s * dx + c * dy


def to_world(
    px: npt.ArrayLike, py: npt.ArrayLike, x0: npt.ArrayLike, y0: npt.ArrayLike,
    yaw0: npt.ArrayLike,
) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points of poses ``(x0, y0, yaw0)`` into the world frame: :func:`to_ego`
    undone (shapes as there)."""
    x0, y0, yaw0 = _pose_axes(px, x0, y0, yaw0)
    px, py = np.asarray(px, np.float64), np.asarray(py, np.float64)
    c, s = np.cos(yaw0), np.sin(yaw0)
    return x0 + c * px - s * py, y0 + s * px + c * py
