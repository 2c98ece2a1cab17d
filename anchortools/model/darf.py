"""The DARF decoder (paper, appendix "Decision-Anchored Residual Flow Decoder").

Per candidate anchor ``a_k`` (one query token per candidate):

- ``h_z``: MLP of the noisy state ``z_t`` (T, 2) — the raw (unit-scale) coordinates concatenated
  with their per-waypoint 2-D sine-cosine embedding at frequencies suited to unit-scale inputs
  (periods 0.5 .. 32 units), flattened over T; ``h_a_pos`` and ``h_a_conf``: the sine-cosine
  embedding of ``a_k`` (metres, periods 1 .. 1000 m) through two separate MLPs; ``h_t``:
  sinusoidal embedding of ``t`` + MLP.
- velocity branch, pre-LN blocks, per layer: ``x = Mod(LN(h), h_t) = LN(h) (1 + s(h_t)) +
  b(h_t)``; query ``x + h_a_pos``; ``h = h + CrossAttn(query, H_x)`` (key padding mask);
  ``h = h + FFN(Mod'(LN(h), h_t))`` (a second FiLM, DiT style). Final ``Mod(LN(h), h_t)``,
  head -> (T, 2), plus a linear skip from ``z_t`` initialised to ``-z_t``. FiLM and the
  head's last layer start at zero (adaLN-zero style), so the untrained field is ``v = -z_t``:
  the exact flow towards a zero-mean residual at ``t = 0``; the network learns the correction.
- confidence branch: starts from ``h_a_conf``, never sees ``z_t`` or ``t``; its own
  cross-attention / LayerNorm / FFN layers (post-LN); head -> scalar.

The candidate dimension M rides as the query dimension of the cross-attention: the M queries of
a row attend to that row's context independently (no attention among candidates), which is the
same computation as folding M into the batch without copying the context M times.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import nn

from anchortools.model.backbone import mlp

__all__ = ["DARF", "sincos_embed", "time_embed"]

#: Sine-cosine periods of the noisy state (unit-scale residuals): 0.5 .. 0.5 * 64 units.
Z_MIN_PERIOD, Z_PERIOD_RANGE = 0.5, 64.0


def sincos_embed(x: torch.Tensor, num_feats: int = 16, temperature: float = 1000.0,
                 min_period: float = 1.0) -> torch.Tensor:
    """Per-point 2-D sine-cosine embedding: ``(..., 2)`` -> ``(..., 4 * num_feats)``.

    Each coordinate gets ``sin`` and ``cos`` of ``2 pi x / (min_period temperature^(i /
    num_feats))``, ``i = 0 .. num_feats - 1`` (periods from ``min_period`` to ``min_period *
    temperature`` units).
    """
    i = torch.arange(num_feats, device=x.device, dtype=torch.float32)
    freq = 2 * math.pi / (min_period * temperature ** (i / num_feats))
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


def _film(dim: int, pairs: int = 1) -> nn.Sequential:
    """``h_t -> pairs x (s, b)``, zero-initialised so that every ``Mod`` starts as the
    identity."""
    lin = nn.Linear(dim, 2 * pairs * dim)
    nn.init.zeros_(lin.weight)
    nn.init.zeros_(lin.bias)
    return nn.Sequential(nn.SiLU(), lin)


class _CrossLayer(nn.Module):
    """Confidence branch: cross-attention, residual + LayerNorm, FFN, residual + LayerNorm."""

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


class _VelLayer(nn.Module):
    """Velocity branch, pre-LN: ``x = Mod(LN(h), h_t)``; ``h += attn(x + h_a_pos, H_x)``;
    ``h += FFN(Mod'(LN(h), h_t))``. The FiLM parameters come from the caller."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ffn = mlp(dim, 4 * dim, dim)

    def forward(self, h: torch.Tensor, film: torch.Tensor, h_pos: torch.Tensor,
                ctx: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        s1, b1, s2, b2 = film.chunk(4, dim=-1)
        x = self.norm1(h) * (1 + s1) + b1
        a, _ = self.attn(x + h_pos, ctx, ctx, key_padding_mask=pad, need_weights=False)
        h = h + a
        return h + self.ffn(self.norm2(h) * (1 + s2) + b2)


class DARF(nn.Module):
    """Velocity and confidence branches over M candidate anchors.

    Args:
        ctx_dim: width of the backbone's hidden states (projected to ``hidden``).
        steps: T.
        hidden, heads, layers: decoder width, attention heads, layers per branch.
        num_feats: sine-cosine frequencies per coordinate (anchors and ``z_t``).
    """

    def __init__(self, ctx_dim: int, steps: int, hidden: int, heads: int, layers: int,
                 num_feats: int = 16, ego_features: int = 0, anchor_offset: bool = False,
                 anchor_state: bool = False, ego_film: bool = False) -> None:
        super().__init__()
        self.steps = steps
        self.anchor_state = anchor_state
        # the ego state joins the time feature that modulates every velocity layer
        self.ego_film = (mlp(ego_features, hidden, hidden) if ego_film and ego_features
                         else None)
        self.num_feats = num_feats
        d_in = steps * 4 * num_feats
        self.ctx_proj = nn.Sequential(nn.Linear(ctx_dim, hidden), nn.LayerNorm(hidden))
        # the ego-state context token (speed, history, target points), DARF's own
        self.ego = (nn.Sequential(mlp(ego_features, hidden, hidden), nn.LayerNorm(hidden))
                    if ego_features else None)
        self.z_mlp = mlp(steps * 2 + d_in, hidden, hidden)
        # each anchor's offset from the ego's constant-velocity rollout, for both branches
        self.off_pos_mlp = mlp(steps * 2, hidden, hidden) if anchor_offset else None
        self.off_conf_mlp = mlp(steps * 2, hidden, hidden) if anchor_offset else None
        self.a_pos_mlp = mlp(d_in, hidden, hidden)
        self.a_conf_mlp = mlp(d_in, hidden, hidden)
        self.t_mlp = nn.Sequential(nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.mods = nn.ModuleList(_film(hidden, 2) for _ in range(layers))
        self.vel_layers = nn.ModuleList(_VelLayer(hidden, heads) for _ in range(layers))
        self.out_norm = nn.LayerNorm(hidden, elementwise_affine=False)
        self.out_mod = _film(hidden)
        self.vel_head = mlp(hidden, hidden, steps * 2)
        vel_out = cast(nn.Linear, self.vel_head[2])  # mlp(): Linear -> GELU -> Linear
        nn.init.zeros_(vel_out.weight)
        nn.init.zeros_(vel_out.bias)
        self.z_skip = nn.Linear(steps * 2, steps * 2)
        with torch.no_grad():
            self.z_skip.weight.copy_(-torch.eye(steps * 2))
            self.z_skip.bias.zero_()
        self.conf_layers = nn.ModuleList(_CrossLayer(hidden, heads) for _ in range(layers))
        self.conf_head = mlp(hidden, hidden, 1)
        self.hidden = hidden

    def _traj(self, x: torch.Tensor) -> torch.Tensor:
        """Anchors (metres) ``(B, M, T, 2)`` -> ``(B, M, T * 4F)``."""
        return sincos_embed(x, self.num_feats).flatten(-2)

    def _noisy(self, z: torch.Tensor) -> torch.Tensor:
        """Unit-scale ``z_t (B, M, T, 2)`` -> ``(B, M, T * 2 + T * 4F)``: raw + sine-cosine."""
        emb = sincos_embed(z, self.num_feats, Z_PERIOD_RANGE, Z_MIN_PERIOD).flatten(-2)
        return torch.cat([z.float().flatten(-2), emb], dim=-1)

    def context(self, hidden_states: torch.Tensor, mask: torch.Tensor,
                ego: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The context the decoder attends to: the backbone's hidden states ``(B, L, ctx_dim)``
        projected to ``(B, L, hidden)``, and with ``ego (B, E)`` (the unit-scale ego state) one
        more token in front; returns ``(ctx, ctx_mask)``."""
        ctx = self.ctx_proj(hidden_states.float())
        if self.ego is None or ego is None:
            return ctx, mask
        tok = self.ego(ego.float())[:, None]
        ones = torch.ones(mask.shape[0], 1, dtype=torch.bool, device=mask.device)
        return torch.cat([tok, ctx], dim=1), torch.cat([ones, mask.bool()], dim=1)

    def velocity(self, z: torch.Tensor, t: torch.Tensor, anchors: torch.Tensor,
                 ctx: torch.Tensor, ctx_mask: torch.Tensor,
                 offset: torch.Tensor | None = None,
                 ego: torch.Tensor | None = None) -> torch.Tensor:
        """Velocity ``(B, M, T, 2)`` of noisy states ``z (B, M, T, 2)`` at ``t (B, M)`` for
        candidate anchors ``(B, M, T, 2)`` (metres); ``ctx`` from :meth:`context`, ``ctx_mask``
        ``(B, L)`` True for real tokens; ``offset (B, M, T, 2)`` (unit-scale anchor offsets
        from the ego's constant-velocity rollout) joins the anchor's positional feature."""
        h = self.z_mlp(self._noisy(z))
        h_pos = self.a_pos_mlp(self._traj(anchors))
        if self.off_pos_mlp is not None and offset is not None:
            h_pos = h_pos + self.off_pos_mlp(offset.float().flatten(-2))
        if self.anchor_state:
            h = h + h_pos
        h_t = self.t_mlp(time_embed(t, self.hidden))
        if self.ego_film is not None and ego is not None:
            h_t = h_t + self.ego_film(ego.float())[:, None]
        pad = ~ctx_mask.bool()
        for mod, layer in zip(self.mods, self.vel_layers, strict=True):
            h = layer(h, mod(h_t), h_pos, ctx, pad)
        s, b = self.out_mod(h_t).chunk(2, dim=-1)
        h = self.out_norm(h) * (1 + s) + b
        v = self.vel_head(h) + self.z_skip(z.float().flatten(-2))
        return v.reshape(*z.shape)

    def confidence(self, anchors: torch.Tensor, ctx: torch.Tensor,
                   ctx_mask: torch.Tensor, offset: torch.Tensor | None = None) -> torch.Tensor:
        """Confidence logits ``(B, M)`` of candidate anchors ``(B, M, T, 2)`` (``offset`` as in
        :meth:`velocity`)."""
        h = self.a_conf_mlp(self._traj(anchors))
        if self.off_conf_mlp is not None and offset is not None:
            h = h + self.off_conf_mlp(offset.float().flatten(-2))
        pad = ~ctx_mask.bool()
        for layer in self.conf_layers:
            h = layer(h, h, ctx, pad)
        return self.conf_head(h).squeeze(-1)
