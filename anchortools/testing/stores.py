"""Synthetic stores for tests and benchmarks: a straight road per log, traffic and frames.

Each log has its own world frame (random origin and road heading). The ego drives along the
road centre with a piecewise speed profile (cruise, brake to a stop, wait, accelerate); a lead
car drives ahead in the ego lane, a car in the left lane, a pedestrian stands on the kerb. The
sample store, codebook and log store follow the contracts in DESIGN.md exactly, so the dataset
stage can be tested against closed-form ground truth (ego-frame positions along a straight road
are ``(s(t) - s(t0), 0)``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from anchortools.schema import (
    AGENTS_SCHEMA,
    FORMAT_VERSION,
    FRAMES_SCHEMA,
    POSES_SCHEMA,
    point_array,
    samples_schema,
    xy_array,
)
from anchortools.store import file_sha256, write_manifest, write_partition

__all__ = ["write_synthetic_codebook", "write_synthetic_stores"]


def _speed_profile(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Cruise, brake to a stop, wait, accelerate back (m/s), smooth enough for the samples."""
    v_cruise = rng.uniform(6.0, 16.0)
    t_brake = rng.uniform(4.0, 8.0)
    dur = v_cruise / 3.0
    t_wait = t_brake + dur + rng.uniform(2.0, 4.0)
    v = np.full_like(t, v_cruise)
    v = np.where(t > t_brake, np.maximum(v_cruise - 3.0 * (t - t_brake), 0.0), v)
    v = np.where(t > t_wait, np.minimum(2.0 * (t - t_wait), v_cruise), v)
    return v


def write_synthetic_stores(
    root: str | Path,
    n_logs: int = 4,
    duration_s: float = 20.0,
    steps: int = 10,
    dt: float = 0.25,
    history_steps: int = 4,
    path_points: int = 20,
    sample_every: int = 2,
    seed: int = 0,
    with_agents: bool = True,
) -> dict[str, Any]:
    """Write ``root/logs`` (log store) and ``root/samples`` (sample store).

    Returns a dict with the two paths and, per log, the world pose parameters and the ego's
    arc-length function (for tests).
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    logs_dir, samples_dir = root / "logs", root / "samples"
    rate = 20.0
    truth: dict[str, Any] = {"logs": logs_dir, "samples": samples_dir, "per_log": {}}
    sschema = samples_schema(history_steps, steps, path_points)
    from anchortools.normalize.split import assign_log_splits, split_counts

    splits, _ = assign_log_splits([f"log{li:03d}" for li in range(n_logs)])
    n_samples = 0
    for li in range(n_logs):
        log = f"log{li:03d}"
        ox, oy, th = rng.uniform(-500, 500), rng.uniform(-500, 500), rng.uniform(-np.pi, np.pi)
        t = np.arange(0.0, duration_s, 1.0 / rate)
        v = _speed_profile(t, rng)
        # arc length: trapezoid integral of v on a fine grid
        s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) / rate)])
        t_ns = (t * 1e9).astype(np.int64) + 1_000_000_000 * (li + 1)
        c, sn = np.cos(th), np.sin(th)
        ex, ey = ox + s * c, oy + s * sn
        write_partition(
            logs_dir,
            "poses",
            log,
            pa.Table.from_pydict(
                {
                    "log_id": [log] * len(t),
                    "segment": np.zeros(len(t), np.int32),
                    "t_ns": t_ns,
                    "x": ex,
                    "y": ey,
                    "z": np.zeros(len(t)),
                    "yaw": np.full(len(t), th),
                    "speed": v.astype(np.float32),
                },
                schema=POSES_SCHEMA,
            ),
        )
        lead_gap0 = rng.uniform(15.0, 25.0)
        lead_v = rng.uniform(4.0, 10.0)
        left_v = rng.uniform(8.0, 14.0)
        left_s0 = rng.uniform(-5.0, 20.0)
        if with_agents:
            rows: dict[str, list[Any]] = {k: [] for k in AGENTS_SCHEMA.names}
            specs = (  # id, category, arc length over time, lateral offset, speed, size
                ("lead", "vehicle", lead_gap0 + lead_v * t, 0.0, lead_v, 4.5, 1.9),
                ("left", "car", left_s0 + left_v * t, 3.5, left_v, 4.6, 1.9),
                (
                    "walker",
                    "pedestrian",
                    np.full(len(t), s[len(s) // 3] + 5.0),
                    -6.0,
                    0.0,
                    0.6,
                    0.6,
                ),
            )
            for aid, cat, s_a, d_a, va, length, width in specs:
                rows["log_id"] += [log] * len(t)
                rows["t_ns"] += t_ns.tolist()
                rows["agent_id"] += [aid] * len(t)
                rows["category"] += [cat] * len(t)
                rows["x"] += (ox + s_a * c - d_a * sn).tolist()
                rows["y"] += (oy + s_a * sn + d_a * c).tolist()
                rows["yaw"] += [th] * len(t)
                rows["length"] += [length] * len(t)
                rows["width"] += [width] * len(t)
                rows["vx"] += [va * c] * len(t)
                rows["vy"] += [va * sn] * len(t)
            write_partition(
                logs_dir, "agents", log, pa.Table.from_pydict(rows, schema=AGENTS_SCHEMA)
            )
            write_partition(
                logs_dir,
                "frames",
                log,
                pa.Table.from_pydict(
                    {
                        "log_id": [log] * len(t),
                        "t_ns": t_ns + 3_000_000,
                        "sensor": ["/camera/front"] * len(t),
                        "source": [f"/data/{log}.mcap"] * len(t),
                        "format": ["jpeg"] * len(t),
                        "offset": t_ns,
                    },
                    schema=FRAMES_SCHEMA,
                ),
            )
        # samples: ego frame along a straight road is (s(t) - s(t0), 0)
        step_n = round(dt * rate)
        if abs(step_n - dt * rate) > 1e-9:
            raise ValueError(f"dt={dt} is not a multiple of the {1 / rate} s pose step")
        first = history_steps * step_n
        last = len(t) - 1 - steps * step_n
        idx = np.arange(first, last + 1, sample_every)
        fut_i = idx[:, None] + step_n * np.arange(1, steps + 1)[None, :]
        his_i = idx[:, None] - step_n * np.arange(history_steps, 0, -1)[None, :]
        fx = s[fut_i] - s[idx, None]
        hx = s[his_i] - s[idx, None]
        fut = np.stack([fx, np.zeros_like(fx)], -1)
        his = np.stack([hx, np.zeros_like(hx)], -1)
        px = np.arange(1, path_points + 1, dtype=np.float64)
        path = np.tile(np.stack([px, np.zeros_like(px)], -1)[None], (len(idx), 1, 1))
        acc = np.gradient(v, 1.0 / rate)[idx]
        table = pa.Table.from_pydict(
            {
                "sample_id": [f"{log}_{i:05d}" for i in idx],
                "log_id": [log] * len(idx),
                "segment": np.zeros(len(idx), np.int32),
                "t0_ns": t_ns[idx],
                "history": xy_array(his),
                "future": xy_array(fut),
                "path": xy_array(path),
                "speed": v[idx].astype(np.float32),
                "accel": acc.astype(np.float32),
                "yaw_rate": np.zeros(len(idx), np.float32),
                "target_point": point_array(np.tile([[20.0, 0.0]], (len(idx), 1))),
                "target_point_next": point_array(np.tile([[45.0, 0.0]], (len(idx), 1))),
                "command": np.full(len(idx), 4, np.int8),
                "nav_source": ["driven"] * len(idx),
                "split": [splits[log]] * len(idx),
            },
            schema=sschema,
        )
        write_partition(samples_dir, "samples", log, table)
        n_samples += len(idx)
        truth["per_log"][log] = {
            "origin": (ox, oy),
            "heading": th,
            "t": t,
            "t_ns": t_ns,
            "s": s,
            "v": v,
            "lead": (lead_gap0, lead_v),
            "left": (left_s0, left_v),
            "walker_s": float(s[len(s) // 3] + 5.0),
        }
    write_manifest(logs_dir, "log_store", counts={"logs": n_logs})
    spec = {
        "steps": steps,
        "dt": dt,
        "history_steps": history_steps,
        "path_points": path_points,
        "preset": "synthetic",
    }
    split = {"by": "log", "seed": 0, "fractions": {"train": 0.8, "val": 0.1, "test": 0.1},
             "logs": splits, "counts": split_counts(splits)}
    write_manifest(samples_dir, "samples", spec=spec, counts={"samples": n_samples}, split=split)
    truth["spec"] = spec
    return truth


def write_synthetic_codebook(
    folder: str | Path, steps: int = 10, dt: float = 0.25, k: int = 48
) -> np.ndarray:
    """A codebook of constant-acceleration, constant-curvature anchors (``k`` of them)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    t = (np.arange(steps) + 1) * dt
    n_v = max(1, k // 6)
    speeds = np.linspace(0.0, 20.0, n_v)
    accels = (-3.0, 0.0, 2.0)
    curvs = (0.0, 0.03)
    anchors = []
    for v0 in speeds:
        for a in accels:
            for kc in curvs:
                sarc = np.maximum(v0 * t + 0.5 * a * t * t, 0.0)
                sarc = np.maximum.accumulate(sarc)
                ang = kc * sarc
                x = np.where(kc > 0, np.sin(ang) / max(kc, 1e-9), sarc)
                y = np.where(kc > 0, (1 - np.cos(ang)) / max(kc, 1e-9), 0.0)
                anchors.append(np.stack([x, y], -1))
    arr = np.asarray(anchors[:k], np.float32)
    np.save(folder / "anchors.npy", arr)
    spec = {"steps": steps, "dt": dt}
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": "codebook",
        "spec": spec,
        "frame": "rep103",
        "units": "m",
        "K": len(arr),
        "labels": ["synthetic"] * len(arr),
        "anchors_sha256": file_sha256(folder / "anchors.npy"),
    }
    (folder / "codebook.json").write_text(json.dumps(meta, indent=2))
    write_manifest(folder, "codebook", spec=spec, K=len(arr))
    return arr
