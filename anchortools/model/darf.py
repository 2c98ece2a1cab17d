"""The DARF decoder (paper, appendix "Decision-Anchored Residual Flow Decoder").

Per candidate anchor ``a_k`` (one query token per candidate):

- ``h_z``: per-waypoint 2-D sine-cosine embedding of the noisy state ``z_t`` (T, 2), flattened
  over T, MLP to ``hidden``; ``h_a_pos`` and ``h_a_conf``: the same embedding of ``a_k`` through
  two separate MLPs; ``h_t``: sinusoidal embedding of ``t`` + MLP.
- velocity branch, per layer: ``h = Mod(h, h_t) = h (1 + s(h_t)) + b(h_t)``; query
  ``h + h_a_pos``; cross-attention to the context ``H_x`` (key padding mask); residual +
  LayerNorm; FFN + residual + LayerNorm. Head -> (T, 2).
- confidence branch: starts from ``h_a_conf``, never sees ``z_t`` or ``t``; its own
  cross-attention / LayerNorm / FFN layers; head -> scalar.

The candidate dimension M rides as the query dimension of the cross-attention: the M queries of
a row attend to that row's context independently (no attention among candidates), which is the
same computation as folding M into the batch without copying the context M times.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from anchortools.model.backbone import mlp

__all__ = ["DARF", "sincos_embed", "time_embed"]


def sincos_embed(x: torch.Tensor, num_feats: int = 16, temperature: float = 1000.0) -> torch.Tensor:
    """Per-point 2-D sine-cosine embedding: ``(..., 2)`` -> ``(..., 4 * num_feats)``.

    Each coordinate gets ``sin`` and ``cos`` of ``2 pi x / temperature^(i / num_feats)``,
    ``i = 0 .. num_feats - 1`` (periods from 1 to ``temperature`` units).
    """
    i = torch.arange(num_feats, device=x.device, dtype=torch.float32)
    freq = 2 * math.pi / temperature ** (i / num_feats)
    ang = x.float()[..., None] * freq  # (..., 2, F)
    emb = torch.cat([ang.sin(), ang.cos()], dim=-1)  # (..., 2, 2F)
    return emb.flatten(-2)


def time_embed(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding ``(...,)`` -> ``(..., dim)`` of ``1000 t`` (DiT convention)."""
    half = dim // 2
    freq = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device) / half)
    ang = 1000.0 * t.float()[..., None] * freq
    emb = torch.cat([ang.cos(), ang.sin()], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[..., :1])], dim=-1)
    return emb


class _CrossLayer(nn.Module):
    """Cross-attention to the context, residual + LayerNorm, FFN, residual + LayerNorm."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = mlp(dim, 4 * dim, dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, h: torch.Tensor, query: torch.Tensor, ctx: torch.Tensor,
                pad: torch.Tensor) -> torch.Tensor:
        a, _ = self.attn(query, ctx, ctx, key_padding_mask=pad, need_weights=False)
        h = self.norm1(h + a)
        return self.norm2(h + self.ffn(h))


class DARF(nn.Module):
    """Velocity and confidence branches over M candidate anchors.

    Args:
        ctx_dim: width of the backbone's hidden states (projected to ``hidden``).
        steps: T.
        hidden, heads, layers: decoder width, attention heads, layers per branch.
    """

    def __init__(self, ctx_dim: int, steps: int, hidden: int, heads: int, layers: int,
                 num_feats: int = 16) -> None:
        super().__init__()
        self.steps = steps
        self.num_feats = num_feats
        d_in = steps * 4 * num_feats
        self.ctx_proj = nn.Sequential(nn.Linear(ctx_dim, hidden), nn.LayerNorm(hidden))
        self.z_mlp = mlp(d_in, hidden, hidden)
        self.a_pos_mlp = mlp(d_in, hidden, hidden)
        self.a_conf_mlp = mlp(d_in, hidden, hidden)
        self.t_mlp = nn.Sequential(nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.mods = nn.ModuleList(
            nn.Sequential(nn.SiLU(), nn.Linear(hidden, 2 * hidden)) for _ in range(layers))
        self.vel_layers = nn.ModuleList(_CrossLayer(hidden, heads) for _ in range(layers))
        self.conf_layers = nn.ModuleList(_CrossLayer(hidden, heads) for _ in range(layers))
        self.vel_head = mlp(hidden, hidden, steps * 2)
        self.conf_head = mlp(hidden, hidden, 1)
        self.hidden = hidden

    def _traj(self, x: torch.Tensor) -> torch.Tensor:
        """(B, M, T, 2) -> (B, M, T * 4F)."""
        return sincos_embed(x, self.num_feats).flatten(-2)

    def context(self, hidden_states: torch.Tensor) -> torch.Tensor:
        """Project the backbone's hidden states ``(B, L, ctx_dim)`` to ``(B, L, hidden)``."""
        return self.ctx_proj(hidden_states.float())

    def velocity(self, z: torch.Tensor, t: torch.Tensor, anchors: torch.Tensor,
                 ctx: torch.Tensor, ctx_mask: torch.Tensor) -> torch.Tensor:
        """Velocity ``(B, M, T, 2)`` of noisy states ``z (B, M, T, 2)`` at ``t (B, M)`` for
        candidate anchors ``(B, M, T, 2)`` (metres); ``ctx`` from :meth:`context`, ``ctx_mask``
        ``(B, L)`` True for real tokens."""
        h = self.z_mlp(self._traj(z))
        h_pos = self.a_pos_mlp(self._traj(anchors))
        h_t = self.t_mlp(time_embed(t, self.hidden))
        pad = ~ctx_mask.bool()
        for mod, layer in zip(self.mods, self.vel_layers, strict=True):
            s, b = mod(h_t).chunk(2, dim=-1)
            h = h * (1 + s) + b
            h = layer(h, h + h_pos, ctx, pad)
        return self.vel_head(h).reshape(*z.shape)

    def confidence(self, anchors: torch.Tensor, ctx: torch.Tensor,
                   ctx_mask: torch.Tensor) -> torch.Tensor:
        """Confidence logits ``(B, M)`` of candidate anchors ``(B, M, T, 2)``."""
        h = self.a_conf_mlp(self._traj(anchors))
        pad = ~ctx_mask.bool()
        for layer in self.conf_layers:
            h = layer(h, h, ctx, pad)
        return self.conf_head(h).squeeze(-1)
