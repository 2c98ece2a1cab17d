"""What the trainer fits from the data before a stage: the flow's normalisation (from the rows
DARF trains on) and the stage-2 candidate temperature (train candidates as hard as at test)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

__all__ = [
    "calibrate_candidate_temperature",
    "fit_flow_normalisation",
    "nearest_in_topm_rate",
    "temperature_for_rate",
]


def fit_flow_normalisation(data: dict[str, Any], anchors: np.ndarray, flow: str
                           ) -> tuple[list[float], list[float]]:
    """Per-coordinate centre and scale of what the flow generates, on a split's rows (every
    kind, dreams included: DARF trains on all of them).

    ``residual`` / ``deterministic``: the residual ``trajectory - anchor(nearest)``; ``full``:
    the trajectory. Robust to heavy tails (median, winsorised std; :func:`anchortools.model.flow.
    fit_flow_norm`).
    """
    from anchortools.model.flow import fit_flow_norm

    traj = np.asarray(data["trajectory"], np.float64)
    if flow == "full":
        return fit_flow_norm(traj)
    ids = np.asarray(data["anchor_id"], np.int64)
    return fit_flow_norm(traj - np.asarray(anchors, np.float64)[ids])


@torch.no_grad()
def _logits_and_nearest(model: Any, dataset: Any, rows: int, batch_size: int,
                        device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    from anchortools.train.loop import move_batch

    idx = list(range(min(rows, len(dataset))))
    loader = DataLoader(Subset(dataset, idx), batch_size=batch_size, shuffle=False)
    logits, nearest = [], []
    was = model.training
    model.eval()
    for batch in loader:
        b = model._batch(move_batch(batch, device))
        _, _, lg = model._context(b)
        logits.append(lg.float().cpu())
        nearest.append(batch["anchor_id"].long())
    model.train(was)
    return torch.cat(logits), torch.cat(nearest)


def nearest_in_topm_rate(logits: torch.Tensor, nearest: torch.Tensor, m: int,
                         temperature: float = 0.0, draws: int = 4, seed: int = 0) -> float:
    """Share of rows whose nearest anchor is among the top-``m`` (drawn with ``temperature``,
    averaged over ``draws`` fixed-seed draws; the plain top-``m`` for ``temperature == 0``)."""
    from anchortools.model.planner import gumbel_topm

    if temperature <= 0:
        draws = 1
    gen = torch.Generator().manual_seed(seed)
    hits = 0.0
    for _ in range(draws):
        top = gumbel_topm(logits, m, temperature, gen)
        hits += float((top == nearest[:, None]).any(1).float().mean())
    return hits / draws


def temperature_for_rate(logits: torch.Tensor, nearest: torch.Tensor, m: int,
                         target: float, iters: int = 14) -> float:
    """The smallest candidate temperature (bisection on ``log tau`` over [0.05, 50]) at which
    the nearest anchor is among the Gumbel top-``m`` of ``logits`` at most as often as
    ``target``; 0 when the plain top-``m`` already is no more often; 50 when no temperature
    gets there."""
    if nearest_in_topm_rate(logits, nearest, m) <= target:
        return 0.0
    lo, hi = math.log(0.05), math.log(50.0)
    if nearest_in_topm_rate(logits, nearest, m, math.exp(hi)) > target:
        return math.exp(hi)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if nearest_in_topm_rate(logits, nearest, m, math.exp(mid)) > target:
            lo = mid
        else:
            hi = mid
    return math.exp(hi)


def calibrate_candidate_temperature(model: Any, train_ds: Any, val_ds: Any, batch_size: int,
                                    device: torch.device, rows: int = 2048
                                    ) -> dict[str, float | None]:
    """The stage-2 candidate temperature (:func:`temperature_for_rate`): train rows' drawn
    top-M hold the nearest anchor as often as the validation rows' plain top-M does. 0 without
    validation rows. Returns ``{"temperature", "val_rate", "train_rate_plain",
    "train_rate"}``."""
    m = int(model.config.top_m)
    if len(val_ds) == 0:
        return {"temperature": 0.0, "val_rate": None, "train_rate_plain": None,
                "train_rate": None}
    lv, nv = _logits_and_nearest(model, val_ds, rows, batch_size, device)
    lt, nt = _logits_and_nearest(model, train_ds, rows, batch_size, device)
    val_rate = nearest_in_topm_rate(lv, nv, m)
    tau = temperature_for_rate(lt, nt, m, val_rate)
    return {"temperature": tau, "val_rate": val_rate,
            "train_rate_plain": nearest_in_topm_rate(lt, nt, m),
            "train_rate": nearest_in_topm_rate(lt, nt, m, tau)}
