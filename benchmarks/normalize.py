"""Benchmark: ``normalize_log`` (vectorised nav step) vs the per-window reference nav step.

Both run in one process on the same poses: a synthetic 1-hour 10 Hz drive (speed ramps and
stops, 90-degree junction turns of 10-60 m radius, lane changes, gentle curves, 1 cm noise) and
KITTI 00 read through ``anchortools.ingest`` (4541 poses, 7.7 min). The reference is
``normalize_log_with(..., segment_nav_reference)``: the same pipeline with the nav step run one
window at a time (the implementation before the vectorisation). Each contender is warmed up
once and timed as the best of ``--repeat`` runs; the outputs are checked equal (counts, ids,
commands exactly; float32 columns to one float32 ulp; float64 nav outputs to 1e-6 m).

The same comparison runs with a route (a ``routes`` table: the driven path decimated to 5 m
and shifted 1.5 m to its left, as a lane beside the one driven): ``normalize_log(...,
routes=)`` against ``route_fn=route_nav_batch_reference`` (``route_nav`` one window at a time).

Run: ``.venv/bin/python benchmarks/normalize.py [--hours 1.0] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from anchortools import store
from anchortools.geometry import wrap_angle
from anchortools.ingest.pipeline import ingest
from anchortools.normalize import TrajectorySpec
from anchortools.normalize.nav import segment_nav, segment_nav_reference
from anchortools.normalize.pipeline import normalize_log, normalize_log_with
from anchortools.normalize.route_nav import route_nav_batch_reference
from anchortools.schema import POSES_SCHEMA, ROUTES_SCHEMA

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def synthetic_log(hours: float, seed: int = 0, hz: float = 10.0) -> pa.Table:
    """A seeded drive of ``hours`` at ``hz`` as a one-log poses table."""
    rng = np.random.default_rng(seed)
    n = int(hours * 3600 * hz) + 1
    t = np.arange(n) / hz
    v, cur, i = np.empty(n), 10.0, 0
    while i < n:
        k = int(rng.uniform(10, 60) * hz)
        tgt = 0.0 if rng.random() < 0.1 else rng.uniform(3, 18)
        v[i : i + k] = np.linspace(cur, tgt, k)[: n - i]
        cur, i = tgt, i + k
    s = np.concatenate([[0.0], np.cumsum(v[:-1] / hz)])
    grid = np.arange(0, s[-1] + 100, 0.1)
    kappa, lat, pos = np.zeros(len(grid)), np.zeros(len(grid)), 50.0
    while pos < grid[-1]:
        kind = rng.integers(3)
        if kind == 0:
            rad, ang = rng.uniform(10, 60), math.pi / 2 * rng.choice([-1, 1])
            ln = rad * abs(ang)
            kappa[(grid >= pos) & (grid < pos + ln)] = ang / ln
        elif kind == 1:
            ln, width = rng.uniform(25, 50), 3.5 * rng.choice([-1, 1])
            lat += width * (1 - np.cos(math.pi * np.clip((grid - pos) / ln, 0, 1))) / 2
        else:
            ln = rng.uniform(30, 120)
            kappa[(grid >= pos) & (grid < pos + ln)] = rng.choice([-1, 1]) / rng.uniform(150, 600)
        pos += ln + rng.uniform(20, 150)
    th = np.concatenate([[0.0], np.cumsum(kappa[:-1] * 0.1)])
    cx = np.concatenate([[0.0], np.cumsum(np.cos(th[:-1]) * 0.1)])
    cy = np.concatenate([[0.0], np.cumsum(np.sin(th[:-1]) * 0.1)])
    x = np.interp(s, grid, cx - np.sin(th) * lat) + rng.normal(0, 0.01, n)
    y = np.interp(s, grid, cy + np.cos(th) * lat) + rng.normal(0, 0.01, n)
    return pa.table(
        {
            "log_id": ["synthetic"] * n,
            "segment": np.zeros(n, np.int32),
            "t_ns": np.round(t * 1e9).astype(np.int64),
            "x": x,
            "y": y,
            "z": np.zeros(n),
            "yaw": wrap_angle(np.interp(s, grid, th)),
            "speed": pa.nulls(n, pa.float32()),
        },
        schema=POSES_SCHEMA,
    )


def kitti_log(tmp: Path) -> pa.Table:
    """KITTI 00 through ``ingest`` (copied into ``tmp``; the shared data stays read-only)."""
    src = tmp / "kitti"
    src.mkdir()
    for name in ("KITTI_00_gt.txt", "KITTI_00_gt_times.txt"):
        (src / name).write_bytes((SHARED / "evo" / name).read_bytes())
    ingest([src / "KITTI_00_gt.txt"], tmp / "logs", progress=False)
    poses = store.read_table(tmp / "logs", "poses")
    return poses.sort_by([("segment", "ascending"), ("t_ns", "ascending")])


def best_of(fn: Callable[[], Any], repeat: int) -> tuple[float, object]:
    fn()  # warm-up (imports, caches)
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def check_equal(tab: pa.Table, spec: TrajectorySpec) -> tuple[float, float]:
    """Assert fast == reference; returns the largest float64 nav and table differences."""
    worst = [0.0]

    def both(route, t0, x0, y0, yaw0, sp):
        fast = segment_nav(route, t0, x0, y0, yaw0, sp)
        ref = segment_nav_reference(route, t0, x0, y0, yaw0, sp)
        for k in ("path", "path_length", "target_point", "target_point_next"):
            d = float(np.abs(getattr(fast, k) - getattr(ref, k)).max(initial=0.0))
            assert d <= 1e-6, (k, d)
            worst[0] = max(worst[0], d)
        for k in ("path_padded", "target_point_short", "target_point_next_short", "command"):
            assert np.array_equal(getattr(fast, k), getattr(ref, k)), k
        assert np.array_equal(fast.command_short, ref.command_short)
        return fast

    out, c = normalize_log(tab, spec)
    mixed, c_mixed = normalize_log_with(tab, spec, both)
    ref, c_ref = normalize_log_with(tab, spec, segment_nav_reference)
    assert c == c_mixed == c_ref, "counts differ"
    assert out.equals(mixed)
    for col in ("sample_id", "segment", "t0_ns", "command"):
        assert out.column(col).to_pylist() == ref.column(col).to_pylist(), col
    table_diff = 0.0
    for col in ("history", "future", "path", "speed", "target_point", "target_point_next"):
        a = np.asarray(out.column(col).to_pylist(), np.float64)
        b = np.asarray(ref.column(col).to_pylist(), np.float64)
        np.testing.assert_allclose(a, b, rtol=2.4e-7, atol=1e-6, err_msg=col)
        table_diff = max(table_diff, float(np.abs(a - b).max(initial=0.0)))
    return worst[0], table_diff


def run(name: str, tab: pa.Table, spec: TrajectorySpec, repeat: int) -> None:
    t_fast, (_, c) = best_of(lambda: normalize_log(tab, spec), repeat)
    t_ref, _ = best_of(lambda: normalize_log_with(tab, spec, segment_nav_reference), repeat)
    nav_diff, table_diff = check_equal(tab, spec)
    w, s = c["windows"], c["samples"]
    print(
        f"{name}: {tab.num_rows:,} poses, {w:,} windows, {s:,} samples, commands "
        f"{ {k: v for k, v in c['commands'].items() if v} }"
    )
    print(f"  ours (vectorised nav)  {t_fast:8.4f} s  {w / t_fast:10,.0f} windows/s")
    print(f"  per-window reference   {t_ref:8.4f} s  {w / t_ref:10,.0f} windows/s")
    print(
        f"  speed-up {t_ref / t_fast:.1f}x; identical: counts, ids, commands; max |diff| "
        f"float64 nav {nav_diff:.1e} m, float32 columns {table_diff:.1e}"
    )


def side_route(tab: pa.Table, offset: float = 1.5, spacing: float = 5.0) -> pa.Table:
    """A route beside the driven path: its poses every ``spacing`` m, ``offset`` m to the left."""
    x, y, yaw = (tab.column(c).to_numpy() for c in ("x", "y", "yaw"))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    keep = np.searchsorted(s, np.arange(0.0, s[-1], spacing))
    rx, ry = x[keep] - offset * np.sin(yaw[keep]), y[keep] + offset * np.cos(yaw[keep])
    n = len(keep)
    lid = tab.column("log_id")[0].as_py()
    t0 = int(tab.column("t_ns").to_numpy()[0])
    return pa.Table.from_pydict(
        {"log_id": [lid] * n, "t_ns": np.full(n, t0, np.int64), "seq": np.zeros(n, np.int32),
         "point": np.arange(n, dtype=np.int32), "x": rx, "y": ry}, schema=ROUTES_SCHEMA)


def run_route(name: str, tab: pa.Table, spec: TrajectorySpec, repeat: int) -> None:
    routes = side_route(tab)
    t_fast, (out, c) = best_of(lambda: normalize_log(tab, spec, routes=routes), repeat)
    t_ref, (ref, c_ref) = best_of(lambda: normalize_log_with(
        tab, spec, segment_nav, routes=routes, route_fn=route_nav_batch_reference), 1)
    assert c == c_ref, "counts differ"
    for col in ("sample_id", "command", "nav_source"):
        assert out.column(col).to_pylist() == ref.column(col).to_pylist(), col
    diff = 0.0
    for col in ("target_point", "target_point_next"):
        a = np.asarray(out.column(col).to_pylist(), np.float64)
        b = np.asarray(ref.column(col).to_pylist(), np.float64)
        np.testing.assert_allclose(a, b, rtol=2.4e-7, atol=1e-6, err_msg=col)
        diff = max(diff, float(np.abs(a - b).max(initial=0.0)))
    w = c["windows"]
    print(f"{name} with a {routes.num_rows:,}-point route: {c['nav_source']}, commands "
          f"{ {k: v for k, v in c['commands'].items() if v} }")
    print(f"  ours (vectorised route nav)  {t_fast:8.4f} s  {w / t_fast:10,.0f} windows/s")
    print(f"  per-window route_nav         {t_ref:8.4f} s  {w / t_ref:10,.0f} windows/s")
    print(f"  identical: counts, ids, commands, nav_source; max |diff| target points {diff:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="length of the synthetic log")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per contender (best)")
    args = ap.parse_args()
    spec = TrajectorySpec()  # simlingo preset: 10 x 0.25 s, stride 0.5 s, 20-point path
    synth = synthetic_log(args.hours)
    run(f"synthetic {args.hours:g} h @ 10 Hz", synth, spec, args.repeat)
    with tempfile.TemporaryDirectory() as tmp:
        kitti = kitti_log(Path(tmp))
        run("KITTI 00 (ingest)", kitti, spec, args.repeat)
    run_route("KITTI 00", kitti, spec, args.repeat)
    run_route(f"synthetic {args.hours:g} h", synth, spec, args.repeat)


if __name__ == "__main__":
    main()
