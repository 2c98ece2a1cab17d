"""Benchmark make-dataset (rows/s on a synthetic 100k-sample store) and the dream rollout
(vectorised over the batch vs a per-sample Python loop: same results, and the ratio).

    .venv/bin/python benchmarks/dataset.py            # 100k samples
    .venv/bin/python benchmarks/dataset.py --samples 20000 --loop 1000
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from anchortools.dataset.build import make_dataset
from anchortools.dataset.dream import reference_polyline, rollout, rollout_loop
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--logs", type=int, default=50)
    ap.add_argument("--loop", type=int, default=2000, help="samples for the loop comparison")
    args = ap.parse_args()
    per_log = args.samples // args.logs
    # 20 Hz poses, 4 history + 10 future steps of 0.25 s: 70 poses of margin per log
    duration = (per_log + 70) / 20.0
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        t = time.perf_counter()
        write_synthetic_stores(root, n_logs=args.logs, duration_s=duration, sample_every=1)
        write_synthetic_codebook(root / "cb", k=96)
        print(f"synthetic stores: {args.logs} logs, {time.perf_counter() - t:.1f} s to write")
        for logs in (root / "logs", None):
            t = time.perf_counter()
            info = make_dataset(
                root / "samples", root / "cb", root / "ds", logs_dir=logs, overwrite=True
            )
            dt = time.perf_counter() - t
            label = "with log store (agents, frames)" if logs else "samples only (no scene)"
            print(
                f"make-dataset {label}: {info['rows']} rows in {dt:.1f} s = "
                f"{info['rows'] / dt:,.0f} rows/s"
            )

    rng = np.random.default_rng(0)
    n = args.loop
    curv = rng.uniform(-0.05, 0.05, n)
    th = curv[:, None] * np.arange(1, 21)
    path = np.stack([np.cumsum(np.cos(th), 1), np.cumsum(np.sin(th), 1)], -1)
    ref = reference_polyline(path, 120)
    v0 = rng.uniform(0, 20, n)
    v_ref = rng.uniform(0, 25, n)
    a = (ref, v_ref, v0, np.zeros(n), np.zeros(n), 10, 0.25)
    t = time.perf_counter()
    vec = rollout(*a)
    t_vec = time.perf_counter() - t
    t = time.perf_counter()
    loop = rollout_loop(*a)
    t_loop = time.perf_counter() - t
    err = float(np.abs(vec.traj - loop.traj).max())
    print(
        f"dream rollout, {n} samples x 50 sub-steps: vectorised {t_vec * 1e3:.1f} ms "
        f"({n / t_vec:,.0f} samples/s), per-sample Python loop {t_loop * 1e3:.0f} ms "
        f"({n / t_loop:,.0f} samples/s); ratio {t_loop / t_vec:.1f}x; max |diff| {err:.1e} m"
    )
    big = 100_000
    idx = rng.integers(0, n, big)
    t = time.perf_counter()
    rollout(ref[idx], v_ref[idx], v0[idx], np.zeros(big), np.zeros(big), 10, 0.25)
    t_big = time.perf_counter() - t
    print(f"dream rollout vectorised, {big} samples: {t_big:.2f} s ({big / t_big:,.0f} samples/s)")


if __name__ == "__main__":
    main()
