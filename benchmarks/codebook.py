"""Benchmark: build-codebook's k-means vs scikit-learn KMeans and faiss, in one process.

1M synthetic ego trajectories (T=10 x 2 = 20-D), K=100. Each contender's wall time includes
its initialisation. scikit-learn: ``KMeans(n_clusters=100, n_init=1, init='k-means++',
max_iter=ITER)``; faiss: ``faiss.Kmeans(20, 100, niter=ITER)`` with
``max_points_per_centroid`` raised so it trains on every point; ours:
``anchortools.anchors.kmeans.kmeans`` (k-means++ on a subsample, warm start, fused Lloyd) with
``max_iter=ITER``. Inertia (sum of squared flattened distances) is recomputed for every result
on the full data by one float64 routine.

Run: ``.venv/bin/python benchmarks/codebook.py [--n 1000000] [--k 100] [--iter 100]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from anchortools.anchors import kmeans as km
from anchortools.testing.futures import ego_futures


def full_inertia(x: np.ndarray, centers: np.ndarray) -> float:
    """Exact (float64) sum of squared distances of every point to its nearest centre."""
    return float(km.assign(x, centers)[1].sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--iter", type=int, default=100, help="iteration budget of every contender")
    ap.add_argument("--n-init", type=int, default=12, help="our inits (warm starts) kept best")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-faiss", action="store_true")
    args = ap.parse_args()

    x = ego_futures(args.n, steps=10, dt=0.25, seed=1).reshape(args.n, -1)
    print(f"N={args.n:,} D={x.shape[1]} K={args.k} iteration budget {args.iter}")
    km.kmeans(x[:5000], 10, n_init=1)  # JIT warm-up (compiled once, cached), not timed

    rows = []
    t0 = time.perf_counter()
    ours = km.kmeans(x, args.k, seed=args.seed, n_init=args.n_init, max_iter=args.iter)
    t_ours = time.perf_counter() - t0
    rows.append(("ours", t_ours, full_inertia(x, ours.centers),
                 f"{ours.n_iter} full iterations, converged={ours.converged}"))

    from sklearn.cluster import KMeans

    t0 = time.perf_counter()
    sk = KMeans(n_clusters=args.k, n_init=1, init="k-means++", max_iter=args.iter,
                random_state=args.seed).fit(x)
    t_sk = time.perf_counter() - t0
    rows.append(("scikit-learn", t_sk, full_inertia(x, sk.cluster_centers_),
                 f"{sk.n_iter_} iterations (tol=1e-4)"))

    if not args.no_faiss:
        try:
            import faiss
        except ImportError:
            print("faiss not installed (pip install faiss-cpu): skipped")
        else:
            t0 = time.perf_counter()
            fk = faiss.Kmeans(x.shape[1], args.k, niter=args.iter, seed=args.seed + 1,
                              max_points_per_centroid=args.n // args.k + 1, verbose=False)
            fk.train(x)
            t_f = time.perf_counter() - t0
            rows.append(("faiss (all points)", t_f, full_inertia(x, fk.centroids),
                         f"{args.iter} iterations, random init"))

    base_t, base_i = t_sk, rows[1][2]
    print(f"{'':20s} {'wall s':>8s} {'x sklearn':>10s} {'inertia':>14s} {'x sklearn':>10s}")
    for name, t, inertia, note in rows:
        print(f"{name:20s} {t:8.2f} {t / base_t:10.3f} {inertia:14.6e} {inertia / base_i:10.5f}"
              f"  {note}")


if __name__ == "__main__":
    main()
