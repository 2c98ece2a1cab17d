"""The interface both backbones share, the scene/nav input encoder, and the small backbone.

A backbone maps input embeddings ``(B, L, D)`` and a key mask ``(B, L)`` (True = real token) to
the last hidden states ``(B, L, D)``, and hidden states to vocabulary logits. The planner builds
the input embeddings itself: scene tokens from :class:`SceneEncoder`, prompt tokens from
:meth:`Backbone.embed_tokens` with the ``<TARGET_POINT>`` placeholders replaced by an MLP of the
target points.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["COORD_SCALE", "Backbone", "SceneEncoder", "SmallBackbone", "mlp", "pack_order",
           "pack_tokens"]

#: Metres, m/s and the other raw scene inputs are multiplied by this before their MLPs.
COORD_SCALE = 0.1


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    """Linear -> GELU -> Linear."""
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class SceneEncoder(nn.Module):
    """Scene tokens and target-point embeddings, in the backbone's width ``dim``.

    Scene tokens, in order: one for speed + command, one for the history (flattened ``H x 2``),
    one per agent slot (valid where ``agents_mask``); without ``agents`` (``scene="none"``) the
    two ego tokens only.
    """

    def __init__(self, dim: int, history_steps: int, agent_features: int,
                 agents: bool = True) -> None:
        super().__init__()
        self.speed = mlp(1, dim, dim)
        self.command = nn.Embedding(8, dim)
        self.history = mlp(2 * history_steps, dim, dim)
        self.agent = mlp(agent_features, dim, dim) if agents else None
        self.target_point = mlp(2, dim, dim)

    def forward(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Scene tokens ``(B, 2 + A, dim)`` and their mask ``(B, 2 + A)`` (``A = 0`` without
        ``agents``)."""
        speed = batch["speed"].float().reshape(-1, 1) * COORD_SCALE
        ego = self.speed(speed) + self.command(batch["command"].long().clamp(0, 7))
        hist = self.history(batch["history"].float().flatten(1) * COORD_SCALE)
        parts = [ego[:, None], hist[:, None]]
        b = ego.shape[0]
        masks = [torch.ones(b, 2, dtype=torch.bool, device=ego.device)]
        if self.agent is not None:
            parts.append(self.agent(batch["agents"].float() * COORD_SCALE))
            masks.append(batch["agents_mask"].bool())
        return torch.cat(parts, dim=1), torch.cat(masks, dim=1)

    def target_points(self, batch: dict) -> torch.Tensor:
        """Embeddings of ``target_point`` and ``target_point_next``: ``(B, 2, dim)``."""
        tp = torch.stack([batch["target_point"], batch["target_point_next"]], dim=1).float()
        return self.target_point(tp * COORD_SCALE)


class Backbone(nn.Module):
    """What the planner needs from a backbone (subclasses implement all four)."""

    hidden_size: int
    vocab_size: int

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        """Token embeddings ``(..., hidden_size)`` of ids."""
        raise NotImplementedError

    def forward(self, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Causal pass: last hidden states ``(B, L, hidden_size)`` (float32)."""
        raise NotImplementedError

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """Vocabulary logits ``(..., vocab_size)`` of hidden states (the LM head)."""
        raise NotImplementedError


class SmallBackbone(Backbone):
    """Token + learned position embeddings, a pre-LN causal transformer, LM head tied to the
    token embeddings.

    The layers run over each row's real tokens only (``mask`` True), packed to the left in
    their order with their own positions (:func:`pack_order`): a real token attends to the
    real tokens up to it, as over the whole padded sequence, so its state is the same, and the
    work follows the real tokens (masked agent slots and padding cost nothing). The states of
    masked positions come back as 0."""

    def __init__(self, vocab_size: int, dim: int, layers: int, heads: int,
                 max_positions: int) -> None:
        super().__init__()
        self.hidden_size = dim
        self.vocab_size = vocab_size
        self.heads = heads
        self.tokens = nn.Embedding(vocab_size, dim)
        self.positions = nn.Embedding(max_positions, dim)
        nn.init.normal_(self.tokens.weight, std=0.02)
        nn.init.normal_(self.positions.weight, std=0.02)
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return self.tokens(ids)

    def forward(self, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        length = embeds.shape[1]
        if length > self.positions.num_embeddings:
            raise ValueError(f"sequence of {length} tokens > {self.positions.num_embeddings}")
        real = mask.bool()
        if bool(real.all()):
            pos = torch.arange(length, device=embeds.device).expand(embeds.shape[0], -1)
            return self._run(embeds, pos, real)
        # only the real tokens enter the layers, packed to the left in their order and
        # keeping their positions: no real token attends to a masked one, so the real
        # tokens' states are those of the whole sequence; a masked position's state is 0
        order, packed = pack_order(real)
        dim = embeds.shape[-1]
        x = embeds.gather(1, order[..., None].expand(-1, -1, dim))
        out = self._run(x, order, packed) * packed[..., None].to(embeds.dtype)
        full = torch.zeros(embeds.shape[0], length, out.shape[-1], dtype=out.dtype,
                           device=out.device)
        return full.scatter(1, order[..., None].expand(-1, -1, out.shape[-1]), out)

    def _run(self, embeds: torch.Tensor, pos: torch.Tensor, real: torch.Tensor
             ) -> torch.Tensor:
        """The layers over ``embeds (B, L, D)`` at positions ``pos (B, L)``: causal (in the
        given order) over the keys where ``real``; every row's first token is real or the
        row's masked tokens come last."""
        length = embeds.shape[1]
        x = embeds + self.positions(pos)
        # query i may attend to key j <= i where j is a real token
        allowed = torch.ones(length, length, dtype=torch.bool, device=x.device).tril()
        allowed = allowed[None] & real[:, None, :]
        allowed = allowed[:, None]  # (B, 1, L, L): one mask for every head and layer
        for layer in self.encoder.layers:
            x = _pre_ln_layer(layer, x, allowed, self.heads)
        return self.norm(x)

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return hidden @ self.tokens.weight.T


def pack_order(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The real tokens of each row first: ``order (B, W)``, the positions of the row's real
    tokens in their order (then masked ones, to fill the width), ``W`` the most real tokens of
    a row; and ``packed (B, W)``, True where ``order`` points at a real token."""
    real = mask.bool()
    width = max(int(real.sum(1).max()), 1)
    order = torch.sort((~real).to(torch.uint8), dim=1, stable=True).indices[:, :width]
    return order, real.gather(1, order)


def pack_tokens(states: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``states (B, L, D)`` and their ``mask (B, L)`` with each row's masked tokens dropped
    (the real ones packed to the left in their order, the rows padded to the most real
    tokens of a row): the same keys for an attention that ignores masked keys, fewer of them."""
    if bool(mask.bool().all()):
        return states, mask
    order, packed = pack_order(mask)
    return states.gather(1, order[..., None].expand(-1, -1, states.shape[-1])), packed


def _pre_ln_layer(layer: nn.TransformerEncoderLayer, x: torch.Tensor, allowed: torch.Tensor,
                  heads: int) -> torch.Tensor:
    """What ``layer`` (pre-LN, GELU, no dropout) computes for ``x (B, L, D)`` with the boolean
    attention mask ``allowed (B, 1, L, L)`` (True: may attend), on its own parameters, in
    fewer and larger operations than ``nn.TransformerEncoderLayer.forward`` (which merges a
    float mask per head and layer): one packed input projection, one
    ``scaled_dot_product_attention`` over all heads, the feed-forward block."""
    b, length, dim = x.shape
    attn = layer.self_attn
    h = layer.norm1(x)
    qkv = F.linear(h, attn.in_proj_weight, attn.in_proj_bias)
    qkv = qkv.view(b, length, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)
    a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=allowed)
    a = a.transpose(1, 2).reshape(b, length, dim)
    x = x + F.linear(a, attn.out_proj.weight, attn.out_proj.bias)
    h = layer.linear2(F.gelu(layer.linear1(layer.norm2(x))))
    return x + h
