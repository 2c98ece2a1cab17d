"""Fast, deterministic k-means for trajectory codebooks (Lloyd with Hamerly's bounds, numba).

The recipe (see docs/anchors.md):

1. greedy k-means++ (scikit-learn's variant, ``2 + log K`` local trials) on a subsample of
   ``init_sample`` points, once per init;
2. a warm start: Lloyd iterations on a larger subsample (``warm_sample`` points) until its
   assignments settle; the init with the lowest subsample inertia wins;
3. full Lloyd iterations on all points, each one pass over fixed chunks in threads
   (assignment with Hamerly's upper/lower bounds, so that only points whose bounds cannot prove
   their cluster are rescanned; per-chunk centre sums), until at most ``tol * N`` points
   change cluster (or ``max_iter``). The assignments are exactly Lloyd's.

Empty clusters are re-seeded with the points farthest from their centre. Every reduction runs
over fixed chunks in a fixed order, so the same seed gives bit-identical centres whatever the
thread scheduling.
"""

from __future__ import annotations

import concurrent.futures as cf
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TypeVar

import numba
import numpy as np

__all__ = [
    "DEFAULT_TOL",
    "KMeansResult",
    "Progress",
    "assign",
    "has_at_least_distinct",
    "kmeans",
    "kmeans_plusplus",
    "lloyd",
    "parallel_map",
    "warm_up",
]

#: Stopping tolerance of :func:`kmeans`: at most ``tol * N`` points change cluster in an
#: iteration, or the centres' squared shift is at most ``tol`` times the data's mean
#: per-feature variance (scikit-learn's tolerance). On 800k ego futures, K=100, seed 0, 1e-5
#: runs 289 full iterations instead of 92 for 0.17 % less inertia at 1.6x the k-means time:
#: the late iterations still rescan ~20k boundary points each. What separates the result from
#: another k-means++ run's is which local optimum the init falls in (+-0.4 % between seeds,
#: scikit-learn's included), not where the iterations stop (docs/benchmarks.md).
DEFAULT_TOL = 1e-4

#: A progress callback, ``progress(phase, done, total)``: ``"init"`` seeding runs of ``n_init``,
#: ``"lloyd"`` full-data iterations of ``max_iter`` (a budget: converging stops it earlier),
#: ``"pass"`` mini-batch passes over the data.
Progress = Callable[[str, int, int], None]

_CHUNK = 2048  # points per chunk of a pass (fixed, so the sums never depend on thread count)
_TASK_CHUNKS = 16  # chunks per kernel call of a pass (the calls run on the threads)

_POOL: cf.ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()

T = TypeVar("T")


def parallel_map(
    fn: Callable[[int], T], items: range, each: Callable[[T], object] | None = None
) -> list[T]:
    """``[fn(i) for i in items]``, run on ``numba.config.NUMBA_NUM_THREADS`` threads of one
    process-wide pool (serially when there is one thread or one item); ``each(result)`` is
    called in the calling thread as the results come, in order.

    For the serial kernels, which release the GIL: a stage calls them on slices side by side.
    (``parallel=True`` kernels do the same work, but loading them from numba's cache costs a
    fresh process 0.2-0.3 s more, and their calls are no faster.)
    """
    global _POOL
    threads = max(1, int(numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
    if threads == 1 or len(items) <= 1:
        results: Iterable[T] = map(fn, items)
    else:
        with _POOL_LOCK:
            if _POOL is None:
                _POOL = cf.ThreadPoolExecutor(threads, thread_name_prefix="anchortools-kernel")
        results = _POOL.map(fn, items)
    out = []
    for r in results:
        out.append(r)
        if each is not None:
            each(r)
    return out


@dataclass
class KMeansResult:
    """Outcome of :func:`kmeans` / :func:`lloyd`.

    Attributes:
        centers: ``(K, D)`` float32 centres.
        labels: ``(N,)`` int32 nearest centre (squared Euclidean) of each point.
        inertia: sum of squared distances to the nearest centre (float64; scikit-learn's).
        n_iter: full-data Lloyd iterations run.
        converged: whether the stopping rule (rather than ``max_iter``) ended the run.
        n_reseeded: empty clusters re-seeded over the whole run.
        history: inertia after each full-data iteration.
    """

    centers: np.ndarray
    labels: np.ndarray
    inertia: float
    n_iter: int
    converged: bool
    n_reseeded: int = 0
    history: list[float] | None = None


@numba.njit(nogil=True, cache=True)
def _hamerly_pass(x, c, ct, half_sep, pmove, pmax, pmax2, rmax, first,
                  labels, upper, lower, sums, counts, chunk, ch0, ch1):  # pragma: no cover (jit)
    """One Lloyd assignment with Hamerly's bounds, plus per-chunk centre sums, of the chunks
    ``ch0:ch1`` (one thread's share; no GIL held).

    ``upper[i]`` bounds the distance to the assigned centre from above, ``lower[i]`` the
    distance to every other centre from below. A point is rescanned (all K distances) only
    when the bounds cannot prove its assignment. Returns ``(#changed, #rescanned)``.
    """
    n, d = x.shape
    k = c.shape[0]
    changed = 0
    scanned = 0
    for ch in range(ch0, ch1):
        acc = np.empty(k, np.float64)
        for j in range(k):
            counts[ch, j] = 0
            for q in range(d):
                sums[ch, j, q] = 0.0
        nch = 0
        nsc = 0
        for i in range(ch * chunk, min(n, (ch + 1) * chunk)):
            a = labels[i]
            scan = first
            if not first:
                # the centres moved: loosen the bounds by how far they moved
                upper[i] += pmove[a]
                lower[i] -= pmax2 if a == rmax else pmax
                m = max(half_sep[a], lower[i])
                if upper[i] > m:
                    dd = 0.0
                    for q in range(d):
                        diff = np.float64(x[i, q]) - c[a, q]
                        dd += diff * diff
                    upper[i] = np.sqrt(dd)
                    scan = upper[i] > m
            if scan:
                nsc += 1
                acc[:] = 0.0
                for q in range(d):
                    xv = np.float64(x[i, q])
                    row = ct[q]
                    for j in range(k):
                        diff = xv - row[j]
                        acc[j] += diff * diff
                b1 = np.inf
                b2 = np.inf
                j1 = 0
                for j in range(k):
                    v = acc[j]
                    if v < b1:
                        b2 = b1
                        b1 = v
                        j1 = j
                    elif v < b2:
                        b2 = v
                if j1 != a:
                    nch += 1
                    labels[i] = j1
                upper[i] = np.sqrt(b1)
                lower[i] = np.sqrt(b2)
            a = labels[i]
            counts[ch, a] += 1
            for q in range(d):
                sums[ch, a, q] += x[i, q]
        changed += nch
        scanned += nsc
    return changed, scanned


@numba.njit(nogil=True, cache=True)
def _sqdist_to(x, c, labels, out, i0, i1):  # pragma: no cover (jit)
    """Exact float64 squared distance of points ``i0:i1`` to their assigned centre."""
    d = x.shape[1]
    for i in range(i0, i1):
        a = labels[i]
        dd = 0.0
        for q in range(d):
            diff = np.float64(x[i, q]) - c[a, q]
            dd += diff * diff
        out[i] = dd


class _Hamerly:
    """State of Hamerly-accelerated Lloyd iterations over one array of points."""

    def __init__(self, x: np.ndarray, k: int) -> None:
        self.x = x
        n, d = x.shape
        self.labels = np.full(n, -1, np.int32)
        self.upper = np.zeros(n, np.float64)
        self.lower = np.zeros(n, np.float64)
        nchunks = max(1, -(-n // _CHUNK))
        self.sums = np.empty((nchunks, k, d), np.float64)
        self.counts = np.empty((nchunks, k), np.int64)
        self.first = True
        self.pmove = np.zeros(k, np.float64)

    def step(self, centers: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        """Assign to ``centers`` (float64, (K, D)); returns (#changed, sums, counts)."""
        c = np.ascontiguousarray(centers, dtype=np.float64)
        k = len(c)
        cc = np.sqrt(np.maximum(((c[:, None, :] - c[None, :, :]) ** 2).sum(-1), 0.0))
        np.fill_diagonal(cc, np.inf)
        half_sep = 0.5 * cc.min(axis=1) if k > 1 else np.full(1, np.inf)
        order = np.argsort(-self.pmove, kind="stable")
        rmax = int(order[0])
        pmax = float(self.pmove[rmax])
        pmax2 = float(self.pmove[order[1]]) if k > 1 else 0.0
        ct = np.ascontiguousarray(c.T)
        nchunks = len(self.sums)

        def part(ch0: int) -> int:
            return int(_hamerly_pass(
                self.x, c, ct, half_sep, self.pmove, pmax, pmax2, rmax, self.first,
                self.labels, self.upper, self.lower, self.sums, self.counts, _CHUNK, ch0,
                min(nchunks, ch0 + _TASK_CHUNKS))[0])

        changed = sum(parallel_map(part, range(0, nchunks, _TASK_CHUNKS)))
        self.first = False
        return int(changed), self.sums.sum(axis=0), self.counts.sum(axis=0)

    def moved(self, old: np.ndarray, new: np.ndarray) -> None:
        """Record how far each centre moved (for the next step's bounds)."""
        self.pmove = np.sqrt(((np.asarray(new, np.float64) - old) ** 2).sum(axis=1))

    def sqdist(self, centers: np.ndarray) -> np.ndarray:
        n = len(self.x)
        out = np.empty(n, np.float64)
        c = np.ascontiguousarray(centers, np.float64)
        step = _CHUNK * _TASK_CHUNKS
        parallel_map(lambda i0: _sqdist_to(self.x, c, self.labels, out, i0, min(n, i0 + step)),
                     range(0, n, step))
        return out


def assign(x: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(labels int32, squared distance float64)`` of each point to its nearest centre."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    c = np.asarray(centers, np.float64)
    if not len(x):
        return np.zeros(0, np.int32), np.zeros(0, np.float64)
    h = _Hamerly(x, len(c))
    h.step(c)
    return h.labels, h.sqdist(c)


def warm_up(d: int, k: int) -> None:
    """Load (or compile) the kernels :func:`lloyd` and :func:`assign` run for ``d``-dimensional
    points, on ``k`` dummy points (see :func:`anchortools.anchors.soft_targets.warm_up`)."""
    x = np.arange(k * d, dtype=np.float32).reshape(k, d)
    assign(x, x)


def kmeans_plusplus(
    x: np.ndarray, k: int, rng: np.random.Generator, n_local_trials: int | None = None
) -> np.ndarray:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii; scikit-learn's greedy variant).

    Returns ``(k, D)`` float32 centres chosen among the rows of ``x``.

    BLAS runs on one thread here: each step's product is small (``2 + log K`` candidates
    against the sample), and a BLAS thread pool costs more in hand-offs than it computes,
    several times more on a busy machine. The results are the same bits (a GEMM splits its
    output, not its sums, across threads).
    """
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

    with threadpool_limits(1, user_api="blas"):
        return _kmeans_plusplus(x, k, rng, n_local_trials)


def _kmeans_plusplus(
    x: np.ndarray, k: int, rng: np.random.Generator, n_local_trials: int | None
) -> np.ndarray:
    x64 = np.asarray(x, dtype=np.float64)
    n = len(x64)
    if n_local_trials is None:
        n_local_trials = 2 + int(np.log(k))
    sq = (x64 * x64).sum(axis=1)
    centers = np.empty((k, x64.shape[1]))
    first = int(rng.integers(n))
    centers[0] = x64[first]
    closest = np.maximum(sq - 2.0 * x64 @ x64[first] + sq[first], 0.0)
    pot = closest.sum()
    for c in range(1, k):
        if pot <= 0:  # fewer distinct points than k: duplicates (callers check beforehand)
            cand = rng.integers(n, size=n_local_trials)
        else:
            r = rng.random(n_local_trials) * pot
            cand = np.searchsorted(np.cumsum(closest), r)
            cand = np.minimum(cand, n - 1)
        d_c = np.maximum(sq[cand, None] - 2.0 * x64[cand] @ x64.T + sq[None, :], 0.0)
        d_c = np.minimum(closest[None, :], d_c)
        pots = d_c.sum(axis=1)
        best = int(np.argmin(pots))
        closest, pot = d_c[best], pots[best]
        centers[c] = x64[cand[best]]
    return centers.astype(np.float32)


def _reseed_empty(x: np.ndarray, centers: np.ndarray, counts: np.ndarray,
                  mind2: np.ndarray) -> int:
    """Move each empty cluster's centre onto one of the points farthest from their centre."""
    empty = np.flatnonzero(counts == 0)
    if not len(empty):
        return 0
    m = len(empty)
    far = np.argpartition(-mind2, m - 1)[:m] if m < len(mind2) else np.arange(len(mind2))
    far = far[np.lexsort((far, -mind2[far]))]  # farthest first, ties by index
    centers[empty] = x[far[:m]]
    return m


def lloyd(
    x: np.ndarray,
    init: np.ndarray,
    max_iter: int = 300,
    tol: float = 1e-4,
    progress: Progress | None = None,
) -> KMeansResult:
    """Lloyd iterations from ``init`` on all of ``x`` (Hamerly's bounds skip settled points).

    Stops when at most ``tol * N`` points changed cluster in an iteration (``tol=0``: when
    none did), or when the centres' total squared shift is at most ``tol`` times the data's
    mean per-feature variance (scikit-learn's rule, so both stop alike), or after ``max_iter``
    centre updates. The returned labels and inertia belong to the returned centres (an
    assignment pass follows the last update). ``progress("lloyd", i, max_iter)`` after the
    i-th update.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    n = len(x)
    centers = np.array(init, dtype=np.float64, copy=True)
    state = _Hamerly(x, len(centers))
    history: list[float] = []
    converged = False
    reseeded = 0
    it = 0
    limit = int(np.floor(tol * n))
    shift_limit = tol * float(np.mean(np.var(x, axis=0, dtype=np.float64))) if tol > 0 else -1.0
    changed, sums, counts = state.step(centers)
    while it < max_iter:
        new = centers.copy()
        nz = counts > 0
        new[nz] = sums[nz] / counts[nz, None]
        if not nz.all():
            reseeded += _reseed_empty(x, new, counts, state.sqdist(centers))
        # centres are float32 in the output: iterate on float32-representable values
        new = new.astype(np.float32).astype(np.float64)
        state.moved(centers, new)
        shift = float(((new - centers) ** 2).sum())
        centers = new
        it += 1
        changed, sums, counts = state.step(centers)
        if progress is not None:
            progress("lloyd", it, max_iter)
        if (changed <= limit or shift <= shift_limit) and (counts > 0).all():
            converged = True
            break
    mind2 = state.sqdist(centers)
    history.append(float(mind2.sum()))
    return KMeansResult(
        centers=centers.astype(np.float32), labels=state.labels, inertia=float(mind2.sum()),
        n_iter=it, converged=converged, n_reseeded=reseeded, history=history,
    )


def has_at_least_distinct(x: np.ndarray, k: int, rng: np.random.Generator) -> bool:
    """Whether ``x`` (N, D) has at least ``k`` distinct rows (a subsample first, then all)."""
    x = np.ascontiguousarray(x)
    if len(x) < k:
        return False
    rows = x.view(np.dtype((np.void, x.dtype.itemsize * x.shape[1]))).ravel()
    if len(x) > 4 * k:
        sub = rows[rng.choice(len(x), min(len(x), 50 * k), replace=False)]
        if len(np.unique(sub)) >= k:
            return True
    return len(np.unique(rows)) >= k


def kmeans(
    x: np.ndarray,
    k: int,
    seed: int = 0,
    n_init: int = 12,
    max_iter: int = 300,
    tol: float = DEFAULT_TOL,
    init: np.ndarray | None = None,
    init_sample: int = 20_000,
    warm_sample: int = 50_000,
    warm_iter: int = 20,
    progress: Progress | None = None,
) -> KMeansResult:
    """k-means of ``x`` (N, D) into ``k`` clusters (see the module docstring for the recipe).

    Args:
        x: points; float32 is used internally.
        k: clusters.
        seed: random seed; the same seed gives bit-identical centres.
        n_init: independent k-means++ + warm-start runs; the one with the lowest warm-start
            inertia is refined on all points. Ignored when ``init`` is given.
        max_iter: full-data Lloyd iterations at most.
        tol: stop when at most ``tol * N`` points change cluster in an iteration, or the
            centres' squared shift is at most ``tol`` times the data's mean variance.
        init: ``(k, D)`` initial centres (e.g. an existing codebook); skips seeding.
        init_sample: points the k-means++ seeding sees.
        warm_sample: points of the warm-start Lloyd (0 disables the warm start).
        warm_iter: warm-start iterations at most.
        progress: called as ``progress("init", i, n_init)`` after the i-th seeding run, then
            ``progress("lloyd", j, max_iter)`` after the j-th full-data Lloyd iteration (e.g.
            :class:`anchortools.progress.PhaseProgress`).

    Raises:
        ValueError: fewer than ``k`` points.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    n = len(x)
    if n < k:
        raise ValueError(f"{n} points for {k} clusters")
    rng = np.random.default_rng(seed)
    if init is not None:
        start = np.asarray(init, dtype=np.float32)
        if start.shape != (k, x.shape[1]):
            raise ValueError(f"init has shape {start.shape}, expected {(k, x.shape[1])}")
    else:
        warm_idx = (
            np.sort(rng.choice(n, warm_sample, replace=False)) if 0 < warm_sample < n else None
        )
        xw = x[warm_idx] if warm_idx is not None else x
        best: KMeansResult | None = None
        runs = max(1, n_init)
        for run in range(runs):
            m = min(n, init_sample)
            sub = x[np.sort(rng.choice(n, m, replace=False))] if m < n else x
            c0 = kmeans_plusplus(sub, k, rng)
            res = lloyd(xw, c0, max_iter=warm_iter, tol=tol) if warm_sample else None
            cand = res if res is not None else KMeansResult(c0, np.zeros(0, np.int32),
                                                           float(assign(xw, c0)[1].sum()), 0, False)
            if best is None or cand.inertia < best.inertia:
                best = cand
            if progress is not None:
                progress("init", run + 1, runs)
        assert best is not None
        start = best.centers
    return lloyd(x, start, max_iter=max_iter, tol=tol, progress=progress)
