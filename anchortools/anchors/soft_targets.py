"""The paper's soft anchor target (DAAR, Eq. "soft anchor target").

Distance between a trajectory and an anchor is the paper's (Eq. "anchor distance")::

    d(tau, a_k) = 1/T * sum_t || tau_t - a_k,t ||_2

(mean over waypoints of the Euclidean distance; NOT the flattened squared distance that
k-means minimises). The target puts weight ``exp(-d/gamma)`` on each of the ``top_n`` nearest
anchors, renormalised over those ``top_n``; every other anchor gets 0.

:func:`compute_soft_targets` is the fast path (a numba kernel that releases the GIL, run on
slices of the trajectories in threads: float32 screening of the N + 1 nearest, float64
re-ranking, an all-K float64 fallback on near-ties); :func:`compute_soft_targets_numpy` is the
plain-numpy reference with the same results. Ties in distance are broken by the lower anchor
id, in both.
"""

from __future__ import annotations

import concurrent.futures as cf
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numba
import numpy as np
import pyarrow as pa

from anchortools.anchors.kmeans import parallel_map
from anchortools.defaults import DEFAULT_GAMMA, DEFAULT_TOP_N
from anchortools.errors import InputError
from anchortools.schema import targets_schema
from anchortools.store import (
    Background,
    OutputDir,
    arrow_from_numpy,
    numpy_from_arrow,
    safe_id,
    write_manifest,
    write_partition,
)

__all__ = [
    "DEFAULT_GAMMA",
    "DEFAULT_TOP_N",
    "SoftTargets",
    "build_soft_targets",
    "compute_soft_targets",
    "compute_soft_targets_numpy",
    "nearest_anchor",
    "paper_distance",
    "warm_up",
]

#: Partitions the ``soft-targets`` stage writes at once.
WRITE_THREADS = 4


class SoftTargets(NamedTuple):
    """Soft anchor targets of N trajectories.

    Attributes:
        anchor_id: ``(N,) int16`` nearest anchor (paper's distance).
        anchor_dist: ``(N,) float32`` its distance in metres.
        topn_ids: ``(N, top_n) int16`` the ``top_n`` nearest anchors, nearest first.
        topn_weights: ``(N, top_n) float32`` their weights (sum to 1 per row).
        topn_dist: ``(N, top_n) float32`` their distances in metres.
    """

    anchor_id: np.ndarray
    anchor_dist: np.ndarray
    topn_ids: np.ndarray
    topn_weights: np.ndarray
    topn_dist: np.ndarray


def _check(traj: np.ndarray, anchors: np.ndarray, top_n: int, gamma: float) -> None:
    if traj.ndim != 3 or traj.shape[2] != 2:
        raise ValueError(f"traj must be (N, T, 2), got {traj.shape}")
    if anchors.ndim != 3 or anchors.shape[2] != 2:
        raise ValueError(f"anchors must be (K, T, 2), got {anchors.shape}")
    if traj.shape[1] != anchors.shape[1]:
        raise ValueError(f"traj has T={traj.shape[1]} steps, anchors T={anchors.shape[1]}")
    k = anchors.shape[0]
    if k > np.iinfo(np.int16).max:
        raise ValueError(f"at most {np.iinfo(np.int16).max} anchors (int16 ids), got {k}")
    if not 1 <= top_n <= k:
        raise ValueError(f"top_n must be in [1, K={k}], got {top_n}")
    if not gamma > 0:
        raise ValueError(f"gamma must be > 0 metres, got {gamma}")


def paper_distance(traj: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """``(N, K)`` float64 matrix of the paper's distance ``1/T sum_t ||tau_t - a_k,t||``.

    Plain numpy, one waypoint at a time (memory ``O(N K)``); use on modest N.
    """
    traj = np.asarray(traj, dtype=np.float64)
    anchors = np.asarray(anchors, dtype=np.float64)
    n, t = traj.shape[:2]
    out = np.zeros((n, anchors.shape[0]))
    for s in range(t):
        dx = traj[:, s, 0, None] - anchors[None, :, s, 0]
        dy = traj[:, s, 1, None] - anchors[None, :, s, 1]
        out += np.sqrt(dx * dx + dy * dy)
    return out / t


def _from_distances(d: np.ndarray, top_n: int, gamma: float) -> SoftTargets:
    k = d.shape[1]
    if top_n < k:
        part = np.argpartition(d, top_n - 1, axis=1)[:, :top_n]
        # argpartition does not break ties by id: include every anchor tied with the n-th
        kth = np.take_along_axis(d, part, axis=1).max(axis=1, keepdims=True)
        cand = d <= kth
        if (cand.sum(axis=1) > top_n).any():
            part = np.argsort(d, axis=1, kind="stable")[:, :top_n]
    else:
        part = np.broadcast_to(np.arange(k), d.shape).copy()
    pd = np.take_along_axis(d, part, axis=1)
    order = np.lexsort((part, pd), axis=1)  # by distance, then anchor id
    ids = np.take_along_axis(part, order, axis=1)
    dist = np.take_along_axis(pd, order, axis=1)
    w = np.exp(-(dist - dist[:, :1]) / gamma)
    w /= w.sum(axis=1, keepdims=True)
    return SoftTargets(
        anchor_id=ids[:, 0].astype(np.int16),
        anchor_dist=dist[:, 0].astype(np.float32),
        topn_ids=ids.astype(np.int16),
        topn_weights=w.astype(np.float32),
        topn_dist=dist.astype(np.float32),
    )


def compute_soft_targets_numpy(
    traj: np.ndarray,
    anchors: np.ndarray,
    top_n: int = DEFAULT_TOP_N,
    gamma: float = DEFAULT_GAMMA,
    chunk: int = 8192,
) -> SoftTargets:
    """Plain-numpy soft targets (per-waypoint distance loop, argpartition, softmax), in chunks.

    Same contract as :func:`compute_soft_targets`; the reference and the benchmark's baseline.
    """
    traj = np.asarray(traj, dtype=np.float32)
    anchors = np.asarray(anchors, dtype=np.float32)
    _check(traj, anchors, top_n, gamma)
    parts = [
        _from_distances(paper_distance(traj[i : i + chunk], anchors), top_n, gamma)
        for i in range(0, len(traj), chunk)
    ]
    if not parts:
        return _empty(top_n)
    return SoftTargets(*(np.concatenate(f) for f in zip(*parts, strict=True)))


def _empty(top_n: int) -> SoftTargets:
    return SoftTargets(
        np.zeros(0, np.int16), np.zeros(0, np.float32), np.zeros((0, top_n), np.int16),
        np.zeros((0, top_n), np.float32), np.zeros((0, top_n), np.float32),
    )


@numba.njit(cache=True, fastmath=True)
def _exact_sum(traj, i, a64, j):  # pragma: no cover (jit)
    """Float64 ``sum_t ||tau_i,t - a_j,t||`` (the paper's distance times T)."""
    tot = 0.0
    for s in range(traj.shape[1]):
        dx = np.float64(traj[i, s, 0]) - a64[j, s, 0]
        dy = np.float64(traj[i, s, 1]) - a64[j, s, 1]
        tot += np.sqrt(dx * dx + dy * dy)
    return tot


@numba.njit(cache=True)
def _insert(cd, ci, m, dv, iv):  # pragma: no cover (jit)
    """Insert (dv, iv) into the sorted prefix ``cd[:m]`` (by distance, then id); new length."""
    cap = cd.shape[0]
    if m == cap and (dv > cd[m - 1] or (dv == cd[m - 1] and iv > ci[m - 1])):
        return m
    p = m if m < cap else cap - 1
    while p > 0 and (cd[p - 1] > dv or (cd[p - 1] == dv and ci[p - 1] > iv)):
        cd[p] = cd[p - 1]
        ci[p] = ci[p - 1]
        p -= 1
    cd[p] = dv
    ci[p] = iv
    return m + 1 if m < cap else m


@numba.njit(nogil=True, cache=True, fastmath=True)
def _soft_kernel(traj, a_t, a64, top_n, inv_gamma, ids_out, w_out, d_out,
                 i0, i1):  # pragma: no cover (jit)
    """Rows ``i0:i1`` of the soft targets (one thread's share; no GIL held)."""
    t = traj.shape[1]
    k = a_t.shape[2]
    n_cand = min(k, top_n + 1)
    acc = np.empty(k, np.float32)
    c32 = np.empty(n_cand, np.float32)
    sc = np.empty(n_cand, np.int64)
    cd = np.empty(top_n, np.float64)
    ci = np.empty(top_n, np.int64)
    wt = np.empty(top_n, np.float64)
    for i in range(i0, i1):
        # pass 1, float32 and SIMD over the anchors: screen the n_cand nearest
        acc[:] = 0.0
        for s in range(t):
            x = traj[i, s, 0]
            y = traj[i, s, 1]
            ax = a_t[s, 0]
            ay = a_t[s, 1]
            for j in range(k):
                dx = x - ax[j]
                dy = y - ay[j]
                acc[j] += np.sqrt(dx * dx + dy * dy)
        m = 0
        thr = np.float32(np.inf)
        for j in range(k):
            dj = acc[j]
            if dj >= thr:
                continue
            p = m if m < n_cand else n_cand - 1
            while p > 0 and c32[p - 1] > dj:
                if p < n_cand:
                    c32[p] = c32[p - 1]
                    sc[p] = sc[p - 1]
                p -= 1
            c32[p] = dj
            sc[p] = j
            if m < n_cand:
                m += 1
            if m == n_cand:
                thr = c32[n_cand - 1]
        # pass 2: exact float64 distances of the top_n screened, sorted by (distance, id)
        m = 0
        for r in range(top_n):
            m = _insert(cd, ci, m, _exact_sum(traj, i, a64, sc[r]), sc[r])
        # exact unless an unscreened anchor could be within float32 error of the n-th:
        # then recompute all K in float64 (rare: near-ties)
        if n_cand == top_n + 1:
            bound = np.float64(c32[n_cand - 1]) * (1.0 - 1e-5) - 1e-6
            if cd[top_n - 1] >= bound:
                m = 0
                for j in range(k):
                    m = _insert(cd, ci, m, _exact_sum(traj, i, a64, j), j)
        d0 = cd[0]
        tot = 0.0
        for r in range(top_n):
            wt[r] = np.exp(-(cd[r] - d0) * inv_gamma)
            tot += wt[r]
        for r in range(top_n):
            ids_out[i, r] = ci[r]
            d_out[i, r] = cd[r] / t
            w_out[i, r] = wt[r] / tot


def compute_soft_targets(
    traj: np.ndarray,
    anchors: np.ndarray,
    top_n: int = DEFAULT_TOP_N,
    gamma: float = DEFAULT_GAMMA,
) -> SoftTargets:
    """The paper's soft anchor targets of N trajectories.

    Args:
        traj: ``(N, T, 2)`` trajectories (ego frame, metres; float32 or float64).
        anchors: ``(K, T, 2)`` anchors of the codebook.
        top_n: how many nearest anchors share the target (the paper's N).
        gamma: temperature in metres; weights are ``exp(-d/gamma)`` renormalised over the
            ``top_n`` nearest.

    Returns:
        :class:`SoftTargets` (ids int16 sorted by distance, lower id first on a tie; weights
        float32 summing to 1; distances float32, computed in float64).

    Raises:
        ValueError: wrong shapes, ``top_n`` outside ``[1, K]`` or ``gamma <= 0``.
    """
    traj = np.ascontiguousarray(traj, dtype=np.float32)
    anchors = np.asarray(anchors)
    _check(traj, anchors, top_n, gamma)
    n = traj.shape[0]
    if n == 0:
        return _empty(top_n)
    ids = np.empty((n, top_n), np.int16)
    w = np.empty((n, top_n), np.float32)
    d = np.empty((n, top_n), np.float32)
    _soft_into(traj, anchors, top_n, gamma, ids, w, d)
    return SoftTargets(anchor_id=ids[:, 0].copy(), anchor_dist=d[:, 0].copy(), topn_ids=ids,
                       topn_weights=w, topn_dist=d)


#: Rows of one kernel call.
_ROWS = 8192


def _soft_into(
    traj: np.ndarray, anchors: np.ndarray, top_n: int, gamma: float, ids: np.ndarray,
    w: np.ndarray, d: np.ndarray, progress: Callable[[int], None] | None = None,
) -> None:
    """Fill ``ids`` (N, top_n) int16, ``w`` and ``d`` (N, top_n) float32 with the soft targets
    of ``traj`` (C-contiguous float32, checked by the caller), ``_ROWS`` rows a kernel call,
    the calls on :func:`~anchortools.anchors.kmeans.parallel_map`'s threads. Pass 1 screens the
    ``top_n + 1`` nearest in float32 with the anchors as (T, 2, K) (SIMD over contiguous k);
    pass 2 recomputes the ``top_n`` exactly in float64 and sorts them by (d, id), falling
    back to all K in float64 when the screening gap is within float32 error.
    """
    a64 = np.ascontiguousarray(anchors, dtype=np.float64)
    a_t = np.ascontiguousarray(np.transpose(a64, (1, 2, 0)).astype(np.float32))
    n, t = traj.shape[:2]
    inv = 1.0 / (gamma * t)  # the kernel works on sums; gamma applies to the mean (sum / T)

    def rows(i0: int) -> int:
        i1 = min(n, i0 + _ROWS)
        _soft_kernel(traj, a_t, a64, top_n, inv, ids, w, d, i0, i1)
        return i1 - i0

    parallel_map(rows, range(0, n, _ROWS), progress)


def warm_up(anchors: np.ndarray, top_n: int = 1) -> None:
    """Load (or compile) the kernel :func:`compute_soft_targets` runs for ``anchors``, on one
    dummy trajectory. In a fresh process that costs about a second, mostly Python under the
    GIL (numba's cache load and threading layer); a stage runs it in a thread while Arrow
    reads its input, and waits for it before its first real call."""
    anchors = np.asarray(anchors)
    compute_soft_targets(np.zeros((1, *anchors.shape[1:]), np.float32), anchors, top_n, 1.0)


def nearest_anchor(traj: np.ndarray, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(anchor_id int16 (N,), anchor_dist float32 (N,))`` under the paper's distance."""
    st = compute_soft_targets(traj, anchors, top_n=1, gamma=1.0)
    return st.anchor_id, st.anchor_dist


def build_soft_targets(
    samples: str | Path,
    codebook: str | Path,
    out: str | Path,
    top_n: int = DEFAULT_TOP_N,
    gamma: float = DEFAULT_GAMMA,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """The ``soft-targets`` stage: sample store + codebook -> targets store.

    Writes ``targets/log_id=ID/part-0.parquet`` (``anchortools.schema.targets_schema(top_n)``)
    and ``manifest.json`` (kind ``"targets"``: codebook sha256, top_n, gamma, counts, spec).

    Raises:
        InputError: bad stores, sample and codebook specs (steps, dt) that differ, ``top_n``
            outside ``[1, K]`` or ``gamma <= 0``. Nothing is written then.
    """
    from anchortools.anchors.codebook import load_codebook
    from anchortools.anchors.io import (
        check_spec_match,
        read_future_table,
        samples_spec,
        store_inputs,
    )

    spec, _ = samples_spec(samples)
    cb = load_codebook(codebook)
    check_spec_match(spec, samples, cb.spec, codebook)
    if not 1 <= top_n <= cb.k:
        raise InputError(codebook, f"--top-n {top_n} must be between 1 and K={cb.k}")
    if not (np.isfinite(gamma) and gamma > 0):
        raise InputError(samples, f"--gamma must be a finite number of metres > 0, got {gamma}")
    # refuse a bad -o before the work
    OutputDir(out, overwrite=overwrite, inputs=[samples, codebook], kind="targets")
    # while Arrow reads: the manifest's input hashes, and the kernel's load
    samples_hash = Background(store_inputs, samples)
    with Background(warm_up, cb.anchors, top_n):  # a failed load is left to the call to raise
        fut = read_future_table(samples)
    schema = targets_schema(top_n)
    n = len(fut)
    ids, w = np.empty((n, top_n), np.int16), np.empty((n, top_n), np.float32)
    d = np.empty((n, top_n), np.float32)
    if n:
        _soft_into(fut.traj, cb.anchors, top_n, gamma, ids, w, d, progress)
    st = SoftTargets(ids[:, 0], d[:, 0], ids, w, d)
    # group the rows by log, logs in order of first appearance (dictionary codes are);
    # numpy and Arrow meet through buffers (pyarrow's conversions import pandas)
    enc = fut.log_ids.combine_chunks().dictionary_encode()
    codes = numpy_from_arrow(enc.indices)
    logs = enc.dictionary.to_pylist()

    def fsl(a: np.ndarray) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(arrow_from_numpy(a.ravel()), top_n)

    def write(c: int, log: Any, tmp: Path) -> None:
        rows = np.flatnonzero(codes == c)
        table = pa.table(
            {
                "sample_id": fut.sample_ids.take(arrow_from_numpy(rows)),
                "anchor_id": arrow_from_numpy(st.anchor_id[rows]),
                "anchor_dist": arrow_from_numpy(st.anchor_dist[rows]),
                "topn_ids": fsl(st.topn_ids[rows]),
                "topn_weights": fsl(st.topn_weights[rows]),
            },
            schema=schema,
        )
        write_partition(tmp, "targets", safe_id(str(log)), table, dictionary=["log_id"])

    with OutputDir(out, overwrite=overwrite, inputs=[samples, codebook], kind="targets") as tmp:
        # one Parquet writer is one thread: the logs' partitions are written side by side
        with cf.ThreadPoolExecutor(max(1, min(WRITE_THREADS, len(logs)))) as ex:
            for done in [ex.submit(write, c, log, tmp) for c, log in enumerate(logs)]:
                done.result()
        dist = st.anchor_dist.astype(np.float64)
        summary_stats = {
            "nearest_dist_mean": float(dist.mean()) if len(dist) else 0.0,
            "nearest_dist_p50": float(np.median(dist)) if len(dist) else 0.0,
            "top1_weight_mean": float(st.topn_weights[:, 0].mean()) if len(dist) else 0.0,
        }
        write_manifest(
            tmp, "targets",
            parameters={"top_n": top_n, "gamma": gamma},
            top_n=top_n,
            gamma=gamma,
            distance="paper: 1/T sum_t ||tau_t - a_t||_2 (m)",
            codebook_sha256=cb.sha256,
            inputs={"samples": samples_hash.result(),
                    "codebook": {"path": str(Path(codebook).absolute()),
                                 "anchors_sha256": cb.sha256}},
            spec=spec,
            counts={"samples": len(fut), "logs": len(logs), "anchors": cb.k},
            stats=summary_stats,
            warnings=[],
        )
    return {
        "output": str(Path(out).absolute()),
        "n_samples": len(fut),
        "logs": len(logs),
        "top_n": top_n,
        "gamma": gamma,
        "codebook_sha256": cb.sha256,
        **summary_stats,
    }
