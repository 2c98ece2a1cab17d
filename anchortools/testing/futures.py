"""Synthetic ego futures with realistic kinematics, for tests and benchmarks (never for training).

A unicycle model (speed ``v(t)``, curvature ``kappa(t)``) integrated in fine sub-steps, in the
ego frame at t0 (x forward, y left, heading 0), t0 excluded. The mix covers the maneuvers the
codebook should find: constant-speed cruising (with slight road curvature), accelerating,
braking, stopping and standing still, left/right turns of 8–60 m radius, and lane changes of
about one lane width (3–3.7 m) left or right; plus Gaussian waypoint noise.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MANEUVERS", "ego_futures"]

#: Maneuver mix (name, share) used by :func:`ego_futures`.
MANEUVERS: tuple[tuple[str, float], ...] = (
    ("cruise", 0.34),
    ("accelerate", 0.10),
    ("brake", 0.14),
    ("stop", 0.08),
    ("turn_left", 0.10),
    ("turn_right", 0.10),
    ("lane_change_left", 0.07),
    ("lane_change_right", 0.07),
)


def ego_futures(
    n: int,
    steps: int = 10,
    dt: float = 0.25,
    seed: int = 0,
    noise: float = 0.03,
    return_kind: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """``(n, steps, 2)`` float32 ego futures (and, with ``return_kind``, the maneuver index).

    Args:
        n: number of trajectories.
        steps: waypoints per trajectory, at ``dt`` seconds after t0 (t0 excluded).
        dt: seconds between waypoints.
        seed: random seed (same seed, same array).
        noise: standard deviation of the per-waypoint Gaussian noise in metres.
        return_kind: also return ``(n,) int8`` indices into :data:`MANEUVERS`.
    """
    rng = np.random.default_rng(seed)
    shares = np.array([s for _, s in MANEUVERS])
    kind = rng.choice(len(MANEUVERS), size=n, p=shares / shares.sum()).astype(np.int8)
    names = [m for m, _ in MANEUVERS]
    is_ = {m: kind == i for i, m in enumerate(names)}

    v0 = rng.uniform(2.0, 20.0, n)
    acc = rng.normal(0.0, 0.25, n)
    acc[is_["accelerate"]] = rng.uniform(0.8, 2.5, is_["accelerate"].sum())
    acc[is_["brake"]] = rng.uniform(-4.0, -1.0, is_["brake"].sum())
    st = is_["stop"]
    v0[st] = rng.uniform(0.0, 6.0, st.sum())
    acc[st] = rng.uniform(-5.0, -2.5, st.sum())
    still = st & (rng.random(n) < 0.4)
    v0[still] = 0.0
    acc[still] = 0.0

    kappa = rng.normal(0.0, 0.002, n)  # slight road curvature
    for name, sign in (("turn_left", 1.0), ("turn_right", -1.0)):
        m = is_[name]
        radius = rng.uniform(8.0, 60.0, m.sum())
        kappa[m] = sign / radius
        v0[m] = np.minimum(v0[m], np.sqrt(3.0 * radius))  # lateral acceleration <= 3 m/s^2
    lc_off = np.zeros(n)
    for name, sign in (("lane_change_left", 1.0), ("lane_change_right", -1.0)):
        m = is_[name]
        lc_off[m] = sign * rng.uniform(3.0, 3.7, m.sum())
        v0[m] = rng.uniform(8.0, 20.0, m.sum())
    lc_dur = rng.uniform(2.0, 4.0, n)
    horizon = steps * dt
    lc_dur = np.minimum(lc_dur, np.maximum(horizon, 1.0))

    sub = 8
    h = dt / sub
    x = np.zeros(n)
    y = np.zeros(n)
    yaw = np.zeros(n)
    out = np.empty((n, steps, 2))
    t = 0.0
    for s in range(steps):
        for _ in range(sub):
            tm = t + 0.5 * h
            v = np.maximum(v0 + acc * tm, 0.0)
            yaw_mid = yaw + 0.5 * h * v * kappa
            x += h * v * np.cos(yaw_mid)
            y += h * v * np.sin(yaw_mid)
            yaw += h * v * kappa
            t += h
        # lane change: a smooth lateral offset (zero slope at t0) added in the ego frame
        u = np.clip(t / lc_dur, 0.0, 1.0)
        lat = lc_off * (u * u * (3.0 - 2.0 * u))
        out[:, s, 0] = x - lat * np.sin(yaw)
        out[:, s, 1] = y + lat * np.cos(yaw)
    out += rng.normal(0.0, noise, out.shape) * (v0 > 0)[:, None, None]
    traj = out.astype(np.float32)
    return (traj, kind) if return_kind else traj


def write_sample_store(
    folder, traj: np.ndarray, dt: float = 0.25, n_logs: int = 3, history_steps: int = 4,
    path_points: int = 20, preset: str = "synthetic", splits: dict[str, str] | None = None,
):
    """Write ``traj`` (N, T, 2) as a sample store (manifest + ``samples/log_id=ID/part-0``).

    Only ``future`` carries data; the other columns are zeros of the right shape. Sample ``i``
    belongs to log ``log{i % n_logs:03d}``. ``splits`` maps log ids to ``train`` / ``val`` /
    ``test`` (the manifest's ``split``, as ``normalize`` writes it); default every log train.
    For tests and benchmarks of the anchor stages.
    """
    from pathlib import Path

    import pyarrow as pa

    from anchortools.schema import point_array, samples_schema, xy_array
    from anchortools.store import write_manifest, write_partition

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n, t = traj.shape[:2]
    schema = samples_schema(history_steps, t, path_points)
    logs = np.arange(n) % n_logs
    ids = [f"log{li:03d}" for li in range(n_logs)]
    splits = dict(splits) if splits is not None else dict.fromkeys(ids, "train")

    for li in range(n_logs):
        idx = np.flatnonzero(logs == li)
        m = len(idx)
        log_id = f"log{li:03d}"
        table = pa.table(
            {
                "sample_id": pa.array([f"{log_id}-{i:07d}" for i in idx], pa.string()),
                "log_id": pa.array([log_id] * m, pa.string()),
                "segment": pa.array(np.zeros(m, np.int32)),
                "t0_ns": pa.array((idx * 10**8).astype(np.int64)),
                "history": xy_array(np.zeros((m, history_steps, 2), np.float32)),
                "future": xy_array(np.asarray(traj[idx], np.float32)),
                "path": xy_array(np.zeros((m, path_points, 2), np.float32)),
                "speed": pa.array(np.zeros(m, np.float32)),
                "accel": pa.array(np.zeros(m, np.float32)),
                "yaw_rate": pa.array(np.zeros(m, np.float32)),
                "target_point": point_array(np.zeros((m, 2), np.float32)),
                "target_point_next": point_array(np.zeros((m, 2), np.float32)),
                "command": pa.array(np.full(m, 4, np.int8)),
                "nav_source": pa.array(["driven"] * m, pa.string()),
                "split": pa.array([splits[log_id]] * m, pa.string()),
            },
            schema=schema,
        )
        write_partition(folder, "samples", log_id, table)
    spec = {"steps": t, "dt": dt, "history_steps": history_steps, "path_points": path_points,
            "preset": preset}
    names = ("train", "val", "test")
    n_by = {s_: sum(1 for v in splits.values() if v == s_) for s_ in names}
    split = {"by": "log", "seed": 0, "logs": splits, "counts": n_by,
             "fractions": {s_: n_by[s_] / max(len(splits), 1) for s_ in names}}
    write_manifest(folder, "samples", spec=spec, counts={"samples": n, "logs": n_logs},
                   split=split)
    return folder
