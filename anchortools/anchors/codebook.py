"""The trajectory-pattern codebook: fit (k-means), measure coverage, label, save and load.

- :class:`AnchorCodebook`: a scikit-learn-style estimator (parameters in ``__init__``,
  ``fit`` returns ``self``, fitted attributes end in ``_``).
- :func:`build_codebook`: the ``build-codebook`` stage (sample store in, codebook folder out).
- :func:`load_codebook`: read a codebook folder back (what later stages call).

Codebook folder: ``anchors.npy`` (K, T, 2) float32, ``codebook.json`` (spec, K, algorithm,
seed, n_init, iterations, inertia, coverage, cluster sizes, labels, ``anchors_sha256``),
``manifest.json`` (kind ``"codebook"``), ``fan.png`` and ``coverage.png``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from anchortools.anchors import kmeans as _km
from anchortools.anchors import labels as _labels
from anchortools.anchors import plots as _plots
from anchortools.anchors.io import (
    fit_selection,
    iter_future_chunks,
    read_future_table,
    sample_files,
    samples_spec,
    store_inputs,
)
from anchortools.anchors.soft_targets import nearest_anchor
from anchortools.anchors.soft_targets import warm_up as warm_up_soft
from anchortools.errors import InputError
from anchortools.schema import FORMAT_VERSION
from anchortools.store import (
    Background,
    OutputDir,
    arrow_strings,
    file_sha256,
    load_npy,
    numpy_from_arrow,
    parquet_rows,
    read_json,
    read_manifest,
    write_manifest,
)

__all__ = [
    "AnchorCodebook",
    "Codebook",
    "build_codebook",
    "coverage_stats",
    "load_codebook",
]

METHODS = ("lloyd", "minibatch")


class AnchorCodebook:
    """k-means codebook of ego futures (the paper's trajectory-pattern anchors).

    Args:
        n_anchors: K (the paper uses 100).
        method: ``"lloyd"`` (all points in memory; the fast fused k-means of
            :mod:`anchortools.anchors.kmeans`) or ``"minibatch"`` (scikit-learn's
            MiniBatchKMeans, for :meth:`fit_chunks` on data too large to hold).
        seed: random seed; the same seed gives bit-identical anchors.
        n_init: k-means++ + warm-start runs, the best kept (ignored with ``init``).
        max_iter: full-data Lloyd iterations at most (``lloyd``), passes over the data
            (``minibatch``).
        tol: Lloyd stops when at most ``tol * N`` points change cluster in an iteration, or
            the centres' squared shift is at most ``tol`` times the data's mean variance.
        init: optional ``(K, T, 2)`` initial anchors (refit an existing codebook).
        init_sample: points the k-means++ seeding sees.
        warm_sample: points of the warm-start Lloyd.
        batch_size: mini-batch size (``minibatch``).

    Attributes (after fit):
        anchors_: ``(K, T, 2)`` float32; centers_: the same flattened ``(K, 2T)``.
        labels_: ``(N,)`` int32 k-means assignment (squared flattened distance), lloyd only.
        inertia_: sum of squared flattened distances to the nearest centre (scikit-learn's).
        n_iter_: iterations run; converged_: whether the stopping rule ended the run.
        cluster_sizes_: ``(K,)`` points per k-means cluster.
    """

    def __init__(
        self,
        n_anchors: int = 100,
        method: str = "lloyd",
        seed: int = 0,
        n_init: int = 12,
        max_iter: int | None = None,
        tol: float = _km.DEFAULT_TOL,
        init: np.ndarray | None = None,
        init_sample: int = 20_000,
        warm_sample: int = 50_000,
        batch_size: int = 4096,
    ) -> None:
        self.n_anchors = n_anchors
        self.method = method
        self.seed = seed
        self.n_init = n_init
        self.max_iter = max_iter
        self.tol = tol
        self.init = init
        self.init_sample = init_sample
        self.warm_sample = warm_sample
        self.batch_size = batch_size

    def _check_params(self, steps: int) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.n_anchors < 1 or self.n_anchors > np.iinfo(np.int16).max:
            raise ValueError(f"n_anchors must be in [1, 32767], got {self.n_anchors}")
        if self.init is not None:
            shape = np.shape(self.init)
            if shape != (self.n_anchors, steps, 2):
                raise ValueError(f"init has shape {shape}, expected {(self.n_anchors, steps, 2)}")

    def fit(
        self, traj: np.ndarray, progress: _km.Progress | None = None
    ) -> AnchorCodebook:
        """Fit on ``(N, T, 2)`` trajectories held in memory; returns ``self``.

        Raises:
            ValueError: bad parameters, fewer than K trajectories or fewer than K distinct ones.
        """
        traj = np.asarray(traj, dtype=np.float32)
        if traj.ndim != 3 or traj.shape[2] != 2:
            raise ValueError(f"trajectories must be (N, T, 2), got {traj.shape}")
        n, steps = traj.shape[:2]
        self._check_params(steps)
        k = self.n_anchors
        x = np.ascontiguousarray(traj.reshape(n, 2 * steps))
        if n < k:
            raise ValueError(f"{n} trajectories for K={k} anchors (need at least K)")
        if not _km.has_at_least_distinct(x, k, np.random.default_rng(self.seed)):
            raise ValueError(f"fewer than K={k} distinct trajectories among {n}")
        init = None if self.init is None else np.asarray(self.init, np.float32).reshape(k, -1)
        if self.method == "minibatch":
            return self._fit_minibatch_arrays([x], init, progress)
        res = _km.kmeans(
            x, k, seed=self.seed, n_init=self.n_init,
            max_iter=300 if self.max_iter is None else self.max_iter, tol=self.tol, init=init,
            init_sample=self.init_sample, warm_sample=self.warm_sample, progress=progress,
        )
        self._set(res.centers, steps, res.inertia, res.n_iter, res.converged)
        self.labels_ = res.labels
        self.cluster_sizes_ = np.bincount(res.labels, minlength=k).astype(np.int64)
        self.n_reseeded_ = res.n_reseeded
        return self

    def fit_chunks(
        self, chunks: Callable[[], Any], n_total: int, steps: int,
        progress: _km.Progress | None = None,
    ) -> AnchorCodebook:
        """Mini-batch fit streaming over ``chunks()`` (a callable returning an iterator of
        ``(n_i, T, 2)`` arrays; called once per pass), never holding all points."""
        self._check_params(steps)
        init = None if self.init is None else np.asarray(self.init, np.float32).reshape(
            self.n_anchors, -1)

        def flat():
            for c in chunks():
                yield np.ascontiguousarray(np.asarray(c, np.float32).reshape(len(c), -1))

        return self._fit_minibatch_stream(flat, n_total, steps, init, progress)

    def _fit_minibatch_arrays(self, xs, init, progress):
        steps = xs[0].shape[1] // 2
        return self._fit_minibatch_stream(lambda: iter(xs), sum(len(a) for a in xs), steps,
                                          init, progress)

    def _fit_minibatch_stream(self, flat, n_total, steps, init, progress):
        from sklearn.cluster import MiniBatchKMeans

        k = self.n_anchors
        if n_total < k:
            raise ValueError(f"{n_total} trajectories for K={k} anchors (need at least K)")
        rng = np.random.default_rng(self.seed)
        if init is None:  # k-means++ on a uniform subsample drawn while streaming
            m = min(n_total, self.init_sample)
            pick = np.zeros(n_total, bool)
            pick[rng.choice(n_total, m, replace=False)] = True
            parts, off = [], 0
            for x in flat():
                parts.append(x[pick[off : off + len(x)]])
                off += len(x)
            sub = np.concatenate(parts)
            if not _km.has_at_least_distinct(sub, k, rng):
                raise ValueError(f"fewer than K={k} distinct trajectories in a sample of {m}")
            init = _km.kmeans_plusplus(sub, k, rng)
        mbk = MiniBatchKMeans(
            n_clusters=k, init=init, n_init=1, batch_size=self.batch_size,
            random_state=int(rng.integers(2**31 - 1)), reassignment_ratio=0.01,
        )
        passes = 5 if self.max_iter is None else int(self.max_iter)
        for p in range(max(1, passes)):
            for x in flat():
                for i in range(0, len(x), self.batch_size):
                    mbk.partial_fit(x[i : i + self.batch_size])
            if progress is not None:
                progress("pass", p + 1, max(1, passes))
        centers = mbk.cluster_centers_.astype(np.float32)
        inertia, sizes = 0.0, np.zeros(k, np.int64)
        for x in flat():
            lab, d2 = _km.assign(x, centers)
            inertia += float(d2.sum())
            sizes += np.bincount(lab, minlength=k)
        self._set(centers, steps, inertia, passes, True)
        self.cluster_sizes_ = sizes
        self.n_reseeded_ = 0
        return self

    def _set(self, centers, steps, inertia, n_iter, converged) -> None:
        self.centers_ = np.ascontiguousarray(centers, dtype=np.float32)
        self.anchors_ = self.centers_.reshape(len(centers), steps, 2)
        self.inertia_ = float(inertia)
        self.n_iter_ = int(n_iter)
        self.converged_ = bool(converged)

    def predict(self, traj: np.ndarray) -> np.ndarray:
        """Nearest anchor of each ``(N, T, 2)`` trajectory under the paper's distance (int16)."""
        return nearest_anchor(np.asarray(traj, np.float32), self.anchors_)[0]


@dataclass
class Codebook:
    """A codebook read back by :func:`load_codebook`.

    Attributes:
        anchors: ``(K, T, 2)`` float32. labels: one maneuver label per anchor.
        info: the whole ``codebook.json``. sha256: of ``anchors.npy`` (the codebook hash).
        spec: the trajectory spec (``steps``, ``dt``, ...). path: the folder.
    """

    anchors: np.ndarray
    labels: list[str]
    info: dict[str, Any]
    sha256: str
    spec: dict[str, Any]
    path: Path

    @property
    def k(self) -> int:
        """Number of anchors."""
        return int(self.anchors.shape[0])


def load_codebook(path: str | Path) -> Codebook:
    """Read a codebook folder (``anchors.npy`` + ``codebook.json`` + manifest) and check it.

    Raises:
        InputError: not a codebook, missing files, a shape that disagrees with the spec, or
            ``anchors.npy`` whose sha256 differs from the one recorded.
    """
    folder = Path(path)
    read_manifest(folder, kind="codebook")
    apath, jpath = folder / "anchors.npy", folder / "codebook.json"
    for p in (apath, jpath):
        if not p.is_file():
            raise InputError(p, "missing from the codebook folder")
    info = read_json(jpath, kind="codebook")
    anchors = load_npy(apath)
    raw_spec = info.get("spec")
    spec: dict[str, Any] = raw_spec if isinstance(raw_spec, dict) else {}
    steps = spec.get("steps")
    if anchors.ndim != 3 or anchors.shape[2] != 2 or anchors.shape[1] != steps:
        raise InputError(apath, f"shape {anchors.shape} does not match spec steps={steps}")
    sha = file_sha256(apath)
    if info.get("anchors_sha256") != sha:
        raise InputError(apath, "sha256 differs from the anchors_sha256 in codebook.json")
    labels = list(info.get("labels") or [])
    if len(labels) != len(anchors):
        raise InputError(jpath, f"{len(labels)} labels for {len(anchors)} anchors")
    return Codebook(anchors.astype(np.float32, copy=False), labels, info, sha, spec, folder)


def coverage_stats(dist: np.ndarray) -> dict[str, float]:
    """Mean / p50 / p90 / p99 of nearest-anchor distances and the share within 0.5 / 1 / 2 m."""
    d = np.asarray(dist, dtype=np.float64)
    if not len(d):
        return {}
    q = np.quantile(d, [0.5, 0.9, 0.99])
    return {
        "mean": float(d.mean()),
        "p50": float(q[0]),
        "p90": float(q[1]),
        "p99": float(q[2]),
        "max": float(d.max()),
        "within_0.5m": float((d <= 0.5).mean()),
        "within_1m": float((d <= 1.0).mean()),
        "within_2m": float((d <= 2.0).mean()),
    }


def _label_thresholds() -> dict[str, float]:
    return {
        "stop_speed_mps": _labels.STOP_SPEED,
        "stop_displacement_m": _labels.STOP_DISPLACEMENT,
        "turn_heading_rad": _labels.TURN_HEADING,
        "lane_change_lateral_m": _labels.LANE_CHANGE_LATERAL,
        "lane_change_heading_ratio": _labels.LANE_CHANGE_HEADING_RATIO,
        "accel_threshold_mps2": _labels.ACCEL_THRESHOLD,
    }


def _warm_up(d: int, k: int) -> None:
    _km.warm_up(d, k)
    warm_up_soft(np.zeros((k, d // 2, 2), np.float32))


def build_codebook(
    samples: str | Path,
    out: str | Path,
    k: int | None = None,
    seed: int = 0,
    n_init: int = 12,
    max_iter: int | None = None,
    method: str = "lloyd",
    init_from: str | Path | None = None,
    tol: float = _km.DEFAULT_TOL,
    overwrite: bool = False,
    progress: _km.Progress | None = None,
    fit_split: str = "train",
) -> dict[str, Any]:
    """The ``build-codebook`` stage: k-means over a sample store's futures -> codebook folder.

    ``fit_split="train"`` (the default) fits on the sample store's train logs only (the split
    ``normalize`` decided); ``"all"`` fits on every log and records it. Coverage is reported
    on the fitted rows and, separately, on the held-out ones. Returns the summary (also stored
    in ``codebook.json``). ``progress``: :data:`anchortools.anchors.kmeans.Progress` (the
    seeding runs, then the Lloyd iterations or mini-batch passes, each against its total).

    Raises:
        InputError: bad sample store, fewer than K (distinct) trajectories, a bad method, or an
            ``init_from`` codebook whose steps / K disagree. Nothing is written then.
    """
    samples = Path(samples)
    spec, _ = samples_spec(samples)
    steps, dt = int(spec["steps"]), float(spec["dt"])
    if method not in METHODS:
        raise InputError(samples, f"unknown method {method!r} (use one of {', '.join(METHODS)})")
    init = None
    init_sha = None
    if init_from is not None:
        cb0 = load_codebook(init_from)
        if cb0.anchors.shape[1] != steps:
            raise InputError(init_from, f"codebook has T={cb0.anchors.shape[1]} steps, sample "
                             f"store {samples} has T={steps}")
        if k is not None and k != cb0.k:
            raise InputError(init_from, f"codebook has K={cb0.k} anchors but -k {k} was asked")
        k = cb0.k
        init, init_sha = cb0.anchors, cb0.sha256
    k = 100 if k is None else int(k)
    if k < 1:
        raise InputError(samples, f"K must be positive, got {k}")
    # guard the output folder before the expensive work
    OutputDir(out, overwrite=overwrite, inputs=[samples, init_from], kind="codebook")
    # while the stage reads and computes: the manifest's input hashes and the plots' import
    samples_hash = Background(store_inputs, samples)
    _plots.prefetch()
    fit_logs, fit_record, fit_warnings = fit_selection(samples, fit_split)
    est = AnchorCodebook(n_anchors=k, method=method, seed=seed, n_init=n_init,
                         max_iter=max_iter, tol=tol, init=init)
    warnings: list[str] = list(fit_warnings)
    held_cov: dict[str, float] | None = None
    labels: list[str] = []

    def draw_fan() -> Background:
        """Label the anchors and draw fan.png (to memory) in a thread, while the nearest
        anchors of every sample are found (numba, no GIL)."""
        labels.extend(_labels.label_anchors(est.anchors_, dt))
        title = f"K={k} anchors, {steps} x {dt:g} s (ego frame, x forward)"
        return Background(_plots.png_bytes,
                          lambda f: _plots.plot_fan(est.anchors_, labels, f, title=title))

    if method == "lloyd":
        # the kernels' load while Arrow reads (a failed load is left to the fit to raise)
        with Background(_warm_up, 2 * steps, k):
            everything = read_future_table(samples)
        # (numpy and Arrow meet through buffers: pyarrow's conversions import pandas)
        mask = (np.ones(len(everything), bool) if fit_logs is None
                else numpy_from_arrow(pc.cast(pc.is_in(everything.log_ids,
                                                       value_set=arrow_strings(sorted(fit_logs))),
                                              pa.uint8())).astype(bool))
        fut_traj = np.ascontiguousarray(everything.traj[mask])
        n = len(fut_traj)
        if n < k:
            raise InputError(samples, f"{n} samples for K={k} anchors (need at least K)")
        try:
            est.fit(fut_traj, progress=progress)
        except ValueError as err:
            raise InputError(samples, str(err)) from None
        fan = draw_fan()
        anchor_id, dist = nearest_anchor(fut_traj, est.anchors_)
        if (~mask).any():
            held_cov = coverage_stats(nearest_anchor(everything.traj[~mask], est.anchors_)[1])
    else:
        files = sample_files(samples)
        if fit_logs is None:
            n = sum(parquet_rows(f) for f in files)
        else:
            n = sum(len(t) for t, _, _ in iter_future_chunks(samples, logs=fit_logs))
        if n < k:
            raise InputError(samples, f"{n} samples for K={k} anchors (need at least K)")

        def chunks():
            for traj, _, _ in iter_future_chunks(samples, logs=fit_logs):
                yield traj

        try:
            est.fit_chunks(chunks, n, steps, progress=progress)
        except ValueError as err:
            raise InputError(samples, str(err)) from None
        fan = draw_fan()
        ids, ds = [], []
        for traj in chunks():
            a, d = nearest_anchor(traj, est.anchors_)
            ids.append(a)
            ds.append(d)
        anchor_id, dist = np.concatenate(ids), np.concatenate(ds)
    if not est.converged_:
        warnings.append(f"k-means stopped at max_iter={est.n_iter_} before converging")
    if est.n_reseeded_:
        warnings.append(f"{est.n_reseeded_} empty clusters were re-seeded")
    nearest_counts = np.bincount(anchor_id.astype(np.int64), minlength=k)
    if (nearest_counts == 0).any():
        warnings.append(f"{int((nearest_counts == 0).sum())} anchors are nobody's nearest "
                        "(paper's distance)")
    cov = coverage_stats(dist)
    info: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "kind": "codebook",
        "spec": spec,
        "frame": "rep103",
        "units": "m",
        "K": k,
        "algorithm": "k-means (squared flattened distance); " + (
            "k-means++ on a subsample, warm-start Lloyd on a subsample, fused Lloyd on all"
            if method == "lloyd" and init is None else
            "Lloyd from --init-from anchors" if method == "lloyd" else
            "scikit-learn MiniBatchKMeans streamed over the parquet files"),
        "method": method,
        "seed": seed,
        "n_init": n_init if init is None else 0,
        "max_iter": est.max_iter,
        "tol": tol,
        "iterations": est.n_iter_,
        "converged": est.converged_,
        "n_samples": n,
        "inertia": est.inertia_,
        "inertia_per_sample": est.inertia_ / n,
        "coverage_distance": "paper: 1/T sum_t ||tau_t - a_t||_2 to the nearest anchor (m)",
        "coverage": cov,
        "coverage_held_out": held_cov,
        "fit": fit_record,
        "cluster_sizes": est.cluster_sizes_.tolist(),
        "nearest_counts": nearest_counts.tolist(),
        "labels": labels,
        "label_counts": {lab: labels.count(lab) for lab in _labels.LABELS if lab in labels},
        "label_thresholds": _label_thresholds(),
        "init_from": None if init_from is None else {"path": str(Path(init_from).absolute()),
                                                     "anchors_sha256": init_sha},
    }
    with OutputDir(out, overwrite=overwrite, inputs=[samples, init_from], kind="codebook") as tmp:
        np.save(tmp / "anchors.npy", est.anchors_.astype(np.float32))
        info["anchors_sha256"] = file_sha256(tmp / "anchors.npy")
        (tmp / "codebook.json").write_text(json.dumps(info, indent=2) + "\n")
        (tmp / "fan.png").write_bytes(fan.result())
        _plots.plot_coverage(dist, tmp / "coverage.png")
        write_manifest(
            tmp, "codebook",
            parameters={"k": k, "seed": seed, "n_init": n_init, "max_iter": max_iter,
                        "method": method, "tol": tol, "fit_split": fit_split,
                        "init_from": None if init_from is None else str(init_from)},
            inputs={"samples": samples_hash.result()},
            spec=spec,
            anchors_sha256=info["anchors_sha256"],
            fit=fit_record,
            counts={"samples": n, "anchors": k},
            warnings=warnings,
        )
    return {
        "output": str(Path(out).absolute()),
        "K": k,
        "n_samples": n,
        "iterations": est.n_iter_,
        "inertia": est.inertia_,
        "coverage": cov,
        "fit_split": fit_record["fit_split"],
        "label_counts": info["label_counts"],
        "anchors_sha256": info["anchors_sha256"],
        "warnings": warnings,
    }
