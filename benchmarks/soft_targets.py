"""Benchmark: soft anchor targets, our numba kernel vs the best plain-numpy version.

1M synthetic ego trajectories (T=10, dt=0.25 s) against K=100 anchors, top-8, in one process.
The numpy baseline is the fastest plain-numpy variant measured on these machines: float32
per-waypoint dx/dy loop over chunks of 8192, argpartition for the top-N, a softmax over them,
two threads (numpy releases the GIL). Errors are measured against a float64 reference on a
subsample.

Run: ``.venv/bin/python benchmarks/soft_targets.py [--n 1000000] [--k 100] [--top-n 8]``
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from anchortools.anchors.kmeans import kmeans
from anchortools.anchors.soft_targets import DEFAULT_GAMMA, compute_soft_targets, paper_distance
from anchortools.testing.futures import ego_futures


def numpy_soft_targets(traj, anchors, top_n, gamma, chunk=8192, threads=2):
    """The plain-numpy baseline (float32, per-waypoint loop + argpartition + softmax)."""
    anchors = anchors.astype(np.float32)
    ax, ay = anchors[:, :, 0].T.copy(), anchors[:, :, 1].T.copy()  # (T, K)
    n, t = traj.shape[:2]
    ids = np.empty((n, top_n), np.int64)
    w = np.empty((n, top_n), np.float32)
    dist = np.empty((n, top_n), np.float32)

    def work(i0):
        x = traj[i0 : i0 + chunk]
        d = np.zeros((len(x), anchors.shape[0]), np.float32)
        for s in range(t):
            dx = x[:, s, 0, None] - ax[s]
            dy = x[:, s, 1, None] - ay[s]
            d += np.sqrt(dx * dx + dy * dy)
        d /= t
        part = np.argpartition(d, top_n - 1, axis=1)[:, :top_n]
        pd = np.take_along_axis(d, part, axis=1)
        o = np.argsort(pd, axis=1)
        part, pd = np.take_along_axis(part, o, 1), np.take_along_axis(pd, o, 1)
        e = np.exp(-(pd - pd[:, :1]) / gamma)
        ids[i0 : i0 + chunk], dist[i0 : i0 + chunk] = part, pd
        w[i0 : i0 + chunk] = e / e.sum(axis=1, keepdims=True)

    with ThreadPoolExecutor(threads) as ex:
        list(ex.map(work, range(0, n, chunk)))
    return ids, w, dist


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--top-n", type=int, default=8)
    ap.add_argument("--check", type=int, default=20_000, help="rows checked against float64")
    args = ap.parse_args()

    traj = ego_futures(args.n, steps=args.steps, dt=0.25, seed=1)
    # a real codebook: our k-means on the first 200k trajectories (not timed)
    m = min(args.n, 200_000)
    anchors = kmeans(traj[:m].reshape(m, -1), args.k, seed=0).centers.reshape(args.k, -1, 2)
    gamma = DEFAULT_GAMMA
    print(f"N={args.n:,} K={args.k} T={args.steps} top_n={args.top_n} gamma={gamma} m")

    compute_soft_targets(traj[:100], anchors, args.top_n, gamma)  # JIT warm-up, not timed
    t0 = time.perf_counter()
    ours = compute_soft_targets(traj, anchors, args.top_n, gamma)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    nids, nw, nd = numpy_soft_targets(traj, anchors, args.top_n, gamma)
    t_np = time.perf_counter() - t0

    sub = np.random.default_rng(3).choice(args.n, min(args.check, args.n), replace=False)
    ref = np.sort(paper_distance(traj[sub], anchors), axis=1)[:, : args.top_n]
    err_ours = float(np.abs(ours.topn_dist[sub].astype(np.float64) - ref).max())
    err_np = float(np.abs(nd[sub].astype(np.float64) - ref).max())
    agree = float((ours.topn_ids.astype(np.int64) == nids).all(axis=1).mean())
    print(f"ours (numba)   {t_ours:7.3f} s  {args.n / t_ours / 1e6:6.2f} M traj/s  "
          f"max err vs float64 {err_ours:.2e} m")
    print(f"numpy baseline {t_np:7.3f} s  {args.n / t_np / 1e6:6.2f} M traj/s  "
          f"max err vs float64 {err_np:.2e} m")
    print(f"speed-up {t_np / t_ours:.2f}x; identical top-{args.top_n} ids in {agree:.4%} of rows; "
          f"max weight diff {float(np.abs(ours.topn_weights - nw).max()):.2e}")


if __name__ == "__main__":
    main()
