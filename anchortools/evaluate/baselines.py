"""Baseline plans scored beside the model on the same rows, by the same metric code.

- ``constant_velocity``: straight ahead along the ego's x axis at the row's speed at t0,
  ``(v k dt, 0)`` for ``k = 1 .. T``: no learning, no map; on plain driving it is hard to beat.
- ``top1_anchor``: the run's own decision without DARF: the anchor of ``topm_ids[:, 0]`` as the
  plan; its candidates (for minADE) are the M selected anchors themselves. Left out without a
  decision head (``decision="none"``), where the top-M is every anchor in id order.
- ``chosen_anchor``: the anchor DARF's confidence picked (``topm_ids[b, chosen[b]]``) without
  its generated residual: the model's plan minus what the flow added, so that the decision
  (``top1_anchor``), the confidence's pick (``chosen_anchor``) and the flow (``model``) can be
  told apart. Left out without a decision head, as ``top1_anchor``.
- ``oracle_anchor``: the anchor nearest to the ground truth (the dataset's ``anchor_id``). It
  looks at the answer: an **upper bound** on any plan that picks one anchor, not a baseline to
  beat.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BASELINES", "MODEL", "baseline_plans", "constant_velocity"]

#: The model's own entry in a report's ``methods``.
MODEL: dict[str, str | bool] = {
    "description": "the run's plan: the DARF candidate with the highest confidence",
    "upper_bound": False,
}

#: name -> (description, upper bound?)
BASELINES: dict[str, tuple[str, bool]] = {
    "constant_velocity": (
        "straight ahead along the ego's x axis at the row's speed at t0: (v k dt, 0)", False),
    "top1_anchor": (
        "the run's own top-1 anchor (topm_ids[:, 0]) as the plan, no DARF; minADE over the "
        "M selected anchors", False),
    "chosen_anchor": (
        "the anchor DARF's confidence chose (topm_ids[b, chosen[b]]) without its residual; "
        "minADE over the M selected anchors", False),
    "oracle_anchor": (
        "UPPER BOUND, uses the answer: the anchor nearest to the ground truth (anchor_id)", True),
}


def constant_velocity(speed: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """``(N, T, 2)`` straight-ahead plans ``x_k = v k dt, y_k = 0`` (non-finite speeds -> 0)."""
    v = np.nan_to_num(np.asarray(speed, np.float64).reshape(-1), nan=0.0, posinf=0.0,
                      neginf=0.0)
    t = (np.arange(steps, dtype=np.float64) + 1) * dt
    out = np.zeros((len(v), steps, 2))
    out[..., 0] = v[:, None] * t[None]
    return out


def baseline_plans(
    preds: dict[str, np.ndarray], anchors: np.ndarray | None, dt: float, decision: str = "ar"
) -> dict[str, dict[str, np.ndarray]]:
    """``{name: {"trajectory": (N, T, 2), "candidates": (N, C, T, 2)}}`` for every baseline
    that applies, from the arrays of :func:`~anchortools.evaluate.run.predict_split` (the
    anchor baselines only with ``anchors``)."""
    gt = preds["gt"]
    cv = constant_velocity(preds["speed"], gt.shape[1], dt)
    out = {"constant_velocity": {"trajectory": cv, "candidates": cv[:, None]}}
    if anchors is None:
        return out
    anchors = np.asarray(anchors, np.float64)
    if decision != "none":
        topm = np.asarray(preds["topm_ids"], np.int64)
        out["top1_anchor"] = {"trajectory": anchors[topm[:, 0]], "candidates": anchors[topm]}
        picked = topm[np.arange(len(topm)), np.asarray(preds["chosen"], np.int64)]
        out["chosen_anchor"] = {"trajectory": anchors[picked], "candidates": anchors[topm]}
    oracle = anchors[np.asarray(preds["anchor_id"], np.int64)]
    out["oracle_anchor"] = {"trajectory": oracle, "candidates": oracle[:, None]}
    return out
