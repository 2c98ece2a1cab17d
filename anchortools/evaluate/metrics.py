"""Open-loop planning metrics, per sample and aggregated (numpy only, float64).

Protocols (stated in every report):

- ``ADE`` / ``FDE``: mean / final L2 over the ``T`` waypoints of the chosen trajectory.
- ``L2@s`` **per-step** (UniAD): the L2 at the waypoint ``s`` seconds after t0.
- ``L2@s`` **cumulative** (VAD, DiffusionDrive): the mean of the L2s of all waypoints up to
  ``s`` seconds.
  Horizons 1/2/3 s are reported only where ``s = k dt`` with ``k <= T``; the others are listed
  as unavailable (the simlingo spec, 10 x 0.25 s, has 1 s and 2 s only).
- ``minADE`` / ``minFDE``: the best of the ``M`` candidates (each candidate's own ADE / FDE).
- ``miss rate``: share of samples with FDE > 2 m.
- anchor ``top-1`` / ``top-M``: the nearest anchor of the ground truth (``anchor_id``) is the
  arg-max of the decision logits / among the ``M`` selected anchors.
- ``collision rate``: see :mod:`anchortools.evaluate.collision`; over samples with agents only.
- ``comfort``: see :mod:`anchortools.evaluate.comfort`; share of plans within every bound, with
  Bench2Drive's Savitzky-Golay filter (``pass_rate``) and without (``unfiltered_pass_rate``), for
  the plans and for the ground truth of the same rows (``gt_*``).
- row groups (:func:`row_groups`): ``all``, ``expert`` (``kind != "dream"``: the logged future
  is the target) and ``dream`` (instruction rows: the target is the instruction's rollout).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from anchortools.evaluate.collision import collisions
from anchortools.evaluate.comfort import (
    COMFORT_BOUNDS,
    SAVGOL_DT,
    SAVGOL_ORDER,
    SAVGOL_WINDOW,
    comfort_pass,
)

__all__ = [
    "HORIZONS_S",
    "MISS_THRESHOLD_M",
    "PROTOCOLS",
    "aggregate",
    "by_label",
    "horizon_steps",
    "latency_stats",
    "per_sample",
    "row_groups",
]

HORIZONS_S: tuple[float, ...] = (1.0, 2.0, 3.0)
MISS_THRESHOLD_M = 2.0

PROTOCOLS: dict[str, str] = {
    "ade": "mean L2 (m) over all T waypoints of the chosen trajectory",
    "fde": "L2 (m) at the last waypoint",
    "l2_per_step": "UniAD: L2 (m) at the waypoint s seconds after t0",
    "l2_cumulative": "VAD/DiffusionDrive: mean of the L2s (m) of all waypoints up to s seconds",
    "min_ade": "best ADE (m) among the M candidates",
    "min_fde": "best FDE (m) among the M candidates",
    "miss_rate": f"share of samples with FDE > {MISS_THRESHOLD_M:g} m",
    "anchor_top1": "share where the ground truth's nearest anchor is the arg-max decision logit",
    "anchor_topm": "share where the ground truth's nearest anchor is among the M selected anchors",
    "collision_rate": (
        "share of samples with agents where the 4.5 x 2.0 m ego box along the plan overlaps an "
        "agent moved at constant velocity, at a step where the ground truth does not"
    ),
    "comfort_pass_rate": (
        "share of plans within every Bench2Drive comfort bound at every point, Bench2Drive's "
        f"definition: the plan with the origin prepended, resampled to {1 / SAVGOL_DT:g} Hz "
        f"(cubic spline), Savitzky-Golay filter window {SAVGOL_WINDOW}, order {SAVGOL_ORDER}"
    ),
    "comfort_unfiltered_pass_rate": (
        "the same bounds by plain finite differences on the T x dt plan, no filter (stricter)"
    ),
    "comfort_gt_pass_rate": "the same two checks applied to the ground truth of the same rows",
    "rows": (
        "expert: rows whose target is the logged future (kind != dream); dream: instruction "
        "rows (kind == dream), whose target is the instruction's rollout"
    ),
    "latency": (
        "per frame at batch size 1 (one row per predict call, after warm-up frames), seconds: "
        "median and p95 over frames, per part (backbone, decision, DARF: the model's own "
        "synchronised timings) and total (the whole predict call)"
    ),
    "throughput": (
        "rows per second of predict calls at the eval batch size (total rows / summed predict "
        "wall time; data loading excluded)"
    ),
    "sample_spread": (
        "S flow samples per row for the chosen anchor a_k (independent noise): sample_std = "
        "sqrt(mean over rows of the variance over samples, ddof 1), per step and coordinate; "
        "residual_std = std over the same rows of the true residual tau - a_k (ddof 1); "
        "sample_mean_rmse = RMS of (mean of the samples - tau); gain = 1 - sample_mean_rmse / "
        "residual_rms (share of the anchor's error the samples' mean removes)"
    ),
}


def horizon_steps(steps: int, dt: float) -> tuple[dict[str, int], list[str]]:
    """``({"1s": k, ...}, unavailable)``: waypoint count ``k`` per horizon ``s = k dt <= T dt``."""
    ok: dict[str, int] = {}
    missing: list[str] = []
    for s in HORIZONS_S:
        k = round(s / dt)
        name = f"{s:g}s"
        if abs(k * dt - s) < 1e-6 and 1 <= k <= steps:
            ok[name] = k
        else:
            missing.append(name)
    return ok, missing


def per_sample(
    pred: np.ndarray,
    gt: np.ndarray,
    dt: float,
    candidates: np.ndarray | None = None,
    anchor_logits: np.ndarray | None = None,
    topm_ids: np.ndarray | None = None,
    anchor_id: np.ndarray | None = None,
    agents: np.ndarray | None = None,
    agents_mask: np.ndarray | None = None,
    gt_comfort: bool = True,
) -> dict[str, np.ndarray]:
    """Every per-sample metric as ``(N,)`` arrays (float64, or bool for rates); with
    ``gt_comfort`` also the ground truth's comfort (``gt_comfort``, ``gt_comfort_unfiltered``)."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 2:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must both be (N, T, 2)")
    err = np.linalg.norm(pred - gt, axis=-1)  # (N, T)
    out: dict[str, np.ndarray] = {"ade": err.mean(1), "fde": err[:, -1]}
    ok, _ = horizon_steps(gt.shape[1], dt)
    for name, k in ok.items():
        out[f"l2_per_step@{name}"] = err[:, k - 1]
        out[f"l2_cumulative@{name}"] = err[:, :k].mean(1)
    out["miss"] = out["fde"] > MISS_THRESHOLD_M
    if candidates is not None:
        cerr = np.linalg.norm(np.asarray(candidates, np.float64) - gt[:, None], axis=-1)
        out["min_ade"] = cerr.mean(-1).min(1)
        out["min_fde"] = cerr[..., -1].min(1)
    if anchor_id is not None:
        aid = np.asarray(anchor_id)
        if anchor_logits is not None:
            out["anchor_top1"] = np.argmax(np.asarray(anchor_logits), axis=1) == aid
        if topm_ids is not None:
            out["anchor_topm"] = (np.asarray(topm_ids) == aid[:, None]).any(1)
    if agents is not None and agents_mask is not None:
        col = collisions(pred, gt, agents, agents_mask, dt)
        out["has_agents"] = col["has_agents"]
        out["collides"] = col["collides"]
        out["gt_collides"] = col["gt_collides"]
    comf = comfort_pass(pred, dt, "savgol")
    out["comfort"] = comf["all"]
    for name, _, _ in COMFORT_BOUNDS:
        out[f"comfort_{name}"] = comf[name]
    out["comfort_unfiltered"] = comfort_pass(pred, dt, "finite")["all"]
    if gt_comfort:
        out["gt_comfort"] = comfort_pass(gt, dt, "savgol")["all"]
        out["gt_comfort_unfiltered"] = comfort_pass(gt, dt, "finite")["all"]
    return out


def _mean(v: np.ndarray) -> float | None:
    return float(np.mean(v)) if len(v) else None


def aggregate(ps: dict[str, np.ndarray], steps: int, dt: float) -> dict[str, Any]:
    """Aggregate :func:`per_sample` arrays (possibly a subset) into one JSON-able dict."""
    n = len(ps["ade"])
    ok, missing = horizon_steps(steps, dt)
    res: dict[str, Any] = {
        "n": n,
        "ade": _mean(ps["ade"]),
        "fde": _mean(ps["fde"]),
        "l2_per_step": {h: _mean(ps[f"l2_per_step@{h}"]) for h in ok},
        "l2_cumulative": {h: _mean(ps[f"l2_cumulative@{h}"]) for h in ok},
        "l2_unavailable": missing,
        "miss_rate": _mean(ps["miss"].astype(float)),
    }
    for key in ("min_ade", "min_fde"):
        if key in ps:
            res[key] = _mean(ps[key])
    for key in ("anchor_top1", "anchor_topm"):
        if key in ps:
            res[key] = _mean(ps[key].astype(float))
    if "has_agents" in ps:
        has = ps["has_agents"]
        res["collision"] = {
            "samples_with_agents": int(has.sum()),
            "collisions": int((ps["collides"] & has).sum()),
            "rate": _mean(ps["collides"][has].astype(float)),
            "gt_collides": int((ps["gt_collides"] & has).sum()),
        }
    res["comfort"] = {
        "pass_rate": _mean(ps["comfort"].astype(float)),
        "per_bound": {
            name: _mean(ps[f"comfort_{name}"].astype(float)) for name, _, _ in COMFORT_BOUNDS
        },
        "bounds": {name: [lo, hi] for name, lo, hi in COMFORT_BOUNDS},
        "method": "savgol",
    }
    for key in ("comfort_unfiltered", "gt_comfort", "gt_comfort_unfiltered"):
        if key in ps:
            name = {"comfort_unfiltered": "unfiltered_pass_rate", "gt_comfort": "gt_pass_rate",
                    "gt_comfort_unfiltered": "gt_unfiltered_pass_rate"}[key]
            res["comfort"][name] = _mean(ps[key].astype(float))
    return res


def by_label(
    ps: dict[str, np.ndarray], labels: Sequence[str], steps: int, dt: float
) -> dict[str, dict[str, Any]]:
    """:func:`aggregate` per label (the maneuver of each sample's ground-truth anchor)."""
    lab = np.asarray(labels, dtype=object)
    out: dict[str, dict[str, Any]] = {}
    for name in sorted(set(lab.tolist())):
        sel = lab == name
        out[name] = aggregate({k: v[sel] for k, v in ps.items()}, steps, dt)
    return out


def row_groups(
    ps: dict[str, np.ndarray], kinds: Sequence[str], steps: int, dt: float,
    nav_source: Sequence[str] | np.ndarray | None = None,
) -> dict[str, Any]:
    """``{"rows": {"all", "expert", "dream"}}`` of :func:`aggregate` blocks, plus
    ``"by_nav_source": {source: {"all", "expert", "dream"}}`` when ``nav_source`` is given.

    ``expert`` rows are those whose ``kind`` is not ``"dream"``; every group is aggregated from
    the same per-sample arrays, so the counts add up (``expert + dream = all``).
    """
    dream = np.asarray(kinds, dtype=str) == "dream"
    n = len(dream)

    def groups(sel: np.ndarray) -> dict[str, Any]:
        return {
            name: aggregate({k: v[sel & m] for k, v in ps.items()}, steps, dt)
            for name, m in (("all", np.ones(n, bool)), ("expert", ~dream), ("dream", dream))
        }

    out: dict[str, Any] = {"rows": groups(np.ones(n, bool))}
    if nav_source is not None:
        src = np.asarray(nav_source, dtype=str)
        if len(src) != n:
            raise ValueError(f"{len(src)} nav_source values for {n} rows")
        out["by_nav_source"] = {v: groups(src == v) for v in sorted(set(src.tolist()))}
    return out


def latency_stats(per_sample_s: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Median and p95 (seconds) of each part's latency samples (one per frame)."""
    out: dict[str, dict[str, float]] = {}
    for part, v in per_sample_s.items():
        v = np.asarray(v, np.float64)
        if len(v):
            out[part] = {"median_s": float(np.median(v)), "p95_s": float(np.percentile(v, 95))}
    return out
