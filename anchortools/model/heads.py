"""DAAR decision heads and the soft-target cross-entropy (paper, DAAR section).

- query-based: a learnable query token's output feature -> MLP -> K logits;
- autoregressive: the LM logits at the ``<ANCHOR>`` control position restricted to the K
  anchor-token ids (anchor ``k`` <-> token ``<anchor_k>``).
Both are trained with ``-sum_k q_k log p_k`` (:func:`soft_target_ce`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from anchortools.model.backbone import mlp

__all__ = ["ARHead", "QueryHead", "soft_target_ce", "soft_targets"]


def soft_targets(topn_ids: torch.Tensor, topn_weights: torch.Tensor, k: int) -> torch.Tensor:
    """Dense ``(B, K)`` target ``q`` from the batch's top-N ids and weights (0 elsewhere),
    renormalised to sum to 1; ids outside ``[0, K)`` are ignored."""
    ids = topn_ids.long()
    ok = (ids >= 0) & (ids < k)
    w = torch.where(ok, topn_weights.float(), torch.zeros_like(topn_weights, dtype=torch.float))
    q = torch.zeros(ids.shape[0], k, device=w.device).scatter_add_(1, ids.clamp(0, k - 1), w)
    return q / q.sum(1, keepdim=True).clamp_min(1e-12)


def soft_target_ce(logits: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of ``-sum_k q_k log softmax(logits)_k``."""
    return -(q * F.log_softmax(logits.float(), dim=-1)).sum(-1).mean()


class QueryHead(nn.Module):
    """Learnable query token (appended to the sequence) and its MLP to K logits."""

    def __init__(self, dim: int, num_anchors: int) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.randn(dim) * 0.02)
        self.head = mlp(dim, dim, num_anchors)

    def forward(self, h_query: torch.Tensor) -> torch.Tensor:
        """Logits ``(B, K)`` from the query position's hidden state ``(B, dim)``."""
        return self.head(h_query)


class ARHead(nn.Module):
    """Anchor-token logits: the LM logits at the control position over the anchor-token ids."""

    anchor_ids: torch.Tensor  # buffer

    def __init__(self, anchor_ids: list[int]) -> None:
        super().__init__()
        self.register_buffer("anchor_ids", torch.tensor(anchor_ids, dtype=torch.long),
                             persistent=False)

    def forward(self, lm_logits: torch.Tensor) -> torch.Tensor:
        """``(B, K)`` from full-vocabulary logits ``(B, V)`` at the control position."""
        return lm_logits.index_select(-1, self.anchor_ids)
