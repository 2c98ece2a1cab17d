"""DARF's sample spread: how far apart independent flow samples for one anchor lie, beside how
far the true residual varies over the same rows.

A flow that has learned a context-conditional residual moves the anchor towards the truth (the
mean of its samples is closer to tau than the anchor is: ``gain`` > 0) and spreads its samples
like its own uncertainty, which grows along the horizon as the residual does. Samples whose mean
stays on the anchor (``gain`` near 0) and whose spread is flat over the steps are noise around
the anchor, whatever their size; samples as spread as the residual itself (``ratio`` near 1)
ignore the context.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["draw_samples", "spread_stats"]


def spread_stats(samples: np.ndarray, anchor: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
    """Spread of ``samples (N, S, T, 2)`` (trajectories for anchors ``anchor (N, T, 2)``) and of
    the true residual ``gt - anchor`` over the same ``N`` rows (metres, float64).

    Returns ``n``, ``samples``; ``sample_std`` and ``residual_std`` as ``{"x": [T], "y": [T],
    "mean_x", "mean_y", "mean"}``; ``residual_rms`` and ``sample_mean_rmse`` (same keys, no
    per-step lists); ``ratio`` = ``sample_std.mean / residual_std.mean``; ``gain`` = ``1 -
    sample_mean_rmse.mean / residual_rms.mean``, the share of the anchor's error that the mean
    of the samples removes (0: the flow does not move the anchor towards the truth; negative:
    away from it). Values are ``None``
    where there are too few rows or samples (std needs 2). Rows with a non-finite sample are
    left out (``n`` counts the rows used).
    """
    x = np.asarray(samples, np.float64)
    ok = np.isfinite(x).reshape(len(x), -1).all(1)  # rows with every sample (see draw_samples)
    x = x[ok]
    a = np.asarray(anchor, np.float64)[ok]
    g = np.asarray(gt, np.float64)[ok]
    n, s = x.shape[0], (x.shape[1] if x.ndim == 4 else 0)
    res = g - a  # (N, T, 2)

    def block(v: np.ndarray | None, per_step: bool = True) -> dict[str, Any]:
        if v is None:
            out: dict[str, Any] = {"mean_x": None, "mean_y": None, "mean": None}
            if per_step:
                out.update(x=None, y=None)
            return out
        out = {"mean_x": float(v[:, 0].mean()), "mean_y": float(v[:, 1].mean()),
               "mean": float(v.mean())}
        if per_step:
            out.update(x=[float(u) for u in v[:, 0]], y=[float(u) for u in v[:, 1]])
        return out

    sample_std = (np.sqrt(x.var(axis=1, ddof=1).mean(0)) if n and s >= 2 else None)  # (T, 2)
    residual_std = res.std(axis=0, ddof=1) if n >= 2 else None
    residual_rms = np.sqrt((res ** 2).mean(0)) if n else None
    mean_rmse = np.sqrt(((x.mean(1) - g) ** 2).mean(0)) if n and s else None
    ss, rs = block(sample_std), block(residual_std)
    ratio = (ss["mean"] / rs["mean"]
             if ss["mean"] is not None and rs["mean"] not in (None, 0.0) else None)
    rr, mr = block(residual_rms, per_step=False), block(mean_rmse, per_step=False)
    gain = (1.0 - mr["mean"] / rr["mean"]
            if mr["mean"] is not None and rr["mean"] not in (None, 0.0) else None)
    return {
        "n": int(n),
        "samples": int(s),
        "sample_std": ss,
        "residual_std": rs,
        "residual_rms": rr,
        "sample_mean_rmse": mr,
        "ratio": ratio,
        "gain": gain,
    }


def draw_samples(
    trained: Any, dataset: Any, anchor_ids: np.ndarray, samples: int, batch_size: int,
    flow_steps: int | None, device: Any, seed: int = 0, progress: bool | None = None,
) -> np.ndarray:
    """``(N, S, T, 2)``: ``samples`` predictions per row for its anchor ``anchor_ids[i]`` (the
    chosen anchor of the main pass), each from its own ``torch.Generator`` (``seed + 1 + s``).

    Only that anchor's candidate is sampled (the flow runs on one candidate per row, not on
    the whole top-M: with decision ``none``, M = K). Rows whose anchor is not among a pass's
    top-M (a decision that is not deterministic) get NaN for that sample. The samples start
    from the flow's own noise, ``eps ~ N(0, I)``, whatever start the run's plans use
    (``noise_scale``): the spread is the flow's.
    """
    import torch
    from torch.utils.data import DataLoader

    from anchortools.model.build import move_batch
    from anchortools.progress import progress_bar

    dev = torch.device(device)
    gens = [torch.Generator(device=dev).manual_seed(seed + 1 + k) for k in range(samples)]
    ids = np.asarray(anchor_ids, np.int64)
    out: list[np.ndarray] = []
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    start = 0
    with torch.no_grad():
        for batch in progress_bar(loader, desc="spread", unit="batch", enabled=progress):
            b = move_batch(trained.processor(batch), dev)
            bs = len(batch["anchor_id"])
            want = ids[start:start + bs]
            start += bs
            # one backbone pass (the answer generated once), S flow draws on it, of the
            # wanted anchor's candidate only (NaN where it is not in the row's top-M)
            pred = trained.model.predict(b, flow_steps=flow_steps, sample_generators=tuple(gens),
                                         sample_anchor_ids=torch.from_numpy(want).to(dev))
            assert pred.samples is not None
            draws = pred.samples.detach().float().cpu().numpy()  # (S, B, 1, T, 2)
            out.append(draws[:, :, 0].transpose(1, 0, 2, 3).astype(np.float64))  # (B, S, T, 2)
    return np.concatenate(out) if out else np.zeros((0, samples, 0, 2))
