"""Stage 2's frozen context, computed once per split and kept for the stage's epochs.

In stage 2 only the DARF decoder trains: the backbone, the scene and vision encoders and the
decision head are frozen, so what DARF reads of them for a row (the backbone's states of its
real tokens and the decision logits, :meth:`~anchortools.model.planner.AnchorVLA.stage2_context`)
is the same every stage-2 epoch, provided those parts draw nothing random. :func:`cache_problem`
says when they might (dropout, batch statistics, a Hugging Face backbone or vision tower, whose
dropout this module cannot see); otherwise :class:`Stage2Cache` holds every row's context and a
stage-2 step runs only DARF on it. The steps' random draws (the Gumbel top-M, the flow's noise
and time) are unchanged, so a cached epoch computes the same losses and gradients as an uncached
one (up to float rounding: a row's states come from a batch of other rows than the epoch's).

Memory: the states are ``real tokens x hidden`` floats of every row; above ``limit_mb`` (the
bound :func:`estimate_mb` computes before anything runs) the cache is not built and the trainer
says so in the run's warnings. A resumed run rebuilds the cache (nothing of it is saved).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from anchortools.model.build import move_batch
from anchortools.train.batches import SplitBatches

__all__ = ["Stage2Cache", "cache_problem", "estimate_mb"]

Context = tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]


def _frozen_modules(model: Any) -> list[nn.Module]:
    parts = [model.backbone, model.scene, model.vision, model.query_head]
    return [m for m in parts if m is not None]


def cache_problem(model: Any) -> str | None:
    """Why stage 2's context of ``model`` might differ between epochs (so it is not cached),
    None where it cannot: the frozen parts hold no dropout with a rate above 0 and no batch
    normalisation, and are the small backbone and a vision stem of this package."""
    c = model.config
    if c.backbone != "small":
        return f"backbone {c.backbone!r} (its dropout is not visible here)"
    if c.vision == "hf":
        return "vision 'hf' (its dropout is not visible here)"
    for part in _frozen_modules(model):
        for name, m in part.named_modules():
            rate = getattr(m, "p", 0.0) if isinstance(m, nn.modules.dropout._DropoutNd) else \
                getattr(m, "dropout", 0.0) if isinstance(m, nn.MultiheadAttention) else 0.0
            if float(rate) > 0:
                return f"dropout {float(rate)} in {type(part).__name__}.{name}"
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                return f"batch normalisation in {type(part).__name__}.{name}"
    return None


def estimate_mb(model: Any, splits: list[SplitBatches]) -> float:
    """An upper bound of the cache's size (MiB) over ``splits``: every row's prefix (image and
    scene tokens), prompt, answer and two tail tokens of ``hidden`` float32 states, plus its
    ``K`` decision logits."""
    dim = int(model.backbone.hidden_size)
    k = int(model.config.num_anchors)
    total = 0
    for sb in splits:
        tokens = sb.tokens.lengths().long() + int(model.prefix_len) + 2
        total += int(tokens.sum()) * dim * 4 + len(sb) * k * 4
    return total / 2 ** 20


class Stage2Cache:
    """Every row's stage-2 context of one split: the real tokens' states, flat
    ``(sum of real tokens, D)``, each row's slice of them, and the decision logits ``(N, K)``.

    Args:
        model: the model (its frozen parts as stage 2 runs them; the mode it is in is kept).
        batches: the split's batches.
        batch_size: rows per forward pass while building.
        device: where the model runs; the cache lives there too.
    """

    def __init__(self, model: Any, batches: SplitBatches, batch_size: int,
                 device: torch.device) -> None:
        n = len(batches)
        # rows of similar lengths together: little padding while building
        order = torch.sort(batches.lengths, stable=True).indices
        states: list[torch.Tensor | None] = [None] * n
        logits: torch.Tensor | None = None
        counts = torch.zeros(n, dtype=torch.long)
        with torch.no_grad():
            for rows in order.split(batch_size):
                if len(rows) == 0:  # an empty split (torch splits it into one empty part)
                    continue
                hidden, mask, lg = model.stage2_context(
                    move_batch(batches.batch(rows), device))
                real = mask.bool().sum(1).cpu()
                for j, r in enumerate(rows.tolist()):
                    states[r] = hidden[j, : int(real[j])]
                counts[rows] = real
                if lg is not None:
                    if logits is None:
                        logits = torch.empty(n, lg.shape[1], dtype=lg.dtype, device=lg.device)
                    logits[rows.to(lg.device)] = lg
        self.counts = counts.to(device)
        self.offsets = torch.cat([torch.zeros(1, dtype=torch.long),
                                  counts.cumsum(0)]).to(device)
        self.states = (torch.cat([s for s in states if s is not None]) if n
                       else torch.zeros(0, int(model.backbone.hidden_size), device=device))
        self.logits = logits

    @property
    def nbytes(self) -> int:
        """Bytes the cache holds."""
        lg = 0 if self.logits is None else self.logits.numel() * self.logits.element_size()
        return self.states.numel() * self.states.element_size() + lg

    def context(self, rows: torch.Tensor) -> Context:
        """The context of a batch of ``rows``: what ``stage2_context`` gives for that batch
        (states packed to the left and zero past each row's real tokens, their mask, the
        logits)."""
        rows = rows.to(self.offsets.device).long()
        count = self.counts[rows]
        width = max(int(count.max()), 1) if len(rows) else 1
        col = torch.arange(width, device=rows.device)[None]
        mask = col < count[:, None]
        idx = (self.offsets[rows][:, None] + col).clamp(max=max(len(self.states) - 1, 0))
        hidden = self.states[idx] * mask[..., None].to(self.states.dtype)
        logits = None if self.logits is None else self.logits[rows]
        return hidden, mask, logits
