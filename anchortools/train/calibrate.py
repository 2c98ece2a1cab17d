"""What the trainer fits from the data before a stage: the flow's normalisation (from the rows
DARF trains on) and the stage-2 candidate temperature (train candidates as hard as at test)."""

from __future__ import annotations

import math
from typing import Any, TypedDict

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

__all__ = [
    "calibrate_candidate_temperature",
    "fit_flow_normalisation",
    "flow_targets",
    "nearest_in_topm_rate",
    "temperature_for_rate",
    "tune_inference",
]


def flow_targets(data: dict[str, Any], anchors: np.ndarray, flow: str,
                 supervision: str = "matched", top_m: int = 1) -> np.ndarray:
    """What the flow is trained to generate on a split's rows (every kind, dreams included:
    DARF trains on all of them), ``(N', T, 2)`` metres.

    ``residual`` / ``deterministic``: the residual ``trajectory - anchor`` of the anchors the
    flow is supervised on — the nearest one (``matched``), or with ``supervision="topm"`` the
    ``top_m`` nearest ones (the decision's top-M holds the nearest anchors of a well-trained
    head; their residuals are metres where the nearest one's are centimetres); ``full``: the
    trajectory.
    """
    from anchortools.anchors.soft_targets import paper_distance

    traj = np.asarray(data["trajectory"], np.float64)
    if flow == "full":
        return traj
    a = np.asarray(anchors, np.float64)
    if supervision != "topm" or top_m <= 1:
        return traj - a[np.asarray(data["anchor_id"], np.int64)]
    m = min(int(top_m), len(a))
    near = np.argpartition(paper_distance(traj, a), m - 1, axis=1)[:, :m]  # (N, M)
    return (traj[:, None] - a[near]).reshape(-1, *traj.shape[1:])


def fit_flow_normalisation(data: dict[str, Any], anchors: np.ndarray, flow: str,
                           supervision: str = "matched", top_m: int = 1,
                           space: str = "principal", variance: float = 0.995
                           ) -> dict[str, list[float]]:
    """The flow's unit space fitted on :func:`flow_targets`, as ModelConfig fields: the
    per-coordinate ``flow_center`` / ``flow_scale`` (:func:`anchortools.model.flow.
    fit_flow_norm`) and, with ``space="principal"``, the ``flow_basis`` of the shapes holding
    ``variance`` (:func:`anchortools.model.flow.fit_flow_basis`). Both robust to heavy tails
    (median, winsorised moments)."""
    from anchortools.model.config import FLOW_SPACES
    from anchortools.model.flow import fit_flow_basis, fit_flow_norm

    if space not in FLOW_SPACES:
        raise ValueError(f"unknown flow space {space!r} (known: {', '.join(FLOW_SPACES)})")
    x = flow_targets(data, anchors, flow, supervision, top_m)
    center, scale = fit_flow_norm(x)
    out = {"flow_center": center, "flow_scale": scale}
    if space == "principal":
        out["flow_basis"] = fit_flow_basis(x, variance)[1]
    return out


@torch.no_grad()
def _logits_and_nearest(model: Any, dataset: Any, rows: int, batch_size: int,
                        device: torch.device, processor: Any = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    from anchortools.model.build import move_batch
    from anchortools.model.processor import processor_for

    processor = processor if processor is not None else processor_for(model)

    idx = list(range(min(rows, len(dataset))))
    loader = DataLoader(Subset(dataset, idx), batch_size=batch_size, shuffle=False)
    logits, nearest = [], []
    was = model.training
    model.eval()
    for batch in loader:
        b = model._batch(move_batch(processor(batch), device))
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


class CandidateCalibration(TypedDict):
    """What :func:`calibrate_candidate_temperature` returns (rates None without val rows)."""

    temperature: float
    val_rate: float | None
    train_rate_plain: float | None
    train_rate: float | None


def calibrate_candidate_temperature(model: Any, train_ds: Any, val_ds: Any, batch_size: int,
                                    device: torch.device, rows: int = 2048,
                                    processor: Any = None) -> CandidateCalibration:
    """The stage-2 candidate temperature (:func:`temperature_for_rate`): train rows' drawn
    top-M hold the nearest anchor as often as the validation rows' plain top-M does. 0 without
    validation rows. Returns ``{"temperature", "val_rate", "train_rate_plain",
    "train_rate"}``. ``processor``: the batches' :class:`~anchortools.model.processor.
    Processor` (default: the model's tokenizer and config)."""
    m = int(model.config.top_m)
    if len(val_ds) == 0:
        return {"temperature": 0.0, "val_rate": None, "train_rate_plain": None,
                "train_rate": None}
    lv, nv = _logits_and_nearest(model, val_ds, rows, batch_size, device, processor)
    lt, nt = _logits_and_nearest(model, train_ds, rows, batch_size, device, processor)
    val_rate = nearest_in_topm_rate(lv, nv, m)
    tau = temperature_for_rate(lt, nt, m, val_rate)
    return {"temperature": tau, "val_rate": val_rate,
            "train_rate_plain": nearest_in_topm_rate(lt, nt, m),
            "train_rate": nearest_in_topm_rate(lt, nt, m, tau)}


#: Inference settings the trainer compares on the validation split: (noise_scale, selection).
INFERENCE_CHOICES = ((1.0, "confidence"), (0.0, "confidence"), (1.0, "joint"), (0.0, "joint"))


@torch.no_grad()
def tune_inference(model: Any, val_ds: Any, batch_size: int, device: torch.device,
                   rows: int = 1024, keep: dict[str, Any] | None = None,
                   processor: Any = None) -> dict[str, Any] | None:
    """Choose the flow's start (``noise_scale``) and the final selection (``selection``) on the
    validation split: the setting of :data:`INFERENCE_CHOICES` with the lowest ADE over the
    first ``rows`` validation rows (the paper's ``(1.0, "confidence")`` on ties), with each
    setting's ADE on all, expert (not dream) and dream rows. A key of ``keep`` (a setting the
    user gave) is not tuned. Sets the model's config to the choice; None without validation
    rows. ``processor`` as in :func:`calibrate_candidate_temperature`."""
    from anchortools.model.build import move_batch
    from anchortools.model.processor import processor_for

    processor = processor if processor is not None else processor_for(model)

    if len(val_ds) == 0:
        return None
    keep = keep or {}
    idx = list(range(min(rows, len(val_ds))))
    loader = DataLoader(Subset(val_ds, idx), batch_size=batch_size, shuffle=False)
    was = model.training
    model.eval()
    table: list[dict[str, Any]] = []
    for noise, selection in INFERENCE_CHOICES:
        if ("noise_scale" in keep and noise != keep["noise_scale"]) or (
                "selection" in keep and selection != keep["selection"]):
            continue
        gen = torch.Generator().manual_seed(0)
        ade, kinds = [], []
        for batch in loader:
            b = move_batch(processor(batch), device)
            pred = model.predict(b, generator=gen, noise_scale=noise, selection=selection)
            gt = b["trajectory"].float()
            ade.append((pred.trajectory - gt).norm(dim=-1).mean(-1).cpu())
            kinds += list(batch["kind"])
        a = torch.cat(ade).numpy()
        dream = np.array([k == "dream" for k in kinds])
        table.append({"noise_scale": noise, "selection": selection, "ade": float(a.mean()),
                      "ade_expert": float(a[~dream].mean()) if (~dream).any() else None,
                      "ade_dream": float(a[dream].mean()) if dream.any() else None})
    model.train(was)
    best = min(table, key=lambda r: r["ade"])  # first on ties: the paper's setting leads
    model.config.noise_scale, model.config.selection = best["noise_scale"], best["selection"]
    return {"rows": len(idx), "chosen": {"noise_scale": best["noise_scale"],
                                         "selection": best["selection"]}, "table": table}
