"""Pose files that are not tables: KITTI odometry pose text and comma2k19 segment folders."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d as pm

from anchortools.errors import InputError, squash
from anchortools.geometry import quat_to_rotmat, rotmat_to_yaw, wrap_angle
from anchortools.ingest.base import IngestOptions, PoseArrays, RawLog, seconds_to_ns
from anchortools.store import safe_id

__all__ = ["KITTI_CAM_TO_GROUND", "kitti_times_file", "read_comma2k19", "read_kitti"]

#: Rotation from KITTI camera axes (x right, y down, z forward) to a REP-103 ground frame
#: (x forward, y left, z up): ground x = cam z, ground y = -cam x, ground z = -cam y.
KITTI_CAM_TO_GROUND = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def kitti_times_file(path: Path) -> Path | None:
    """The times file of a KITTI pose file: ``<stem>_times.txt``, else ``times.txt`` beside it."""
    for cand in (path.with_name(f"{path.stem}_times.txt"), path.with_name("times.txt")):
        if cand.is_file():
            return cand
    return None


def _load_text(path: Path, what: str) -> np.ndarray:
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except (OSError, ValueError) as err:
        msg = squash(err)[:200]
        raise InputError(path, f"not a {what} ({msg})") from None


def read_kitti(path: Path, options: IngestOptions) -> Iterator[RawLog]:
    """KITTI odometry poses (12 floats a line: 3x4 row-major ``[R|t]``, camera 0 of frame i in
    camera 0 of frame 0) with times from ``<stem>_times.txt`` / ``times.txt`` (seconds), or a
    ``mapping["times"]`` path, or ``mapping["rate_hz"]`` when there is no times file.

    Poses are turned into a ground frame, REP-103 (``x`` = camera forward, ``y`` = camera left,
    ``z`` = up), world frame ``kitti_ground``; yaw is the heading of the camera's forward axis
    in that frame. KITTI has no speed (NaN).

    Raises:
        InputError: lines that are not 12 numbers, no times file and no rate, or a times file
            whose length differs from the pose count.
    """
    path = Path(path)
    mapping = dict(options.mapping or {})
    a = _load_text(path, "KITTI pose file (12 numbers per line)")
    if a.size == 0:
        raise InputError(path, "no poses: the KITTI pose file is empty")
    if a.shape[1] != 12:
        raise InputError(path, f"KITTI pose lines have {a.shape[1]} numbers, expected 12")
    n = len(a)
    warnings: list[str] = []
    times_path = Path(mapping["times"]) if "times" in mapping else kitti_times_file(path)
    if times_path is not None:
        if not times_path.is_file():
            raise InputError(times_path, "KITTI times file not found")
        ts = _load_text(times_path, "KITTI times file (one number per line)")
        if ts.shape[1] != 1 or len(ts) != n:
            raise InputError(
                times_path, f"has {ts.size} times for {n} poses in {path.name} (expected one each)"
            )
        t_ns = seconds_to_ns(ts[:, 0], times_path, "times")
        time_base = f"times file {times_path.name} (seconds)"
    elif "rate_hz" in mapping:
        try:
            rate = float(mapping["rate_hz"])
        except ValueError:
            raise InputError(path, f"rate_hz {mapping['rate_hz']!r} is not a number") from None
        if not np.isfinite(rate) or rate <= 0:
            raise InputError(path, f"rate_hz must be positive, got {rate}")
        t_ns = np.rint(np.arange(n) * (1e9 / rate)).astype(np.int64)
        time_base = f"constant rate {rate:g} Hz (no times file)"
        warnings.append(f"no times file: poses timed at a constant {rate:g} Hz")
    else:
        raise InputError(
            path,
            f"no times file ({path.stem}_times.txt or times.txt beside it); "
            "give one (mapping times=PATH) or a rate (mapping rate_hz=10)",
        )
    m = a.reshape(n, 3, 4)
    c = KITTI_CAM_TO_GROUND
    pos = m[:, :, 3] @ c.T
    rot = c @ m[:, :, :3]  # camera axes expressed in the ground frame
    yaw = rotmat_to_yaw(rot, forward=np.array([0.0, 0.0, 1.0]))
    poses = PoseArrays(t_ns, pos[:, 0], pos[:, 1], pos[:, 2], yaw, np.full(n, np.nan))
    info: dict[str, Any] = {
        "pose_source": {
            "file": path.name,
            "preset": "kitti",
            "frame": "camera 0 at the first pose, turned to x forward, y left, z up",
            "child_frame": "camera 0",
            "times": time_base,
        },
        "clock": "table",
        "candidates": [],
        "world_frame": "kitti_ground",
    }
    yield RawLog(safe_id(path.stem), path, "kitti", poses, info=info, warnings=warnings)


def _npy(path: Path, shape_tail: tuple[int, ...]) -> np.ndarray:
    if not path.is_file():
        raise InputError(path, "comma2k19 segment file missing")
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise InputError(
            path, f"not a NumPy array file ({' '.join(str(err).split())[:200]})"
        ) from None
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {s}" for s in shape_tail) + ")"
        raise InputError(path, f"array has shape {arr.shape}, expected {want}")
    return arr


def _angle_stats_deg(a: np.ndarray) -> dict[str, float]:
    d = np.degrees(np.abs(wrap_angle(a)))
    return {
        "median": float(np.median(d)),
        "p95": float(np.percentile(d, 95)),
        "max": float(d.max()),
    }


def read_comma2k19(path: Path, options: IngestOptions) -> Iterator[RawLog]:
    """A comma2k19 segment folder (``global_pose/frame_*`` .npy files without extension).

    Positions (ECEF) go to a local ENU plane at the first fix (pymap3d); the quaternion
    ``[w, x, y, z]`` is the device frame ``[forward, right, down]`` in ECEF, i.e. its rotation
    matrix maps device axes to ECEF (checked: the forward axis follows the velocity to about a
    degree on the example drive, the right axis points 90 degrees clockwise of it and the down
    axis points down). Yaw = heading of the forward axis in ENU; speed = ``|frame_velocities|``;
    time = ``frame_times`` (boot-relative seconds) in ns. ``info`` reports the heading's agreement
    with the velocity direction and, where ``processed_log/CAN/speed`` exists, CAN speed vs
    ``|v|``. Log id: ``<route>_<segment>``.

    Raises:
        InputError: a missing or malformed array, arrays of different lengths, or no finite fix.
    """
    path = Path(path)
    gp = path / "global_pose"
    t = _npy(gp / "frame_times", ())
    p = _npy(gp / "frame_positions", (3,))
    q = _npy(gp / "frame_orientations", (4,))
    v = _npy(gp / "frame_velocities", (3,))
    n = len(t)
    if n == 0:
        raise InputError(gp / "frame_times", "no poses: the segment has no frames")
    for name, arr in (("frame_positions", p), ("frame_orientations", q), ("frame_velocities", v)):
        if len(arr) != n:
            raise InputError(gp / name, f"has {len(arr)} rows, frame_times has {n}")
    good = np.flatnonzero(np.isfinite(p).all(axis=1) & (np.linalg.norm(p, axis=1) > 1e6))
    if len(good) == 0:
        raise InputError(gp / "frame_positions", "no valid ECEF fix (all NaN or near the origin)")
    lat0, lon0, alt0 = (float(c) for c in pm.ecef2geodetic(*p[good[0]]))
    e, nn, u = pm.ecef2enu(p[:, 0], p[:, 1], p[:, 2], lat0, lon0, alt0)
    r = quat_to_rotmat(q[:, 1], q[:, 2], q[:, 3], q[:, 0])  # device -> ECEF
    fwd = r[:, :, 0]
    fe, fn, _ = pm.ecef2enuv(fwd[:, 0], fwd[:, 1], fwd[:, 2], lat0, lon0)
    yaw = np.arctan2(fn, fe)
    ve, vn, _ = pm.ecef2enuv(v[:, 0], v[:, 1], v[:, 2], lat0, lon0)
    speed = np.linalg.norm(v, axis=1)
    t_ns = seconds_to_ns(t, gp / "frame_times", "frame_times")
    warnings: list[str] = []
    info: dict[str, Any] = {
        "pose_source": {
            "folder": path.name,
            "preset": "comma2k19",
            "files": "global_pose/frame_{times,positions,orientations,velocities}",
            "frame": "ECEF -> local ENU",
            "child_frame": "device (forward, right, down)",
        },
        "clock": "table",
        "time_base": "frame_times (boot-relative seconds)",
        "candidates": [],
        "world_frame": f"enu@{lat0:.7f},{lon0:.7f},{alt0:.2f}",
        "origin": {"lat": lat0, "lon": lon0, "alt": alt0},
    }
    moving = speed > 1.0
    if moving.any():
        stats = _angle_stats_deg(yaw[moving] - np.arctan2(vn[moving], ve[moving]))
        info["heading_vs_velocity_deg"] = stats
        if stats["median"] > 5.0:
            warnings.append(
                f"heading differs from the velocity direction by {stats['median']:.1f} deg "
                "(median): check the orientation convention"
            )
    can = path / "processed_log" / "CAN" / "speed"
    if (can / "t").is_file() and (can / "value").is_file():
        info["can_speed"] = _can_agreement(can, t, speed)
    route = path.parent.name
    log_id = safe_id(f"{route}_{path.name}" if route else path.name)
    poses = PoseArrays(t_ns, e, nn, u, yaw, speed)
    yield RawLog(log_id, path, "comma2k19", poses, info=info, warnings=warnings)


def _can_agreement(can: Path, t: np.ndarray, speed: np.ndarray) -> dict[str, Any]:
    """CAN wheel speed interpolated at the pose times vs ``|velocity|``."""
    try:
        ct = np.asarray(np.load(can / "t", allow_pickle=False), dtype=np.float64).ravel()
        cv = np.asarray(np.load(can / "value", allow_pickle=False), dtype=np.float64)
        cv = cv.reshape(len(ct), -1)[:, 0]
    except (OSError, ValueError) as err:
        return {"error": squash(err)[:200]}
    inside = (t >= ct.min()) & (t <= ct.max()) & np.isfinite(speed)
    if not inside.any():
        return {"samples": len(ct), "overlap": 0}
    diff = np.interp(t[inside], ct, cv) - speed[inside]
    return {
        "samples": len(ct),
        "overlap": int(inside.sum()),
        "mean_diff_mps": float(diff.mean()),
        "max_abs_diff_mps": float(np.abs(diff).max()),
        "rms_diff_mps": float(np.sqrt(np.mean(diff**2))),
    }
