"""Rigid-body helpers against independent constructions."""

from __future__ import annotations

import numpy as np

from anchortools.geometry import quat_to_rotmat, quat_to_yaw, rotmat_to_yaw, wrap_angle


def _quat(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> tuple[np.ndarray, ...]:
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def test_yaw_of_zyx_quaternions_any_scale() -> None:
    rng = np.random.default_rng(0)
    yaw = rng.uniform(-np.pi, np.pi, 1000)
    pitch, roll = rng.uniform(-1.2, 1.2, (2, 1000))
    qx, qy, qz, qw = _quat(yaw, pitch, roll)
    np.testing.assert_allclose(wrap_angle(quat_to_yaw(qx, qy, qz, qw) - yaw), 0, atol=1e-12)
    s = rng.uniform(0.5, 2.0, 1000)  # unnormalised quaternions give the same yaw
    np.testing.assert_allclose(
        wrap_angle(quat_to_yaw(qx * s, qy * s, qz * s, qw * s) - yaw), 0, atol=1e-12
    )
    r = quat_to_rotmat(qx, qy, qz, qw)
    np.testing.assert_allclose(
        r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
    )
    np.testing.assert_allclose(wrap_angle(rotmat_to_yaw(r) - yaw), 0, atol=1e-12)


def test_camera_forward_axis() -> None:
    # a camera (z forward) looking along world +y has yaw pi/2
    r = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: cam x, y, z in world
    assert np.isclose(rotmat_to_yaw(r, forward=np.array([0.0, 0, 1])), np.pi / 2)
