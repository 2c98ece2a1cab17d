"""Residual statistics ``r = tau - a_k`` of each sample against its nearest anchor (DARF).

For every anchor ``k`` and step ``t``: count, mean and (population) std of ``tau_t - a_k,t``
over the samples whose nearest anchor under the paper's distance is ``k``. Plus the global
scale used to normalise residuals for flow matching and, for comparison, the same scale of the
full trajectories (the paper's argument that residual targets are more compact).

Scales (all pooled over samples and steps, population std around the pooled mean):

- ``residual_std_x`` / ``residual_std_y``: per axis; ``residual_std``: one scalar,
  ``sqrt((var_x + var_y) / 2)``;
- ``full_std_x`` / ``full_std_y`` / ``full_std``: the same for ``tau`` itself;
- ``ratio`` = ``residual_std / full_std`` (and per axis).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchortools.anchors.codebook import load_codebook
from anchortools.anchors.io import (
    check_spec_match,
    fit_selection,
    read_futures,
    samples_spec,
    store_inputs,
)
from anchortools.anchors.soft_targets import nearest_anchor
from anchortools.errors import InputError
from anchortools.schema import FORMAT_VERSION
from anchortools.store import OutputDir, write_manifest

__all__ = ["RESIDUALS_SCHEMA", "ResidualStats", "build_residual_stats", "residual_stats"]

#: Columns of ``residuals/part-0.parquet`` (one row per anchor and step).
RESIDUALS_SCHEMA = pa.schema(
    [
        pa.field("anchor_id", pa.int16(), nullable=False),
        pa.field("step", pa.int16(), nullable=False),
        pa.field("count", pa.int64(), nullable=False),
        pa.field("mean_x", pa.float32(), nullable=False),
        pa.field("mean_y", pa.float32(), nullable=False),
        pa.field("std_x", pa.float32(), nullable=False),
        pa.field("std_y", pa.float32(), nullable=False),
    ]
)

#: Anchors with fewer samples than this are listed as too thin for per-anchor statistics.
DEFAULT_MIN_COUNT = 10


@dataclass
class ResidualStats:
    """Per-anchor, per-step residual statistics and the global scales.

    Attributes:
        count: ``(K,)`` samples per anchor (nearest, paper's distance).
        mean: ``(K, T, 2)`` float64 mean residual (0 where count is 0).
        std: ``(K, T, 2)`` float64 population std (0 where count is 0).
        scales: the global scales and ratios (see the module docstring); a ratio is None
            where there is no spread to compare with.
        anchor_id: ``(N,)`` nearest anchor of each sample.
    """

    count: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    scales: dict[str, float | None]
    anchor_id: np.ndarray


def _pooled(v: np.ndarray) -> tuple[float, float, float]:
    """Population std of x and y pooled over samples and steps, and the scalar."""
    flat = v.reshape(-1, 2).astype(np.float64)
    var = flat.var(axis=0) if len(flat) else np.zeros(2)
    return float(np.sqrt(var[0])), float(np.sqrt(var[1])), float(np.sqrt(var.mean()))


def residual_stats(
    traj: np.ndarray, anchors: np.ndarray, anchor_id: np.ndarray | None = None
) -> ResidualStats:
    """Residual statistics of ``(N, T, 2)`` trajectories against ``(K, T, 2)`` anchors.

    ``anchor_id`` (the nearest anchor of each sample) is computed with the paper's distance
    when not given. Means and stds are accumulated in float64 with a two-pass (mean, then
    squared deviations) group-by.
    """
    traj = np.asarray(traj, dtype=np.float32)
    anchors = np.asarray(anchors, dtype=np.float32)
    k, t = anchors.shape[:2]
    if anchor_id is None:
        anchor_id = nearest_anchor(traj, anchors)[0]
    aid = np.asarray(anchor_id, dtype=np.int64)
    resid = traj.astype(np.float64) - anchors[aid].astype(np.float64)  # (N, T, 2)
    count = np.bincount(aid, minlength=k)
    key = (aid[:, None] * t + np.arange(t)[None, :]).ravel()  # (N*T,)
    r2 = resid.reshape(-1, 2)
    denom = np.repeat(np.maximum(count, 1), t).astype(np.float64)
    mean = np.stack([np.bincount(key, r2[:, c], minlength=k * t) / denom for c in (0, 1)], -1)
    dev = r2 - mean[key]
    var = np.stack([np.bincount(key, dev[:, c] ** 2, minlength=k * t) / denom for c in (0, 1)], -1)
    rx, ry, rs = _pooled(resid)
    fx, fy, fs = _pooled(traj)
    rn = np.hypot(resid[..., 0], resid[..., 1])
    fn = np.hypot(traj[..., 0].astype(np.float64), traj[..., 1].astype(np.float64))
    scales = {
        "residual_std": rs, "residual_std_x": rx, "residual_std_y": ry,
        "residual_rms": float(np.sqrt((resid**2).mean())) if len(resid) else 0.0,
        "full_std": fs, "full_std_x": fx, "full_std_y": fy,
        "full_rms": float(np.sqrt((traj.astype(np.float64) ** 2).mean())) if len(traj) else 0.0,
        "ratio": rs / fs if fs > 0 else None,  # None (JSON null): no spread to compare with
        "ratio_x": rx / fx if fx > 0 else None,
        "ratio_y": ry / fy if fy > 0 else None,
        "residual_norm_mean": float(rn.mean()) if rn.size else 0.0,
        "full_norm_mean": float(fn.mean()) if fn.size else 0.0,
    }
    return ResidualStats(
        count=count,
        mean=mean.reshape(k, t, 2),
        std=np.sqrt(var).reshape(k, t, 2),
        scales=scales,
        anchor_id=aid,
    )


def build_residual_stats(
    samples: str | Path,
    codebook: str | Path,
    out: str | Path,
    min_count: int = DEFAULT_MIN_COUNT,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    fit_split: str = "train",
) -> dict[str, Any]:
    """The ``residual-stats`` stage: sample store + codebook -> residuals folder.

    ``fit_split="train"`` (the default) computes the statistics on the sample store's train
    logs only; ``"all"`` on every log (recorded in the manifest and ``residuals.json``).

    Writes ``residuals/part-0.parquet`` (:data:`RESIDUALS_SCHEMA`), ``residuals.json``
    (scales, ratio, thin anchors), ``residual_hist.png`` and ``manifest.json``
    (kind ``"residuals"``).

    Raises:
        InputError: bad stores, or sample and codebook specs (steps, dt) that differ.
    """
    spec, _ = samples_spec(samples)
    cb = load_codebook(codebook)
    check_spec_match(spec, samples, cb.spec, codebook)
    # refuse a bad -o before the work
    OutputDir(out, overwrite=overwrite, inputs=[samples, codebook], kind="residuals")
    fit_logs, fit_record, fit_warnings = fit_selection(samples, fit_split)
    fut = read_futures(samples, logs=fit_logs)
    if len(fut) == 0:
        raise InputError(samples, "sample store has no samples"
                         + (" in its train logs" if fit_logs is not None else ""))
    st = residual_stats(fut.traj, cb.anchors)
    if progress is not None:
        progress(len(fut))
    k, t = cb.anchors.shape[:2]
    thin = [int(i) for i in np.flatnonzero(st.count < min_count)]
    table = pa.table(
        {
            "anchor_id": pa.array(np.repeat(np.arange(k), t).astype(np.int16)),
            "step": pa.array(np.tile(np.arange(t), k).astype(np.int16)),
            "count": pa.array(np.repeat(st.count, t).astype(np.int64)),
            "mean_x": pa.array(st.mean[..., 0].ravel().astype(np.float32)),
            "mean_y": pa.array(st.mean[..., 1].ravel().astype(np.float32)),
            "std_x": pa.array(st.std[..., 0].ravel().astype(np.float32)),
            "std_y": pa.array(st.std[..., 1].ravel().astype(np.float32)),
        },
        schema=RESIDUALS_SCHEMA,
    )
    warnings = list(fit_warnings)
    if thin:
        warnings.append(f"{len(thin)} anchors have fewer than {min_count} samples")
    info = {
        "format_version": FORMAT_VERSION,
        "kind": "residuals",
        "codebook_sha256": cb.sha256,
        "n_samples": len(fut),
        "K": k,
        "steps": t,
        "scale_for_flow_matching": st.scales["residual_std"],
        "scales": st.scales,
        "definition": "population std pooled over samples and steps; scalar = "
                      "sqrt((var_x + var_y) / 2); residual = tau - a_k for the nearest anchor k "
                      "under the paper's distance",
        "min_count": min_count,
        "fit": fit_record,
        "thin_anchors": thin,
        "empty_anchors": [int(i) for i in np.flatnonzero(st.count == 0)],
    }
    from anchortools.anchors.plots import plot_residual_hist

    resid = fut.traj.astype(np.float64) - cb.anchors[st.anchor_id].astype(np.float64)
    rn = np.hypot(resid[..., 0], resid[..., 1]).ravel()
    fn = np.hypot(fut.traj[..., 0], fut.traj[..., 1]).ravel()
    with OutputDir(out, overwrite=overwrite, inputs=[samples, codebook], kind="residuals") as tmp:
        (tmp / "residuals").mkdir()
        pq.write_table(table, tmp / "residuals" / "part-0.parquet", compression="zstd")
        (tmp / "residuals.json").write_text(json.dumps(info, indent=2, allow_nan=False) + "\n")
        plot_residual_hist(rn, fn, tmp / "residual_hist.png")
        write_manifest(
            tmp, "residuals",
            parameters={"min_count": min_count, "fit_split": fit_split},
            fit=fit_record,
            inputs={"samples": store_inputs(samples),
                    "codebook": {"path": str(Path(codebook).absolute()),
                                 "anchors_sha256": cb.sha256}},
            codebook_sha256=cb.sha256,
            spec=spec,
            counts={"samples": len(fut), "anchors": k, "rows": k * t, "thin_anchors": len(thin)},
            warnings=warnings,
        )
    return {
        "output": str(Path(out).absolute()),
        "n_samples": len(fut),
        "residual_std": st.scales["residual_std"],
        "full_std": st.scales["full_std"],
        "ratio": st.scales["ratio"],
        "thin_anchors": len(thin),
        "fit_split": fit_record["fit_split"],
        "codebook_sha256": cb.sha256,
        "warnings": warnings,
    }
